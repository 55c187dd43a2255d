"""Scenes with more than four objects (Section 6.1.3): plan cluster by cluster.

The tree grows factorially with the number of objects (Eq. 6.1), so a larger scene is split
into spatial clusters of at most four objects: agglomerative clustering of the object centres
that always merges the closest pair of clusters whose union still fits. Clusters are handled
nearest to the robot's shoulder first, which for the right-handed PR2 means right before left.
Each cluster is planned with every other object still simulated (as passive objects that count
in the cost), starting from the state the previous clusters' best sequence left behind.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TypeVar

import numpy as np

from mentalsim.planner import PlanResult, plan, pruned_counts
from mentalsim.scene import Scene

MAX_CLUSTER = 4

R = TypeVar("R")


def clusters(scene: Scene, max_size: int = MAX_CLUSTER) -> list[list[str]]:
    """The scene's objects in clusters of at most ``max_size``, in the order to handle them."""
    groups = [[o.id] for o in scene.objects]
    centre = {o.id: np.asarray(o.position) for o in scene.objects}

    def gap(a: list[str], b: list[str]) -> float:
        return min(float(np.linalg.norm(centre[i] - centre[j])) for i in a for j in b)

    while True:
        pairs = [
            (gap(a, b), i, j)
            for i, a in enumerate(groups)
            for j, b in enumerate(groups)
            if i < j and len(a) + len(b) <= max_size
        ]
        if not pairs:
            break
        _, i, j = min(pairs)
        groups[i] = groups[i] + groups.pop(j)
    shoulder = np.asarray(scene.scenario.shoulder)
    order = {o.id: k for k, o in enumerate(scene.objects)}

    def distance(group: list[str]) -> float:
        return float(np.linalg.norm(np.mean([centre[i] for i in group], axis=0) - shoulder))

    return [sorted(g, key=order.get) for g in sorted(groups, key=distance)]


def _rest(current: Scene, group: list[str], final: dict) -> Scene:
    """The objects of ``current`` outside ``group``, each at its ``final`` pose if it has one;
    none outside: ``current``."""
    removed = set(group)
    left = [o for o in current.objects if o.id not in removed]
    if not left:
        return current
    return current.with_objects(
        o.with_pose(final[o.id][:3], final[o.id][3:]) if o.id in final else o for o in left
    )


def by_cluster(
    scene: Scene,
    step: Callable[[Scene, list[str]], tuple[R, dict | None]],
) -> list[R]:
    """The results of ``scene``'s clusters handled in turn (Section 6.1.3): its
    :func:`clusters` above :data:`MAX_CLUSTER` objects, else one group of all.

    ``step(current, group)`` handles one cluster in ``current``, the scene as the earlier
    clusters left it, and returns its result and the final poses of the other objects
    (``None``: the cluster failed, stop there). The next cluster's scene is the objects
    outside ``group`` at their final poses (those without one where they were), so ``current``
    holds this and the later clusters' objects.
    """
    groups = clusters(scene) if len(scene.objects) > MAX_CLUSTER else [scene.ids]
    results: list[R] = []
    current = scene
    for group in groups:
        result, final = step(current, group)
        results.append(result)
        if final is None:
            break
        current = _rest(current, group, final)
    return results


def plan_scene(scene: Scene, **options) -> PlanResult:
    """Plan any scene: directly up to four objects, cluster by cluster above that.

    ``options`` are those of :func:`mentalsim.planner.plan` (``rng``, ``noise``, ``weights``,
    ``exhaustive``). The returned totals add up the clusters' searches; the second-ranked
    sequence is the first cluster's runner-up followed by the other clusters' best.
    """
    if len(scene.objects) <= MAX_CLUSTER:
        return plan(scene, **options)

    def step(current: Scene, group: list[str]) -> tuple[PlanResult, dict | None]:
        part = plan(current, active=group, **options)
        return part, part.final_poses if part.sequence is not None else None

    parts = by_cluster(scene, step)
    feasible = parts[-1].sequence is not None  # the walk stops at the first cluster that fails
    sequence = [i for p in parts for i in p.sequence] if feasible else None
    node_costs = [c for p in parts for c in p.node_costs] if feasible else []
    second = parts[0]
    rest = [i for p in parts[1:] for i in (p.sequence or [])]
    return PlanResult(
        sequence=sequence,
        cost=sum(p.cost for p in parts) if feasible else math.inf,
        node_costs=node_costs,
        second_sequence=second.second_sequence + rest if second.second_sequence else None,
        second_cost=second.second_cost + sum(p.cost for p in parts[1:]),
        second_node_costs=second.second_node_costs + [c for p in parts[1:] for c in p.node_costs],
        total_nodes=sum(p.total_nodes for p in parts),
        simulated_nodes=sum(p.simulated_nodes for p in parts),
        significant_nodes=sum(p.significant_nodes for p in parts),
        pruned=pruned_counts(*(p.pruned for p in parts)),
        seconds=sum(p.seconds for p in parts),
        physics_seconds=sum(p.physics_seconds for p in parts),
        final_poses={},
        relaxed=any(p.relaxed for p in parts),
        lost=[i for p in parts for i in p.lost],
        complete=all(p.complete for p in parts),
        regrasps=sum(p.regrasps for p in parts),
    )
