"""Scene features (Section 4.3, Table 1): 23n + 17p values describing one scene.

The features describe the scene's initial state after it has settled in the simulation (the
state the planner starts from), for n objects and p = n(n-1)/2 pairs, in the canonical label
order of the scene's objects (:func:`mentalsim.scene.canonical_order`). Slot ``obj<k>`` is the
k-th object in that order, pair ``obj<i>-obj<j>`` (i < j) its two objects; names are built from
slots, not ids, so every scene of one object set has the same feature names.

Per object (23): pose (6), vectors to the workspace bottom (3), to its back (3) and to the
gripper's start (3), the visibility score rho_vis (1), axis-aligned (3) and oriented (3)
bounding-box size, free space (1). Per pair (17): distance vector (3), Euclidean distance (1),
contact point (3), contact normal (3), contact force (1), and the attentional vector sum for
six prepositions (6). All pair vectors point from the second object to the first
(``obj<j>`` -> ``obj<i>``), and the prepositions read "obj<i> is <preposition> obj<j>".
Units: metres, radians, newtons; rho_vis is a probability density (1 / unit of r_vis).
See ``docs/features.md``.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from mentalsim.catalogue import Shape
from mentalsim.errors import CalibrationError
from mentalsim.scene import Scene
from mentalsim.simulation import Physics
from mentalsim.spatial_relations import PREPOSITIONS, spatial_relations
from mentalsim.visibility import (
    VisibilityCalibration,
    load_calibration,
    scenario_key,
    visibility_ratios,
)

_XYZ = ("x", "y", "z")
OBJECT_FEATURES = (
    *(f"pose.{a}" for a in (*_XYZ, "roll", "pitch", "yaw")),
    *(f"to_bottom.{a}" for a in _XYZ),
    *(f"to_back.{a}" for a in _XYZ),
    *(f"to_gripper.{a}" for a in _XYZ),
    "rho_vis",
    *(f"aabb.{a}" for a in _XYZ),
    *(f"obb.{a}" for a in _XYZ),
    "free_space",
)
"""Names of the 23 features of one object, after its slot (``obj0.pose.x``)."""

PAIR_FEATURES = (
    *(f"delta.{a}" for a in _XYZ),
    "distance",
    *(f"contact.point.{a}" for a in _XYZ),
    *(f"contact.normal.{a}" for a in _XYZ),
    "contact.force",
    *(f"avs.{p}" for p in PREPOSITIONS),
)
"""Names of the 17 features of one pair, after its slots (``obj0-obj1.avs.above``)."""

CONTACT_DISTANCE = 0.001  # metres: contact points further apart than this are not touching


def slot_names(n: int) -> list[str]:
    """The label slots ``obj0`` .. ``obj<n-1>``."""
    return [f"obj{k}" for k in range(n)]


def pairs(n: int) -> list[tuple[int, int]]:
    """The p = n(n-1)/2 slot pairs (i, j), i < j, in feature order."""
    return [(i, j) for i in range(n) for j in range(i + 1, n)]


def feature_names(n: int) -> list[str]:
    """The 23n + 17p feature names of a scene of n objects, in feature order."""
    slots = slot_names(n)
    names = [f"{slot}.{feature}" for slot in slots for feature in OBJECT_FEATURES]
    names += [f"{slots[i]}-{slots[j]}.{feature}" for i, j in pairs(n) for feature in PAIR_FEATURES]
    return names


@dataclass(frozen=True)
class SceneFeatures:
    """The feature vector of one scene.

    Attributes
    ----------
    names : tuple of str
        One name per value (:func:`feature_names`).
    values : ndarray of shape (23n + 17p,)
    slots : dict of str to str
        Label slot (``obj0``, ...) -> object id, in canonical label order.
    """

    names: tuple[str, ...]
    values: np.ndarray
    slots: dict[str, str]

    def to_dict(self) -> dict[str, Any]:
        return {"names": list(self.names), "values": self.values.tolist(), "slots": self.slots}


def scene_features(
    scene: Scene,
    *,
    visibility: VisibilityCalibration | None = None,
    cache_dir: str | Path | None = None,
    progress: bool = False,
) -> SceneFeatures:
    """The features of a scene's initial settled state.

    Parameters
    ----------
    scene : Scene
        A validated scene (its objects in canonical label order).
    visibility : VisibilityCalibration, optional
        The visibility mixtures; by default the shipped or cached calibration of the scene's
        scenario, calibrated now for the object types it lacks
        (:func:`mentalsim.visibility.load_calibration`).
    cache_dir : path, optional
        Where computed calibrations are cached (default ``var/visibility``).
    progress : bool
        Show a progress bar if a calibration has to be computed.
    """
    if visibility is None:
        types = [o.type for o in scene.objects]
        visibility = load_calibration(scene.scenario, types, cache_dir=cache_dir, progress=progress)
    with Physics(scene) as physics:
        physics.settle(scene.ids)
        return physics_features(physics, visibility)


def physics_features(physics: Physics, visibility: VisibilityCalibration) -> SceneFeatures:
    """The features of the scene in a physics' current state.

    The caller has stepped the simulation (contact forces are those of the last step), e.g.
    settled it as :func:`scene_features` does.
    """
    scene, scenario = physics.scene, physics.scenario
    if visibility.scenario_key != scenario_key(scenario):
        raise CalibrationError(
            f"the visibility calibration of {visibility.scenario!r} was made for another "
            f"camera or geometry than scenario {scenario.name!r}"
        )
    objects = [o.with_pose(*np.split(physics.pose(o.id), [3])) for o in scene.objects]
    ids = [o.id for o in objects]
    lo, hi = np.asarray(scenario.workspace_lo), np.asarray(scenario.workspace_hi)
    middle = (lo + hi) / 2
    bottom = np.array([middle[0], middle[1], lo[2]])  # centre of the workspace floor
    back = np.array([hi[0], middle[1], middle[2]])  # centre of the workspace's back face
    gripper = np.asarray(scenario.gripper_start)
    reach = float(np.linalg.norm(hi - lo))  # free space is at most the workspace diagonal
    r_vis = visibility_ratios(physics, scenario.camera)
    values = []
    for k, o in enumerate(objects):
        position = np.asarray(o.position)
        rotation = Rotation.from_quat(o.orientation)
        values += [
            position,
            _euler(rotation),
            bottom - position,
            back - position,
            gripper - position,
            [visibility.rho(o.type, r_vis[k])],
            _aabb_size(o.type.shape, rotation.as_matrix()),
            o.type.shape.extents,
            [physics.surface_distance(o.id, ids[:k] + ids[k + 1 :], reach)],
        ]
    for i, j in pairs(len(objects)):
        delta = np.asarray(objects[i].position) - np.asarray(objects[j].position)
        point, normal, force = physics.contact(ids[i], ids[j], max_distance=CONTACT_DISTANCE)
        values += [
            delta,
            [np.linalg.norm(delta)],
            point,
            normal,
            [force],
            spatial_relations(objects[i], objects[j]),
        ]
    return SceneFeatures(
        tuple(feature_names(len(objects))),
        np.concatenate([np.asarray(v, float) for v in values]),
        dict(zip(slot_names(len(objects)), ids, strict=True)),
    )


def _euler(rotation: Rotation) -> np.ndarray:
    """Roll, pitch, yaw as pybullet's getEulerFromQuaternion. A cylinder lying on its side is at
    gimbal lock (pitch ±π/2): scipy then sets yaw to 0, a defined value, and its warning is noise.
    """
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Gimbal lock detected")
        return rotation.as_euler("xyz")


def _aabb_size(shape: Shape, rotation: np.ndarray) -> np.ndarray:
    """Full extents (m) of the world axis-aligned bounding box of a shape rotated by a matrix."""
    if shape.kind == "box":
        return np.abs(rotation) @ np.asarray(shape.size)
    if shape.kind == "cylinder":
        axis = rotation[:, 2]
        return 2 * shape.radius * np.sqrt(np.clip(1 - axis**2, 0, None)) + shape.height * np.abs(
            axis
        )
    return np.ptp(np.asarray(shape.vertices) @ rotation.T, axis=0)
