"""The 3-D replay (issue 17): what a viewer needs to draw a scene and replay an order in it.

:func:`drawable_geometry` gives the shapes the physics simulates: each object in its own frame
(Section 2.1.1: a box, an upright cylinder, or the convex hull of a mesh, never the mesh file),
the scenario's immovable boxes and workspace (Section 2.1), and the gripper. :func:`replay`
carries an order out once with its trajectories (:func:`mentalsim.whatif.simulate`): two replays
of one scene with one seed meet the same noise draw, so they differ only by their order.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy.spatial import ConvexHull
from sqlalchemy import select
from sqlalchemy.orm import Session

from mentalsim.catalogue import Shape
from mentalsim.factory.campaigns import UnknownCampaignError, find_campaign
from mentalsim.factory.storage import Scene as SceneRow
from mentalsim.factory.storage import Variant
from mentalsim.robust import DEFAULT_BUDGET
from mentalsim.scene import Scene, parse_scene
from mentalsim.sequencing import Champions
from mentalsim.simulation import GRIPPER_HALF
from mentalsim.whatif import simulate


def _rounded(values) -> list[float]:
    return [round(float(v), 5) for v in values]


def _hull_faces(vertices: np.ndarray) -> list[list[int]]:
    """The convex hull's triangles, each wound counter-clockwise seen from outside."""
    hull = ConvexHull(vertices)
    centre = vertices.mean(axis=0)
    faces = []
    for a, b, c in hull.simplices:
        normal = np.cross(vertices[b] - vertices[a], vertices[c] - vertices[a])
        outward = np.dot(normal, vertices[a] - centre) > 0
        faces.append([int(a), int(b), int(c)] if outward else [int(a), int(c), int(b)])
    return faces


def _shape(shape: Shape) -> dict[str, Any]:
    if shape.kind == "box":
        return {"shape": "box", "size": list(shape.size)}
    if shape.kind == "cylinder":
        return {"shape": "cylinder", "radius": shape.radius, "height": shape.height}
    vertices = np.array(shape.vertices)
    return {
        "shape": "mesh",
        "vertices": [_rounded(v) for v in vertices],
        "faces": _hull_faces(vertices),
    }


def drawable_geometry(scene: Scene) -> dict[str, Any]:
    """The static geometry of a 3-D view of ``scene``, in metres, in the scene's frame.

    ``objects``: per object its id, type and shape in its own frame, centred on its bounding
    box: ``{"shape": "box", "size": [x, y, z]}``, ``{"shape": "cylinder", "radius": r,
    "height": h}`` (axis along local z) or ``{"shape": "mesh", "vertices": [...], "faces":
    [[i, j, k], ...]}``, the mesh's convex hull as the physics simulates it, triangles wound
    counter-clockwise seen from outside. ``statics``: the walls, floors and boards (centre and
    half extents); ``workspace``: the inner space objects must stay in; ``gripper``: its box
    (size, and its centre in the gripper frame, whose origin is the tool tip) and start.
    """
    scenario = scene.scenario
    half = np.array(GRIPPER_HALF)
    return {
        "scenario": scenario.name,
        "objects": [
            {"id": o.id, "type": o.type.name, **_shape(o.type.shape)} for o in scene.objects
        ],
        "statics": [
            {"centre": _rounded(s.centre), "half_extents": _rounded(s.half_extents)}
            for s in scenario.statics
        ],
        "workspace": {"lo": _rounded(scenario.workspace_lo), "hi": _rounded(scenario.workspace_hi)},
        "gripper": {
            "size": (2 * half).tolist(),
            "centre": [-half[0], 0.0, 0.0],
            "start": list(scenario.gripper_start),
        },
    }


def stored_scene(session: Session, campaign_name: str, scene_index: int) -> Scene:
    """Base scene ``scene_index`` of a campaign as its variant 0 (what the preference panel
    draws). Raises :class:`~mentalsim.factory.campaigns.UnknownCampaignError` for an unknown
    campaign or scene."""
    campaign = find_campaign(session, campaign_name)
    data = session.scalar(
        select(Variant.scene_json)
        .join(SceneRow, SceneRow.id == Variant.scene_id)
        .where(SceneRow.campaign_id == campaign.id, SceneRow.index == scene_index)
        .order_by(Variant.variant)
        .limit(1)
    )
    if data is None:
        raise UnknownCampaignError(f"campaign {campaign_name!r} has no scene {scene_index}")
    return parse_scene(data)


def replay(
    scene: Scene,
    order: list[str] | str,
    *,
    seed: int = 0,
    champions: Champions | None = None,
    time_budget: float = DEFAULT_BUDGET,
    executor=None,
) -> dict[str, Any]:
    """``order`` (see :func:`mentalsim.whatif.resolve`) carried out once in ``scene`` under the
    noise draw of ``seed``: :meth:`mentalsim.whatif.WhatIf.to_dict` with its trajectories, the
    scene and its :func:`drawable_geometry`."""
    answer = simulate(
        scene, order, seed=seed, trajectories=True, champions=champions,
        time_budget=time_budget, executor=executor,
    )  # fmt: skip
    return {
        **answer.to_dict(trajectories=True),
        "scene": scene.to_dict(),
        "geometry": drawable_geometry(scene),
    }
