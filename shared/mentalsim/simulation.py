"""The physics of mental simulation (Algorithm 3, lines 3-9), one pybullet client per object.

:class:`Physics` owns a DIRECT-mode pybullet client with the scenario's static geometry, the
scene's objects and a gripper body, and answers the planner's questions by name: settle the
scene, save and restore a state, remove an object and report what happened to the others.

A removal (:meth:`Physics.remove`) puts the gripper at the pre-grasp pose (the arm gets there
around the other objects, as a motion planner would: :meth:`Physics.choose_grasp` only offers
grasps whose pre-grasp pose is free), drives it along the face normal to the grasp point
(physics decides what happens to objects in that path), grasps, lifts and extracts the object
out of the workspace towards the robot, releases it, and lets the scene settle. Every passive
object's pose is recorded at every step. Free-space stretches of a motion, where the swept
bounding box touches nothing, are skipped by teleporting: they cannot change the outcome.

Determinism: ``deterministicOverlappingPairs`` makes a restored state simulate exactly as the
first time, whatever ran in between (``docs/facts.md#deterministic-restores``). A closed
``Physics`` empties its client (``resetSimulation``) and keeps it for the next one in the same
process: connecting costs about 11 ms, and an emptied client simulates exactly as a new one.
The spare clients and the stdout redirect around a connect are locked: the API creates
``Physics`` in many threads at once. The scene features keep idle built worlds in the process
(:func:`reused_physics`), each used by one thread at a time: a world loaded with a scene of
the same object types (:meth:`Physics.load`) keeps its statics and simulates bitwise as a new
one.
"""

from __future__ import annotations

import contextlib
import ctypes
import math
import os
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from functools import partial

import numpy as np
from scipy.spatial.transform import Rotation

from mentalsim.catalogue import Shape
from mentalsim.errors import SceneError
from mentalsim.grasping import APPROACH_OFFSET, Grasp
from mentalsim.scene import Scene, SceneObject

_LIBC = ctypes.CDLL(None)
_OUTPUT_LOCK = threading.Lock()  # fd 1 is the process's: one redirect at a time (E4)


@contextlib.contextmanager
def _quiet_output(fds=(1,)):
    """Silence what pybullet's C code prints on import and connect: stdout may carry JSON.

    Threads take turns: overlapping redirects would restore each other's /dev/null for good.
    """
    with _OUTPUT_LOCK:
        sys.stdout.flush()
        sys.stderr.flush()
        saved = [os.dup(fd) for fd in fds]
        try:
            with open(os.devnull, "w") as devnull:
                for fd in fds:
                    os.dup2(devnull.fileno(), fd)
                yield
        finally:
            _LIBC.fflush(None)  # C's stdio buffers still hold the text: drop it into /dev/null
            for fd, copy in zip(fds, saved, strict=True):
                os.dup2(copy, fd)
                os.close(copy)


with _quiet_output(fds=(1, 2)):  # the import prints its build time
    import pybullet
    from pybullet_utils.bullet_client import BulletClient

TIMESTEP = 1.0 / 240.0  # seconds
GRAVITY = -9.8  # m/s², as in the original worlds
PENETRATION_TOLERANCE = 0.005  # metres two bodies of a given scene may overlap
OUT_OF_WORKSPACE_TOLERANCE = 0.02  # metres an object's centre may leave the workspace

GRIPPER_HALF = (0.15, 0.04, 0.04)  # metres: palm and wrist link, long axis = approach axis
_GRIPPER_MASS = 2.0  # kg
_GRIPPER_FORCE = 2000.0  # N, the arm does not stop for a parcel in its way
_GRASP_GAP = 0.003  # metres left between gripper and face at the grasp
_APPROACH_CLEARANCE = 0.005  # metres a free approach keeps from every other object
_APPROACH_SPEED = 0.3  # m/s over the last APPROACH_OFFSET
_EXTRACT_SPEED = 0.6  # m/s
_LIFT = 0.03  # metres the object is lifted before it is pulled out
_EXIT_MARGIN = 0.35  # metres beyond the open front where the object is released
_CLEARANCE = 0.02  # metres: a bounding box this far from every other is in free space
_SKIP_RESOLUTION = 0.01  # metres between samples of a free-space test along a path
_RELEASE_CHECK = 6  # steps between tests whether the extracted object is clear
_MOVED_TRANSLATION = 0.02  # metres: the active object moved during the approach
_MOVED_ROTATION = 0.2  # radians
_REST_LINEAR = 0.005  # m/s below which an object is at rest
_REST_ANGULAR = 0.05  # rad/s
REST_CHECK = 8  # steps between rest tests
_MAX_SETTLE = 1.5  # seconds of settling after a removal
_MAX_INITIAL_SETTLE = 3.0  # seconds of settling of a new scene
_PARKING_Z = -10.0  # metres: removed objects rest on a platform far below the workspace
_PARKING_SPACING = 2.0  # metres between parked objects


