"""Damage of a removal order carried out in simulation, and simple orders to compare with.

:func:`execute` plays one given order in physics, with fresh injected noise, as a robot would
carry it out: no search, each node costs what Eq. 3.1 charges for the removal
(:func:`mentalsim.cost.node_cost`), and a sequence costs the sum of its nodes (Section 3.1),
as in the planner. What the planner prunes has to be lived with here: an active object pushed
away during the approach is grasped again once from where it lies, an object without a
plannable grasp is tried again after the others, and an object that falls out of the workspace
is lost (it costs what its fall swept). :data:`BASELINES` are the orders a user might pick
without mental simulation.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from mentalsim.cost import DEFAULT_WEIGHTS, node_cost
from mentalsim.noise import Noise
from mentalsim.planner import perturbed, remove_object
from mentalsim.scene import Scene
from mentalsim.simulation import Physics


@dataclass
class Execution:
    """One removal order carried out in simulation."""

    sequence: list[str]  # the order as carried out (objects tried again come later)
    cost: float  # summed node costs
    node_costs: list[float] = field(default_factory=list)
    lost: list[str] = field(default_factory=list)  # fell out of the workspace
    failures: list[str] = field(default_factory=list)  # could not be removed at all


def execute(
    scene: Scene,
    sequence: list[str],
    *,
    rng: np.random.Generator,
    noise: Noise | None = None,
    weights=DEFAULT_WEIGHTS,
) -> Execution:
    """Carry out ``sequence`` (every object of ``scene`` once) with noise drawn from ``rng``."""
    if sorted(sequence) != sorted(scene.ids):
        raise ValueError(f"sequence {sequence} is not an order of the scene's objects")
    noise = Noise() if noise is None else noise
    done = Execution(sequence=[], cost=0.0)
    with Physics(scene) as physics:
        noisy, friction = perturbed(scene, rng, noise)
        physics.reset(noisy, friction)
        physics.settle(scene.ids)
        pending, retried = list(sequence), set()
        while pending:
            active = pending.pop(0)
            passive = pending + done.failures  # a failed object stays in the scene
            if not passive:  # the last object disturbs nothing: not a node (Eq. 6.1)
                done.sequence.append(active)
                break
            removal = remove_object(physics, scene, active, passive, rng, noise, regrasp=True)
            if removal is not None:
                cost = node_cost(
                    {p: (physics.model_points(p), removal.trajectories[p]) for p in passive},
                    weights=weights,
                ).cost
                done.node_costs.append(cost)
                done.cost += cost
                for object_id in removal.out_of_workspace:
                    physics.park(object_id)
                    done.lost.append(object_id)
                fallen = set(removal.out_of_workspace)
                pending = [i for i in pending if i not in fallen]
                done.failures = [i for i in done.failures if i not in fallen]
            if removal is not None and not removal.active_moved:
                done.sequence.append(active)
            elif active not in retried:
                retried.add(active)
                pending.append(active)
            else:
                done.failures.append(active)
    return done


def _random(scene: Scene, rng: np.random.Generator) -> list[str]:
    return [scene.ids[i] for i in rng.permutation(len(scene.ids))]


def _highest_first(scene: Scene, rng: np.random.Generator) -> list[str]:
    """Highest centroid first: what Section 6.2.4 finds the planner mostly prefers."""
    return [o.id for o in sorted(scene.objects, key=lambda o: -o.position[2])]


def _nearest_first(scene: Scene, rng: np.random.Generator) -> list[str]:
    """Nearest to where the gripper starts every approach first."""
    start = np.asarray(scene.scenario.gripper_start)
    distance = {o.id: float(np.linalg.norm(np.asarray(o.position) - start)) for o in scene.objects}
    return sorted(scene.ids, key=distance.__getitem__)


#: Orders chosen without mental simulation: ``strategy(scene, rng) -> sequence``.
BASELINES: dict[str, Callable[[Scene, np.random.Generator], list[str]]] = {
    "random": _random,
    "highest_first": _highest_first,
    "nearest_first": _nearest_first,
}
