"""Damage of a removal order carried out in simulation, and simple orders to compare with.

:func:`execute` plays one given order in physics under one draw of the noise a real robot
meets, as the robot would carry it out: no search, and every removal exactly as the planner
simulates it (:mod:`mentalsim.removal`: the same grasp choice, the same one re-grasp, the same
saturated node cost), so an order the planner costs at c under a draw costs c here under the
same draw. What the planner prunes has to be lived with here: an object that is still pushed
away after its re-grasp, or has no plannable grasp, is tried again after the others, and an
object that falls out of the workspace is lost. :data:`BASELINES` are the orders a user might
pick without mental simulation.

With ``replay_fps`` an execution also keeps what a viewer needs to replay it (issue 17): the
settled start, and for every removal the poses of the objects, the active one and the gripper,
sampled at that rate of simulated time.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from mentalsim.cost import DEFAULT_WEIGHTS, sequence_damage
from mentalsim.noise import Noise, NoiseDraw
from mentalsim.removal import removal_cost, remove_object, start_scene
from mentalsim.scene import Scene
from mentalsim.simulation import TIMESTEP, Physics

Pose = list[float] | None  # (x, y, z, qx, qy, qz, qw); None: out of the scene (removed, lost)


@dataclass
class Step:
    """One attempt at one object, in the order carried out."""

    object: str
    outcome: str  # "removed", "pushed" (pushed away: tried again later), "no_grasp", "failed"
    cost: float | None = None  # its node cost; None: not a node (no grasp, or the last object)
    lost: list[str] = field(default_factory=list)  # objects it pushed out of the workspace
    # with ``replay_fps``: object id (and "gripper") -> its sampled poses during this attempt
    frames: dict[str, list[Pose]] = field(default_factory=dict)


@dataclass
class Execution:
    """One removal order carried out in simulation."""

    sequence: list[str]  # the order as carried out (objects tried again come later)
    cost: float  # summed node costs (Section 3.1), lost objects not included
    node_costs: list[float] = field(default_factory=list)
    lost: list[str] = field(default_factory=list)  # fell out of the workspace
    failures: list[str] = field(default_factory=list)  # could not be removed at all
    final_poses: dict[str, list[float]] = field(default_factory=dict)  # objects not in ``active``
    steps: list[Step] = field(default_factory=list)
    start_poses: dict[str, list[float]] = field(default_factory=dict)  # settled, with replay_fps

    @property
    def damage(self) -> float:
        """The node costs plus ``LOST_COST`` per lost object (:func:`cost.sequence_damage`)."""
        return sequence_damage(self.node_costs, len(self.lost))


def _draw_of(rng, noise, draw) -> NoiseDraw:
    if draw is not None:
        return draw
    if rng is None:
        raise ValueError("carrying out an order needs an rng or a draw")
    return NoiseDraw.from_rng(rng, Noise() if noise is None else noise)


def execute(
    scene: Scene,
    sequence: list[str],
    *,
    rng: np.random.Generator | None = None,
    noise: Noise | None = None,
    weights=DEFAULT_WEIGHTS,
    draw: NoiseDraw | None = None,
    active: list[str] | None = None,
    replay_fps: float | None = None,
) -> Execution:
    """Carry out ``sequence`` (every object of ``scene``, or of ``active``, once) under one draw.

    The draw is ``NoiseDraw.from_rng(rng, noise)`` (``noise`` defaults to ``Noise()``), as in
    :func:`mentalsim.planner.plan`, or ``draw`` itself. Objects not in ``active`` stay in the
    scene as passive objects throughout (a cluster, Section 6.1.3). ``replay_fps`` keeps the
    start and every step's poses at that many frames per simulated second (the costs are the
    same with and without).

    Raises
    ------
    ValueError
        If ``sequence`` is not an order of the scene's objects.
    SceneError
        If the drawn world does not settle inside the workspace.
    """
    draw = _draw_of(rng, noise, draw)
    return execute_many(
        scene, [sequence], draw=draw, weights=weights, active=active, replay_fps=replay_fps
    )[0]


def execute_many(
    scene: Scene,
    sequences: list[list[str]],
    *,
    draw: NoiseDraw,
    weights=DEFAULT_WEIGHTS,
    active: list[str] | None = None,
    replay_fps: float | None = None,
) -> list[Execution]:
    """Carry out each of ``sequences`` under the same draw; the same as :func:`execute` for each.

    Orders that begin alike share the simulation of their common beginning: the state after it
    is saved and restored for each continuation, as the planner's search tree does.
    """
    objects = scene.ids if active is None else active
    for sequence in sequences:
        if sorted(sequence) != sorted(objects) or not set(objects) <= set(scene.ids):
            raise ValueError(f"sequence {sequence} is not an order of the scene's objects")
    if replay_fps is not None and not 0 < replay_fps <= 1 / TIMESTEP:
        raise ValueError(f"replay_fps must be in (0, {1 / TIMESTEP:g}], got {replay_fps}")
    trie: dict = {}
    for k, sequence in enumerate(sequences):
        node = trie
        for object_id in sequence:
            node = node.setdefault(object_id, {})
        node[None] = k  # a complete order ends here
    results: list[Execution | None] = [None] * len(sequences)
    with Physics(scene) as physics:
        start_scene(physics, scene, draw)
        extra = [i for i in scene.ids if i not in set(objects)]
        run = _Run(physics, scene, draw, weights, extra, replay_fps)
        if replay_fps is not None:
            run.done.start_poses = {i: _rounded(physics.pose(i)) for i in scene.ids}
        run.walk(trie, set(objects), results)
    return results


def _rounded(pose) -> list[float]:
    return [round(float(v), 4) for v in pose]  # 0.1 mm, 1e-4 of a unit quaternion


def _frames(removal, every: int) -> dict[str, list[Pose]]:
    """A removal's recorded poses, every ``every``-th step and the last; parked ones as None."""
    frames = {}
    for object_id, poses in {**removal.trajectories, **removal.watched}.items():
        rows = list(range(0, len(poses), every))
        if rows[-1] != len(poses) - 1:
            rows.append(len(poses) - 1)
        frames[object_id] = [
            None if poses[r, 2] < _PARKED_BELOW else _rounded(poses[r]) for r in rows
        ]
    return frames