_SPARE_CLIENTS: list[BulletClient] = []  # connecting costs ~11 ms, emptying one ~0.1 ms
_MAX_SPARE_CLIENTS = 2
_SPARE_LOCK = threading.Lock()  # the API's threads share the spares (E4)
_WORLDS: list[tuple[tuple, Physics]] = []  # idle built worlds (key, world), last used last
_MAX_WORLDS = 4  # worlds in use at once, and idle worlds kept: each about 25 MiB (issue 16)
_WORLD_TURNS = threading.BoundedSemaphore(_MAX_WORLDS)  # a thread waits for a turn to use one


def _before_fork() -> None:  # no thread is inside a redirect or the pool while it forks
    _OUTPUT_LOCK.acquire()
    _SPARE_LOCK.acquire()


def _after_fork(child: bool) -> None:
    global _WORLD_TURNS
    if child:
        _SPARE_CLIENTS.clear()  # a child starts its own clients
        _WORLDS.clear()  # and its own worlds
        _WORLD_TURNS = threading.BoundedSemaphore(_MAX_WORLDS)  # no other thread holds one
    _SPARE_LOCK.release()
    _OUTPUT_LOCK.release()


os.register_at_fork(
    before=_before_fork,
    after_in_parent=partial(_after_fork, False),
    after_in_child=partial(_after_fork, True),
)


def _take_client() -> BulletClient:
    with _SPARE_LOCK:
        if _SPARE_CLIENTS:
            return _SPARE_CLIENTS.pop()
    with _quiet_output():
        return BulletClient(connection_mode=pybullet.DIRECT)


def _return_client(client: BulletClient) -> None:
    client.resetSimulation()
    with _SPARE_LOCK:
        kept = len(_SPARE_CLIENTS) < _MAX_SPARE_CLIENTS
        if kept:
            _SPARE_CLIENTS.append(client)
    if not kept:
        client.disconnect()


@dataclass
class Removal:
    """What happened when one object was removed."""

    active: str
    trajectories: dict[str, np.ndarray]  # passive id -> poses (m, 7), row 0 = before the removal
    active_moved: bool  # the active object was pushed during the approach (Section 6.2.3)
    out_of_workspace: list[str]  # passive objects that left the workspace
    steps: int = 0
    regrasped: bool = False  # the first grasp pushed the object: this is the second attempt
    # with ``remove(..., watch=True)``: poses (m, 7) of the active object and of "gripper" at
    # the same steps as ``trajectories`` (a replay of the removal, not part of its cost)
    watched: dict[str, np.ndarray] = field(default_factory=dict)


@dataclass
class PhysicsTimer:
    """Wall time spent inside ``stepSimulation``, to report the physics share of planning."""

    seconds: float = 0.0
    steps: int = 0
    extra: dict[str, float] = field(default_factory=dict)


def _pose(position, orientation) -> np.ndarray:
    return np.concatenate([np.asarray(position, float), np.asarray(orientation, float)])


def _quaternion_aligning_x(direction: np.ndarray) -> np.ndarray:
    """Orientation whose local x axis points along ``direction`` (local z kept near world up)."""
    x = direction / np.linalg.norm(direction)
    up = np.array([0.0, 0.0, 1.0]) if abs(x[2]) < 0.95 else np.array([0.0, 1.0, 0.0])
    y = np.cross(up, x)
    y /= np.linalg.norm(y)
    z = np.cross(x, y)
    return np.asarray(pybullet.getQuaternionFromEuler(_euler_xyz(np.column_stack([x, y, z]))))


