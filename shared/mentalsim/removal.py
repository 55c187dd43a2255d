"""One removal, carried out the same way by the planner and by execution (Algorithm 3, l. 3-9).

The search tree (:mod:`mentalsim.planner`) and a robot carrying out a given order
(:mod:`mentalsim.damage`) remove an object with :func:`remove_object` and charge it with
:func:`removal_cost`, so an order costs the same in both under the same
:class:`~mentalsim.noise.NoiseDraw`:

1. the robot looks at the object where it lies now and lists its plannable grasps
   (:func:`mentalsim.grasping.grasp_candidates`, with this draw's noise for this object's
   attempt);
2. of those, the one whose approach passes the other objects is carried out
   (:meth:`mentalsim.simulation.Physics.choose_grasp`); none reachable is a planning failure;
3. if the approach pushed the object away (more than 2 cm or 0.2 rad, Section 6.2.3), the
   robot looks again and grasps once more from where it lies: one re-grasp, whose cost is what
   both attempts moved. A second push leaves the object where it is (``active_moved``).

A node costs Eq. 3.1 saturated at :data:`~mentalsim.cost.NODE_COST_CAP`; the objects that fell
out of the workspace are reported apart (``Removal.out_of_workspace``) and priced by
:func:`mentalsim.cost.sequence_damage`.
"""

from __future__ import annotations

import numpy as np

from mentalsim.cost import DEFAULT_WEIGHTS, NODE_COST_CAP, node_cost
from mentalsim.errors import SceneError
from mentalsim.grasping import grasp_candidates
from mentalsim.noise import NoiseDraw
from mentalsim.scene import Scene
from mentalsim.simulation import Physics, Removal

ATTEMPTS = 2  # the first grasp and one re-grasp


def start_scene(physics: Physics, scene: Scene, draw: NoiseDraw) -> None:
    """Put the world as ``draw`` has it into ``physics`` and let it settle.

    Raises
    ------
    SceneError
        If an object leaves the workspace while the scene settles.
    """
    world, friction = draw.perceive(scene)
    physics.reset(world, friction)
    physics.settle(scene.ids)
    for object_id in scene.ids:
        if not physics.in_workspace(object_id):
            raise SceneError(
                f"object {object_id!r} is not stable: it leaves the workspace when the scene "
                "settles"
            )


def remove_object(
    physics: Physics,
    scene: Scene,
    active: str,
    passive: list[str],
    draw: NoiseDraw,
    *,
    watch: bool = False,
) -> Removal | None:
    """Remove ``active`` with at most one re-grasp; ``None``: no grasp could be planned.

    The passive objects' trajectories of both attempts are joined, so a re-grasp costs what
    the push moved too. ``Removal.active_moved`` is true when the re-grasp pushed it as well
    (or found no grasp): the object is still in the scene. ``watch`` records the active object
    and the gripper too (``Removal.watched``), for a replay.
    """
    shape = scene.object(active).type.shape
    removal = None
    for attempt in range(ATTEMPTS):
        pose = physics.pose(active)
        rng = draw.grasp_rng(active, attempt)
        candidates = grasp_candidates(shape, pose[:3], pose[3:], scene.scenario, rng, draw.noise)
        grasp = physics.choose_grasp(candidates, passive)
        if grasp is None:
            return removal
        this = physics.remove(active, grasp, passive, watch=watch)
        if removal is not None:
            this.trajectories = {
                p: np.concatenate([removal.trajectories[p], this.trajectories[p][1:]])
                for p in passive
            }
            this.watched = {
                k: np.concatenate([removal.watched[k], v[1:]]) for k, v in this.watched.items()
            }
            this.regrasped = True
        removal = this
        if not removal.active_moved:
            break
    return removal


def removal_cost(physics: Physics, removal: Removal, weights=DEFAULT_WEIGHTS) -> float:
    """The node's cost: Eq. 3.1 over the passive objects, saturated at ``NODE_COST_CAP``."""
    passive = {p: (physics.model_points(p), poses) for p, poses in removal.trajectories.items()}
    return min(node_cost(passive, weights=weights).cost, NODE_COST_CAP)