_PARKED_BELOW = -5.0  # metres: a taken-out object rests far below (Physics.park)


class _Run:
    """One execution in progress: what has been done, and the objects tried once and left."""

    def __init__(self, physics, scene, draw, weights, extra, replay_fps=None):
        self.physics, self.scene, self.draw, self.weights = physics, scene, draw, weights
        self.done = Execution(sequence=[], cost=0.0)
        self.extra = extra  # objects outside the planned cluster: always passive
        self.deferred: list[str] = []  # pushed away or without a grasp: tried after the others
        self.replay_fps = replay_fps

    def copy(self) -> _Run:
        other = _Run(
            self.physics, self.scene, self.draw, self.weights, list(self.extra), self.replay_fps
        )
        done = self.done
        other.done = Execution(
            list(done.sequence), done.cost, list(done.node_costs), list(done.lost),
            list(done.failures), steps=list(done.steps), start_poses=done.start_poses,
        )  # fmt: skip
        other.deferred = list(self.deferred)
        return other

    def walk(self, node: dict, rest: set[str], results: list) -> None:
        """Carry out every order of the trie ``node``; ``rest``: objects not yet taken."""
        children = [k for k in node if k is not None]
        state = self.physics.save() if len(children) > 1 else None
        for object_id in children:
            run = self.copy() if state is not None else self
            if state is not None:
                self.physics.restore(state)
            run.take(object_id, rest - {object_id}, retry=False)
            run.walk(node[object_id], rest - {object_id}, results)
        if state is not None:
            self.physics.discard(state)
        if None in node:
            while self.deferred:
                self.take(self.deferred.pop(0), set(), retry=True)
            self.done.final_poses = {i: self.physics.pose(i).tolist() for i in self.extra}
            results[node[None]] = self.done

    def take(self, active: str, rest: set[str], *, retry: bool) -> None:
        """Remove ``active`` (``rest``: objects still to take after it), as the robot would."""
        done, physics = self.done, self.physics
        if active in done.lost:
            return
        waiting = set(rest) | set(self.deferred) | set(done.failures) | set(self.extra)
        passive = [i for i in self.scene.ids if i in waiting and i not in done.lost]
        if not passive:  # the last object disturbs nothing: not a node (Eq. 6.1)
            done.sequence.append(active)
            done.steps.append(Step(active, "removed"))
            return
        watch = self.replay_fps is not None
        removal = remove_object(physics, self.scene, active, passive, self.draw, watch=watch)
        step = Step(active, "no_grasp")
        if removal is not None:
            cost = removal_cost(physics, removal, self.weights)
            step.cost, step.lost = cost, list(removal.out_of_workspace)
            if watch:
                step.frames = _frames(removal, max(1, round(1 / (self.replay_fps * TIMESTEP))))
            done.node_costs.append(cost)
            done.cost += cost
            for object_id in removal.out_of_workspace:
                physics.park(object_id)
                done.lost.append(object_id)
            fallen = set(removal.out_of_workspace)
            self.deferred = [i for i in self.deferred if i not in fallen]
            done.failures = [i for i in done.failures if i not in fallen]
            self.extra = [i for i in self.extra if i not in fallen]
        if removal is not None and not removal.active_moved:
            done.sequence.append(active)
            step.outcome = "removed"
        elif retry:
            done.failures.append(active)
            step.outcome = "failed"
        else:
            self.deferred.append(active)
            step.outcome = "pushed" if removal is not None else "no_grasp"
        done.steps.append(step)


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