def _euler_xyz(matrix: np.ndarray) -> tuple[float, float, float]:
    """pybullet's (roll, pitch, yaw) of a rotation matrix (R = Rz(yaw) Ry(pitch) Rx(roll))."""
    pitch = float(np.arcsin(-np.clip(matrix[2, 0], -1.0, 1.0)))
    roll = float(np.arctan2(matrix[2, 1], matrix[2, 2]))
    yaw = float(np.arctan2(matrix[1, 0], matrix[0, 0]))
    return roll, pitch, yaw


def _boxes_overlap(lo_a, hi_a, lo_b, hi_b, margin: float) -> bool:
    return bool(np.all(lo_a - margin <= hi_b) and np.all(lo_b - margin <= hi_a))


class Physics:
    """A scene in its own pybullet client.

    Parameters
    ----------
    scene : Scene
        The scenario and the objects at their poses.
    friction : dict of str to float, optional
        Per-object friction coefficients replacing the catalogue's (repetition noise).
    validate : bool
        Refuse a scene whose bodies interpenetrate by more than ``PENETRATION_TOLERANCE``.
    """

    def __init__(
        self, scene: Scene, *, friction: dict[str, float] | None = None, validate: bool = True
    ):
        self.scenario = scene.scenario
        self.timer = PhysicsTimer()
        self._client = _take_client()
        client = self._client
        cid = client._client
        # hot-path calls bound once: BulletClient's per-call attribute lookup costs ~1 µs
        self._step_simulation = partial(pybullet.stepSimulation, physicsClientId=cid)
        self._get_pose = partial(pybullet.getBasePositionAndOrientation, physicsClientId=cid)
        self._get_velocity = partial(pybullet.getBaseVelocity, physicsClientId=cid)
        self._change_constraint = partial(pybullet.changeConstraint, physicsClientId=cid)
        client.setTimeStep(TIMESTEP)
        client.setGravity(0, 0, GRAVITY)
        client.setPhysicsEngineParameter(deterministicOverlappingPairs=1)
        self._statics = [self._static_box(b.centre, b.half_extents) for b in self.scenario.statics]
        self._statics.append(self._static_box((-40.0, 0.0, _PARKING_Z - 0.05), (35.0, 35.0, 0.05)))
        sweep = GRIPPER_HALF[0] + (APPROACH_OFFSET - _GRASP_GAP) / 2
        self._probes = {  # collision shapes of the gripper at the pre-grasp pose, and its approach
            "pregrasp": client.createCollisionShape(pybullet.GEOM_BOX, halfExtents=GRIPPER_HALF),
            "approach": client.createCollisionShape(
                pybullet.GEOM_BOX, halfExtents=(sweep, *GRIPPER_HALF[1:])
            ),
        }
        self._gripper_shape = client.createCollisionShape(
            pybullet.GEOM_BOX,
            halfExtents=GRIPPER_HALF,
            collisionFramePosition=[-GRIPPER_HALF[0], 0, 0],  # body origin = tool tip
        )
        self._add_bodies(scene, friction)
        if validate:
            self._check_interpenetration()

    def load(self, scene: Scene) -> None:
        """Make this world ``scene``'s, exactly as ``Physics(scene)`` would build it (issue 16).

        ``scene`` has this world's scenario and object types, in the same order. The statics
        and collision shapes stay; the objects and the gripper are made anew, the last made
        removed first, so that the world's bodies keep the order of a new build and simulate
        bitwise as in a new ``Physics`` (placing the old bodies does not: what they carry over
        from the previous scene changes the simulation). A scene whose bodies interpenetrate is
        refused as by ``Physics(scene)``.
        """
        if scene.scenario != self.scenario or [o.type for o in scene.objects] != [
            o.type for o in self.scene.objects
        ]:
            raise SceneError("a world is loaded only with a scene of its scenario and types")
        self._client.removeConstraint(self._gripper_constraint)
        for body in [self._gripper, *reversed(self.bodies.values())]:
            self._client.removeBody(body)
        self._add_bodies(scene, None, self._shapes)
        self.timer = PhysicsTimer()
        self._check_interpenetration()

    # -- construction -------------------------------------------------------------------------

    def _static_box(self, centre, half_extents) -> int:
        shape = self._client.createCollisionShape(pybullet.GEOM_BOX, halfExtents=half_extents)
        body = self._client.createMultiBody(0, shape, -1, centre)
        self._client.changeDynamics(body, -1, lateralFriction=self.scenario.static_friction)
        return body

    def _add_bodies(self, scene: Scene, friction, shapes: list[int] | None = None) -> None:
        """The scene's objects, of new collision shapes or ``shapes`` (one per object), and the
        gripper held at its start by its constraint, colliding with no static."""
        client = self._client
        self.scene = scene
        if shapes is None:
            shapes = [self._collision_shape(obj.type.shape) for obj in scene.objects]
        self._shapes = shapes
        self.bodies: dict[str, int] = {}
        self._points: dict[str, np.ndarray] = {}
        for obj, shape in zip(scene.objects, shapes, strict=True):
            self.bodies[obj.id] = self._object_body(obj, shape, (friction or {}).get(obj.id))
            self._points[obj.id] = obj.type.shape.model_points()
        self._parking = {
            obj.id: np.array([-10.0 - _PARKING_SPACING * i, 0.0, _PARKING_Z])
            for i, obj in enumerate(scene.objects)
        }
        self._gripper = client.createMultiBody(
            _GRIPPER_MASS, self._gripper_shape, -1, self.scenario.gripper_start
        )
        self._gripper_constraint = client.createConstraint(
            self._gripper,
            -1,
            -1,
            -1,
            pybullet.JOINT_FIXED,
            [0, 0, 0],
            [0, 0, 0],
            self.scenario.gripper_start,
        )
        client.changeConstraint(self._gripper_constraint, maxForce=_GRIPPER_FORCE)
        for body in self._statics:
            client.setCollisionFilterPair(self._gripper, body, -1, -1, 0)

    def _collision_shape(self, shape: Shape) -> int:
        client = self._client
        if shape.kind == "box":
            return client.createCollisionShape(
                pybullet.GEOM_BOX, halfExtents=[s / 2 for s in shape.size]
            )
        if shape.kind == "cylinder":
            return client.createCollisionShape(
                pybullet.GEOM_CYLINDER, radius=shape.radius, height=shape.height
            )
        return client.createCollisionShape(
            pybullet.GEOM_MESH, vertices=[list(v) for v in shape.vertices]
        )

    def _object_body(self, obj: SceneObject, collision: int, friction: float | None) -> int:
        client = self._client
        body = client.createMultiBody(obj.type.mass, collision, -1, obj.position, obj.orientation)
        client.changeDynamics(
            body,
            -1,
            lateralFriction=obj.type.friction if friction is None else friction,
            linearDamping=obj.type.damping,
            angularDamping=obj.type.damping,
        )
        return body

    def _check_interpenetration(self) -> None:
        client = self._client
        client.performCollisionDetection()
        ids = {body: object_id for object_id, body in self.bodies.items()}
        for object_id, body in self.bodies.items():
            for contact in client.getContactPoints(bodyA=body):
                other, depth = contact[2], contact[8]
                if depth >= -PENETRATION_TOLERANCE or other == self._gripper:
                    continue
                if other in ids and ids[other] <= object_id:
                    continue
                what = f"object {ids[other]!r}" if other in ids else "the static environment"
                raise SceneError(
                    f"object {object_id!r} interpenetrates {what} by {-depth * 1000:.1f} mm "
                    f"(tolerance {PENETRATION_TOLERANCE * 1000:.0f} mm)"
                )

    def close(self) -> None:
        """Give the client back: emptied, it serves the next ``Physics`` of this process."""
        if self._client is not None:
            _return_client(self._client)
            self._client = None

    def __enter__(self) -> Physics:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- state --------------------------------------------------------------------------------

    def save(self) -> int:
        """Save the full dynamic state; returns a handle for :meth:`restore`."""
        return self._client.saveState()

    def restore(self, state: int) -> None:
        self._client.restoreState(stateId=state)

    def discard(self, state: int) -> None:
        self._client.removeState(state)

    def reset(self, scene: Scene, friction: dict[str, float] | None = None) -> None:
        """Place the objects at the poses of ``scene`` (same ids), at rest, with new friction."""
        for obj in scene.objects:
            self.place(obj.id, obj.position, obj.orientation)
            if friction and obj.id in friction:
                self._client.changeDynamics(
                    self.bodies[obj.id], -1, lateralFriction=friction[obj.id]
                )

    def place(self, object_id: str, position, orientation) -> None:
        """Put one object at a pose, at rest."""
        body = self.bodies[object_id]
        self._client.resetBasePositionAndOrientation(body, list(position), list(orientation))
        self._client.resetBaseVelocity(body, [0, 0, 0], [0, 0, 0])

    def park(self, object_id: str) -> None:
        """Take an object out of the scene: it rests on a platform far below the workspace."""
        half_height = self.scene.object(object_id).type.shape.extents.max() / 2
        self.place(object_id, self._parking[object_id] + [0, 0, half_height + 0.01], [0, 0, 0, 1])

    def penetration(self, object_id: str) -> float:
        """Deepest overlap (metres, 0 if none) of an object with any other body but the gripper."""
        body = self.bodies[object_id]
        others = [b for b in (*self._statics, *self.bodies.values()) if b != body]
        deepest = 0.0
        for other in others:
            for contact in self._client.getClosestPoints(body, other, 0.0):
                deepest = max(deepest, -contact[8])
        return deepest

    def pose(self, object_id: str) -> np.ndarray:
        """Pose of an object as (x, y, z, qx, qy, qz, qw)."""
        return _pose(*self._client.getBasePositionAndOrientation(self.bodies[object_id]))

    def poses(self, object_ids) -> dict[str, np.ndarray]:
        return {i: self.pose(i) for i in object_ids}

    def model_points(self, object_id: str) -> np.ndarray:
        return self._points[object_id]

    def in_workspace(self, object_id: str) -> bool:
        return self.scenario.contains(self.pose(object_id)[:3], OUT_OF_WORKSPACE_TOLERANCE)

    # -- stepping -----------------------------------------------------------------------------

    def _step(self) -> None:
        start = time.perf_counter()
        self._step_simulation()
        self.timer.seconds += time.perf_counter() - start
        self.timer.steps += 1

    def at_rest(self, object_ids, linear=_REST_LINEAR, angular=_REST_ANGULAR) -> bool:
        """Whether every listed object moves slower than ``linear`` m/s and ``angular`` rad/s."""
        for object_id in object_ids:
            v, w = self._get_velocity(self.bodies[object_id])
            if math.hypot(*v) > linear or math.hypot(*w) > angular:  # numpy's norm: 10x slower
                return False
        return True

    def settle(
        self,
        object_ids,
        max_seconds: float = _MAX_INITIAL_SETTLE,
        record=None,
        *,
        linear: float = _REST_LINEAR,
        angular: float = _REST_ANGULAR,
    ) -> int:
        """Step until the objects are at rest (or ``max_seconds``); returns the steps taken."""
        object_ids = list(object_ids)
        steps = 0
        for steps in range(1, int(max_seconds / TIMESTEP) + 1):
            self._step()
            if record is not None:
                record()
            if steps % REST_CHECK == 0 and self.at_rest(object_ids, linear, angular):
                break
        return steps

    # -- removal ------------------------------------------------------------------------------

    def _set_gripper(self, position, orientation) -> None:
        self._client.resetBasePositionAndOrientation(self._gripper, position, orientation)
        self._client.resetBaseVelocity(self._gripper, [0, 0, 0], [0, 0, 0])
        self._drive_gripper(list(position), list(orientation))

    def _drive_gripper(self, position, orientation) -> None:
        self._change_constraint(
            self._gripper_constraint,
            jointChildPivot=position,
            jointChildFrameOrientation=orientation,
            maxForce=_GRIPPER_FORCE,
        )

    def aabb(self, object_id: str) -> tuple[np.ndarray, np.ndarray]:
        """Lower and upper corner (metres) of an object's bounding box at its current pose."""
        return self._aabb(self.bodies[object_id])

    def _aabb(self, body: int) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = self._client.getAABB(body)
        return np.asarray(lo), np.asarray(hi)

    def _first_blocked(self, start, end, half, others) -> float:
        """Fraction of the segment start->end that a box of half-size ``half`` travels freely."""
        if not others:
            return 1.0
        boxes = np.array([self._aabb(self.bodies[o]) for o in others])  # (n, 2, 3)
        length = float(np.linalg.norm(end - start))
        t = np.linspace(0.0, 1.0, max(2, int(length / _SKIP_RESOLUTION) + 1))
        centres = start + t[:, None] * (end - start)  # (samples, 3)
        lo = (centres - half - _CLEARANCE)[:, None, :]
        hi = (centres + half + _CLEARANCE)[:, None, :]
        hits = np.all((lo <= boxes[None, :, 1]) & (boxes[None, :, 0] <= hi), axis=2).any(axis=1)
        if not hits.any():
            return 1.0
        return max(0.0, float(t[max(0, int(np.argmax(hits)) - 1)]))

    def _move_gripper(self, end, orientation, speed, record, others=None, until=None) -> int:
        """Drive the gripper in a straight line to ``end``.

        With ``others`` (the empty gripper's approach), the stretch where the gripper's bounding
        box stays clear of those objects is teleported. ``until`` is tested every few steps and
        ends the motion early when it returns true.
        """
        start = np.asarray(self._client.getBasePositionAndOrientation(self._gripper)[0])
        end = np.asarray(end, float)
        if others is not None:
            matrix = Rotation.from_quat(orientation).as_matrix()
            half = np.abs(matrix) @ np.asarray(GRIPPER_HALF)  # world AABB of the gripper box
            offset = matrix @ np.array([-GRIPPER_HALF[0], 0.0, 0.0])
            free = self._first_blocked(start + offset, end + offset, half, others)
            if free > 0:
                start = start + free * (end - start)
                self._set_gripper(start, orientation)
        distance = float(np.linalg.norm(end - start))
        steps = int(np.ceil(distance / (speed * TIMESTEP)))
        waypoints = np.linspace(start, end, steps + 1)[1:].tolist()
        orientation = list(orientation)
        for k, waypoint in enumerate(waypoints, start=1):
            self._drive_gripper(waypoint, orientation)
            self._step()
            record()
            if until is not None and k % _RELEASE_CHECK == 0 and until():
                return k
        return steps

    def _clearance(self, probe: str, centre, orientation, others, margin: float) -> float:
        """Distance (at most ``margin``) from a gripper probe at a pose to the nearest other."""
        nearest = margin
        for other in others:
            for point in pybullet.getClosestPoints(
                bodyA=self.bodies[other],
                bodyB=-1,
                distance=margin,
                collisionShapeB=self._probes[probe],
                collisionShapePositionB=centre,
                collisionShapeOrientationB=orientation,
                physicsClientId=self._client._client,
            ):
                nearest = min(nearest, point[8])
        return nearest

    def choose_grasp(self, candidates: list[Grasp], passive: list[str]) -> Grasp | None:
        """The grasp to carry out among ``candidates`` (most preferred first), given the others.

        A candidate whose pre-grasp pose overlaps a passive object cannot be reached. Of the
        rest, the most preferred one whose approach along the face normal passes every passive
        object at ``_APPROACH_CLEARANCE`` is taken, or else the one whose approach comes least
        close (it will push). ``None``: no candidate can be reached (a planning failure).
        """
        best, best_clearance = None, -math.inf
        for grasp in candidates:
            orientation = _quaternion_aligning_x(-grasp.normal)
            back = grasp.pregrasp + GRIPPER_HALF[0] * grasp.normal
            if self._clearance("pregrasp", back, orientation, passive, 0.0) < 0.0:
                continue
            middle = grasp.point + (_GRASP_GAP + APPROACH_OFFSET + 2 * GRIPPER_HALF[0]) / 2 * (
                grasp.normal
            )
            clearance = self._clearance(
                "approach", middle, orientation, passive, _APPROACH_CLEARANCE
            )
            if clearance >= _APPROACH_CLEARANCE:
                return grasp
            if clearance > best_clearance:
                best, best_clearance = grasp, clearance
        return best

    def remove(
        self, active: str, grasp: Grasp, passive: list[str], *, watch: bool = False
    ) -> Removal:
        """Remove ``active`` with ``grasp``; ``passive``: the other objects still in the scene.

        ``watch`` also records the active object and the gripper (``Removal.watched``).
        """
        client = self._client
        get_pose = self._get_pose
        bodies = [(self.bodies[p], []) for p in passive]
        trajectories = dict(zip(passive, (poses for _, poses in bodies), strict=True))
        watched = {}
        if watch:
            watched = {active: [], "gripper": []}
            bodies += [(self.bodies[active], watched[active]), (self._gripper, watched["gripper"])]

        def record() -> None:
            for body, poses in bodies:
                poses.append(get_pose(body))

        record()

        steps_before = self.timer.steps
        active_body = self.bodies[active]
        for object_id, body in self.bodies.items():
            client.setCollisionFilterPair(self._gripper, body, -1, -1, int(object_id != active))
        orientation = _quaternion_aligning_x(-grasp.normal)
        before = self.pose(active)

        # approach T1: the arm reaches the free pre-grasp pose, then drives to the grasp point
        self._set_gripper(grasp.pregrasp, orientation)
        tip = grasp.point + _GRASP_GAP * grasp.normal
        self._move_gripper(tip, orientation, _APPROACH_SPEED, record, passive)
        after = self.pose(active)
        rotation = (
            Rotation.from_quat(after[3:]) * Rotation.from_quat(before[3:]).inv()
        ).magnitude()
        if (
            np.linalg.norm(after[:3] - before[:3]) > _MOVED_TRANSLATION
            or rotation > _MOVED_ROTATION
        ):
            return Removal(
                active, self._stack(trajectories), True, [], self.timer.steps - steps_before,
                watched=self._stack(watched),
            )  # fmt: skip

        grasp_constraint = self._extract(active_body, after, orientation, record, passive)

        # release: the object leaves the scene; the gripper returns to its start
        client.removeConstraint(grasp_constraint)
        self.park(active)
        self._set_gripper(self.scenario.gripper_start, orientation)
        for body, _ in bodies:
            client.changeDynamics(body, -1, activationState=pybullet.ACTIVATION_STATE_WAKE_UP)
        self.settle(passive, _MAX_SETTLE, record)
        out = [p for p in passive if not self.in_workspace(p)]
        return Removal(
            active, self._stack(trajectories), False, out, self.timer.steps - steps_before,
            watched=self._stack(watched),
        )  # fmt: skip

    def _extract(self, active_body: int, pose, orientation, record, passive: list[str]) -> int:
        """Grasp and extract (T2): hold the active object at ``pose`` to the gripper, lift it,
        then pull it out through the open front towards the robot. Returns the grasp's
        constraint, for the release."""
        client = self._client
        gripper_pose = client.getBasePositionAndOrientation(self._gripper)
        inverse = client.invertTransform(*gripper_pose)
        relative = client.multiplyTransforms(*inverse, pose[:3], pose[3:])
        grasp_constraint = client.createConstraint(
            self._gripper, -1, active_body, -1, pybullet.JOINT_FIXED,
            [0, 0, 0], relative[0], [0, 0, 0], relative[1], [0, 0, 0, 1],
        )  # fmt: skip
        client.changeConstraint(grasp_constraint, maxForce=_GRIPPER_FORCE)
        lifted = np.asarray(gripper_pose[0]) + np.array([0.0, 0.0, _LIFT])
        self._move_gripper(lifted, orientation, _EXTRACT_SPEED, record)
        exit_point = lifted.copy()
        exit_point[0] = min(lifted[0], self.scenario.front_x) - _EXIT_MARGIN
        self._move_gripper(
            exit_point, orientation, _EXTRACT_SPEED, record,
            until=lambda: self._extraction_clear(active_body, passive, exit_point[0]),
        )  # fmt: skip
        return grasp_constraint

    def _extraction_clear(self, active_body: int, passive: list[str], exit_x: float) -> bool:
        """Whether the rest of the extraction path touches nothing: then it can be skipped."""
        lo_a, hi_a = self._aabb(active_body)
        lo_g, hi_g = self._aabb(self._gripper)
        lo, hi = np.minimum(lo_a, lo_g), np.maximum(hi_a, hi_g)
        lo[0] = exit_x
        for p in passive:
            lo_p, hi_p = self._aabb(self.bodies[p])
            if _boxes_overlap(lo, hi, lo_p, hi_p, _CLEARANCE):
                return False
        return True

    @staticmethod
    def _stack(trajectories: dict[str, list[tuple]]) -> dict[str, np.ndarray]:
        """Recorded (position, orientation) tuples as pose arrays of shape (m, 7)."""
        return {
            k: np.array([(*position, *orientation) for position, orientation in v])
            for k, v in trajectories.items()
        }

    # -- perception (features) ---------------------------------------------------------------

    def contact(self, a: str, b: str, *, max_distance: float = 0.001):
        """The contact of object ``a`` with object ``b`` found by the last simulation step.

        Returns ``(point, normal, force)`` over the contact points closer than ``max_distance``
        metres: the mean contact point (the midpoint of the two bodies' points, metres, shape
        (3,)), the mean contact normal on ``b`` pointing towards ``a`` (unit length, shape (3,))
        and the total normal force (N); None when the two do not touch.
        """
        points = [
            c
            for c in self._client.getContactPoints(bodyA=self.bodies[a], bodyB=self.bodies[b])
            if c[8] <= max_distance
        ]
        if not points:
            return None
        data = np.array([(*c[5], *c[6], *c[7], c[9]) for c in points])
        point = (data[:, 0:3] + data[:, 3:6]).mean(axis=0) / 2
        normal = data[:, 6:9].mean(axis=0)
        length = math.hypot(*normal)
        if length > 1e-9:
            normal = normal / length
        return point, normal, float(data[:, 9].sum())

    def surface_distance(self, object_id: str, others, max_distance: float) -> float:
        """Distance (m) from an object's surface to the nearest surface of ``others``.

        At most ``max_distance`` (also when ``others`` is empty); 0 when they touch or overlap.
        """
        body = self.bodies[object_id]
        nearest = max_distance
        for other in others:
            for point in self._client.getClosestPoints(body, self.bodies[other], max_distance):
                nearest = min(nearest, point[8])
        return max(float(nearest), 0.0)

    def render(self, view_matrix, projection_matrix, width: int, height: int):
        """Depth buffer and object labels of one camera image (pybullet's tiny renderer).

        ``view_matrix`` and ``projection_matrix`` are row-major 4x4 OpenGL matrices. Returns
        ``(depth, labels)``, both of shape (height, width) with row 0 at the top of the image:
        the non-linear depth buffer in [0, 1], and the index into ``scene.objects`` of the
        object seen at each pixel (-1: the environment or nothing). The gripper is moved out
        of view for the image and put back.
        """
        client = self._client
        position, orientation = client.getBasePositionAndOrientation(self._gripper)
        velocity = client.getBaseVelocity(self._gripper)
        client.resetBasePositionAndOrientation(self._gripper, [0.0, 0.0, _PARKING_Z], orientation)
        try:
            image = client.getCameraImage(
                width,
                height,
                viewMatrix=np.asarray(view_matrix, float).T.ravel().tolist(),
                projectionMatrix=np.asarray(projection_matrix, float).T.ravel().tolist(),
                renderer=pybullet.ER_TINY_RENDERER,
            )
        finally:
            client.resetBasePositionAndOrientation(self._gripper, position, orientation)
            client.resetBaseVelocity(self._gripper, *velocity)
        bodies = [self.bodies[o.id] for o in self.scene.objects]
        index = np.full(max(bodies + self._statics + [self._gripper]) + 2, -1)  # [-1] -> -1
        index[bodies] = np.arange(len(bodies))
        depth = np.reshape(image[3], (height, width))
        labels = index[np.reshape(image[4], (height, width))]
        return depth, labels


