"""Subconscious preference patterns of a scene (Section 6.2.4, Figs. 11-12).

Over the planning repetitions of a scene: the histogram of first-ranked sequences, each with
its Kendall's τ and preference-weighted τ_w (Eq. 4.6-4.10) against the most frequent one
(Fig. 11-12, centre), and the preference weights w_ij (Eq. 4.5, right). The scene is drawn as
the convex outlines of its objects seen from the top (x, y) and from the front (y, z).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from typing import Any

import numpy as np
from scipy.spatial import ConvexHull
from sqlalchemy import select
from sqlalchemy.orm import Session

from mentalsim.factory.campaigns import UnknownCampaignError, find_campaign
from mentalsim.factory.storage import Sample, Variant
from mentalsim.factory.storage import Scene as SceneRow
from mentalsim.metrics import kendall_tau, order_to_ranks, preference_weights, weighted_kendall_tau
from mentalsim.scene import Scene, parse_scene


def first_ranked(orders: Sequence[Sequence[int]]) -> list[tuple[tuple[int, ...], int]]:
    """Distinct orders of label indices with their counts, most frequent first.

    Ties go to the lexicographically smallest order, the rule of
    :func:`mentalsim.factory.training.reference_rankings`.
    """
    counts = Counter(map(tuple, orders))
    return [(s, counts[s]) for s in sorted(counts, key=lambda s: (-counts[s], s))]


def preference_pattern(labels: list[str], sequences: Sequence[Sequence[str]]) -> dict[str, Any]:
    """w_ij and the histogram of first-ranked sequences with τ and τ_w against the first.

    ``labels`` are the scene's objects (label order); ``sequences`` the planned removal orders
    of the repetitions (object ids, first removed first), the infeasible ones left out.
    """
    if not sequences:
        return {"labels": labels, "repetitions": 0, "weights": None, "histogram": []}
    index = {label: i for i, label in enumerate(labels)}
    orders = np.array([[index[o] for o in s] for s in sequences])
    w = preference_weights(orders, len(labels))
    histogram = first_ranked(orders)
    ranks = order_to_ranks(np.array([s for s, _ in histogram]))
    tau = np.atleast_1d(kendall_tau(ranks, ranks[0]))
    tau_w = np.atleast_1d(weighted_kendall_tau(ranks, ranks[0], w))
    return {
        "labels": labels,
        "repetitions": len(sequences),
        "weights": w.tolist(),
        "histogram": [
            {"sequence": [labels[i] for i in s], "count": c, "tau": float(t), "tau_w": float(tw)}
            for (s, c), t, tw in zip(histogram, tau, tau_w, strict=True)
        ],
    }


def _outline(points: np.ndarray) -> list[list[float]]:
    try:
        hull = ConvexHull(points)
    except Exception:  # noqa: BLE001 - degenerate (flat) projection: keep its extreme points
        lo, hi = points.min(axis=0), points.max(axis=0)
        return [[float(lo[0]), float(lo[1])], [float(hi[0]), float(hi[1])]]
    return [[round(float(x), 4), round(float(y), 4)] for x, y in points[hull.vertices]]


def scene_views(scene: Scene) -> dict[str, dict[str, Any]]:
    """Per object: its type and convex outline from the top ``[[x, y], ...]`` and the front
    ``[[y, z], ...]`` (the robot looks along +x into the container or shelf)."""
    views = {}
    for o in scene.objects:
        points = o.world_points()
        views[o.id] = {
            "type": o.type.name,
            "top": _outline(points[:, [0, 1]]),
            "front": _outline(points[:, [1, 2]]),
        }
    return views


def campaign_patterns(session: Session, campaign_name: str, scene_index: int) -> dict[str, Any]:
    """The preference pattern of one base scene of a campaign, over all its variants' samples.

    Pooling the variants is how the trainer builds a test scene's reference ranking; the
    drawing shows variant 0. Raises :class:`UnknownCampaignError` for an unknown campaign or scene.
    """
    campaign = find_campaign(session, campaign_name)
    variants = session.scalars(
        select(Variant)
        .join(SceneRow, SceneRow.id == Variant.scene_id)
        .where(SceneRow.campaign_id == campaign.id, SceneRow.index == scene_index)
        .order_by(Variant.variant)
    ).all()
    if not variants:
        raise UnknownCampaignError(f"campaign {campaign_name!r} has no scene {scene_index}")
    scene = parse_scene(variants[0].scene_json)
    sequences = session.scalars(
        select(Sample.sequence)
        .where(Sample.variant_id.in_([v.id for v in variants]))
        .order_by(Sample.id)
    ).all()
    labels = scene.ids
    complete = [s for s in sequences if s is not None and sorted(s) == sorted(labels)]
    return {
        "scene": scene_index,
        "scenario": scene.scenario.name,
        "names": [scene.object(i).type.name for i in labels],
        **preference_pattern(labels, complete),
        "views": scene_views(scene),
    }