@contextlib.contextmanager
def reused_physics(scene: Scene) -> Iterator[Physics]:
    """``Physics(scene)`` from this process's idle worlds (issue 16): the one last used with
    the scene's scenario and object types, loaded with the scene (:meth:`Physics.load`), or a
    new one; the caller's thread has it alone until the block ends. At most ``_MAX_WORLDS``
    are in use at once: beyond that a caller waits for a turn, so that a burst of threads
    queues for warm worlds instead of each building one (which made a loaded API slower the
    more it was loaded). It is then kept for the next scene (``_MAX_WORLDS`` idle worlds, the
    least recently used closed first), or closed if the block raised."""
    key = (scene.scenario, tuple(o.type for o in scene.objects))
    with _WORLD_TURNS:
        with _SPARE_LOCK:
            found = [k for k, (world_key, _) in enumerate(_WORLDS) if world_key == key]
            physics = _WORLDS.pop(found[-1])[1] if found else None
        try:
            if physics is None:
                physics = Physics(scene)
            else:
                physics.load(scene)
            yield physics
        except BaseException:
            if physics is not None:
                physics.close()
            raise
        with _SPARE_LOCK:
            _WORLDS.append((key, physics))
            evicted = _WORLDS.pop(0)[1] if len(_WORLDS) > _MAX_WORLDS else None
    if evicted is not None:
        evicted.close()
