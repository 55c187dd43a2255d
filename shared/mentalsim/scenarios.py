"""Scenarios (Section 2.1): the workspace, its static geometry and the robot that works in it.

Frames as in the published worlds (``docs/facts.md#frames``): the robot stands in
front of the workspace looking along +x, z is up, y points to the robot's left.

- ``logistics``: a container, inner space x 2.1..3.94, y -1.065..1.065, z 0.16..2.56, walls and
  floor 0.16 m thick, open at its front (x = 2.1).
- ``supermarket``: a shelf whose open front is at x = 1.205, 0.59 m deep; the working level is
  the gap between board 2 (top z = 0.6325) and board 3 (underside z = 1.2875). The PR2 works
  right-handed: its gripper starts to the robot's right (-y) and its reach is centred on the right
  shoulder, so objects on the left are harder to plan for (Section 4.4, Fig. 9).

Each scenario has a :class:`Camera`, the robot's depth sensor that the visibility features see
through (Section 4.3.2): in the logistics scenario a sensor in front of the container opening
looking in, in the supermarket the PR2's high head camera tilted down onto board 2.

A user scenario is a JSON file with the same fields as :class:`Scenario`; its ``camera`` is
``{"position": [...], "target": [...], "fov": degrees, "width": px, "height": px}`` and defaults
to :func:`default_camera`. It travels by value (:func:`scenario_to_dict`): inside the JSON of
its scenes and with its campaign, so a worker on another machine needs no file.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mentalsim.errors import SceneError, read_json


@dataclass(frozen=True)
class StaticBox:
    """An immovable box of the environment (wall, floor, shelf board)."""

    centre: tuple[float, float, float]
    half_extents: tuple[float, float, float]


@dataclass(frozen=True)
class Camera:
    """A pinhole depth camera at ``position`` looking at ``target``, image rows up along +z.

    ``fov`` is the vertical field of view in degrees; ``width`` x ``height`` the image in
    pixels; ``near`` and ``far`` the clipping planes of the depth buffer in metres.
    """

    position: tuple[float, float, float]
    target: tuple[float, float, float]
    fov: float = 45.0
    width: int = 160
    height: int = 120
    near: float = 0.1
    far: float = 8.0


_DEFAULT_CAMERA_ELEVATION = 35.0  # degrees above the horizontal, looking down from the robot
_DEFAULT_CAMERA_MARGIN = 1.2  # the spawn region's bounding sphere fills 1/1.2 of the view


def default_camera(spawn_lo, spawn_hi, access, fov: float = 50.0) -> Camera:
    """A camera on the robot's side of the workspace, looking down onto the spawn region.

    It looks at the centre of the spawn region's floor from the horizontal part of the
    ``access`` direction (towards the robot), ``_DEFAULT_CAMERA_ELEVATION`` degrees up, far
    enough away that the spawn region's bounding sphere fits the vertical field of view.
    """
    lo, hi = np.asarray(spawn_lo, float), np.asarray(spawn_hi, float)
    target = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2]])
    towards_robot = np.array([access[0], access[1], 0.0])
    if np.linalg.norm(towards_robot) < 1e-6:
        towards_robot = np.array([-1.0, 0.0, 0.0])
    towards_robot /= np.linalg.norm(towards_robot)
    elevation = math.radians(_DEFAULT_CAMERA_ELEVATION)
    direction = math.cos(elevation) * towards_robot + np.array([0.0, 0.0, math.sin(elevation)])
    radius = max(0.5 * float(np.linalg.norm(hi - lo)), 0.1)
    distance = _DEFAULT_CAMERA_MARGIN * radius / math.tan(math.radians(fov) / 2)
    position = target + distance * direction
    return Camera(tuple(position.tolist()), tuple(target.tolist()), fov=fov)


@dataclass(frozen=True)
class Scenario:
    """Workspace, environment and robot of one application scenario."""

    name: str
    workspace_lo: tuple[float, float, float]  # inner space where objects must stay, metres
    workspace_hi: tuple[float, float, float]
    statics: tuple[StaticBox, ...]
    gripper_start: tuple[float, float, float]  # where every approach starts
    access: tuple[float, float, float]  # preferred outward normal of a grasp face
    shoulder: tuple[float, float, float]  # centre of the arm's reachable sphere
    reach: float  # radius of the reachable sphere, metres
    spawn_lo: tuple[float, float, float]  # where training scene clusters are centred
    spawn_hi: tuple[float, float, float]
    object_set: tuple[str, ...]  # the object types of the published scenes
    static_friction: float = 100.0  # container floor, shelf (docs/facts.md#physics-of-the-original)
    max_objects: int = 12
    description: str = ""
    camera: Camera | None = None  # the robot's depth sensor; None: :func:`default_camera`

    def __post_init__(self):
        if self.camera is None:
            camera = default_camera(self.spawn_lo, self.spawn_hi, self.access)
            object.__setattr__(self, "camera", camera)

    @property
    def floor_z(self) -> float:
        return self.workspace_lo[2]

    @property
    def front_x(self) -> float:
        """x of the open front through which objects are extracted towards the robot."""
        return self.workspace_lo[0]

    def contains(self, point: np.ndarray, tolerance: float = 0.0) -> bool:
        """Whether a point lies inside the workspace, grown by ``tolerance`` metres."""
        lo = np.asarray(self.workspace_lo) - tolerance
        hi = np.asarray(self.workspace_hi) + tolerance
        return bool(np.all(point >= lo) and np.all(point <= hi))


_WALL = 0.16  # container walls and floor, metres


def _container() -> Scenario:
    x0, x1, y1, z0, z1 = 2.1, 3.94, 1.065, 0.16, 2.56
    cx, hx = (x0 + x1) / 2, (x1 - x0) / 2
    half_w = _WALL / 2
    statics = (
        StaticBox((cx, 0.0, z0 - half_w), (hx, y1 + _WALL, half_w)),  # floor
        StaticBox((cx, 0.0, z1 + half_w), (hx, y1 + _WALL, half_w)),  # roof
        StaticBox((cx, y1 + half_w, (z0 + z1) / 2), (hx, half_w, (z1 - z0) / 2)),  # left wall
        StaticBox((cx, -y1 - half_w, (z0 + z1) / 2), (hx, half_w, (z1 - z0) / 2)),  # right
        StaticBox((x1 + half_w, 0.0, (z0 + z1) / 2), (half_w, y1 + _WALL, (z1 - z0) / 2)),  # back
        StaticBox((0.0, 0.0, -0.05), (10.0, 10.0, 0.05)),  # ground in front of the container
    )
    return Scenario(
        name="logistics",
        workspace_lo=(x0, -y1, z0),
        workspace_hi=(x1, y1, z1),
        statics=statics,
        gripper_start=(1.85, 0.0, 0.75),
        access=(-0.894, 0.0, 0.447),  # front faces first, top faces next
        shoulder=(1.5, 0.0, 1.0),
        reach=2.6,
        spawn_lo=(2.41, -0.51, 0.16),
        spawn_hi=(3.64, 0.51, 0.9),
        object_set=("dhl_box", "dhl_box", "detergent_bottle", "barrel"),
        description="container unloading (RobLog), unloading robot in front of the opening",
        # the unloading robot's sensor, 0.5 m in front of the opening at 1.5 m, looking in
        camera=Camera((1.6, 0.0, 1.5), (3.0, 0.0, 0.45), fov=42.0),
    )


def _shelf() -> Scenario:
    x0, x1, y1 = 1.205, 1.795, 0.64
    board = 0.035
    boards = (0.615, 1.305, 1.785)  # board centres (boards 2, 3, 4)
    statics = tuple(
        StaticBox(((x0 + x1) / 2, 0.0, z), ((x1 - x0) / 2, y1, board / 2)) for z in boards
    ) + (
        StaticBox((x1 + 0.04, 0.0, 0.9), (0.04, y1, 0.9)),  # back panel 1.28 x 0.08 x 1.8
        StaticBox((0.0, 0.0, -0.05), (10.0, 10.0, 0.05)),  # shop floor
    )
    return Scenario(
        name="supermarket",
        workspace_lo=(x0, -y1, 0.6325),
        workspace_hi=(x1, y1, 1.2875),
        statics=statics,
        gripper_start=(0.95, -0.45, 0.85),  # right gripper, to the robot's right
        access=(-0.958, 0.0, 0.287),
        shoulder=(0.75, -0.19, 1.0),  # PR2 right shoulder
        reach=1.05,
        spawn_lo=(1.30, -0.45, 0.6325),
        spawn_hi=(1.68, 0.10, 0.85),
        object_set=("cornflakes_box", "salt_box", "can", "tomato_sauce_box"),
        description="shelf replenishment, right-handed PR2 working on board 2",
        # the PR2's head camera with the torso up, tilted down under board 3 onto board 2
        camera=Camera((0.6, -0.1, 1.55), (1.5, -0.1, 0.68), fov=50.0),
    )


BUILTIN_SCENARIOS: dict[str, Scenario] = {s.name: s for s in (_container(), _shelf())}


def _triple(data: dict[str, Any], key: str, where: str) -> tuple[float, float, float]:
    value = data.get(key)
    if (
        not isinstance(value, list)
        or len(value) != 3
        or not all(isinstance(v, int | float) and not isinstance(v, bool) for v in value)
        or not np.all(np.isfinite(value))
    ):
        raise SceneError(f"{where}.{key} must be a list of 3 finite numbers, got {value!r}")
    return tuple(float(v) for v in value)


def _camera_from_dict(data: Any, where: str) -> Camera:
    if not isinstance(data, dict):
        raise SceneError(f"{where} must be an object with position, target, fov, width, height")
    position, target = _triple(data, "position", where), _triple(data, "target", where)
    if np.linalg.norm(np.subtract(target, position)) < 1e-3:
        raise SceneError(f"{where}: position and target must be apart")
    fov = data.get("fov", 50.0)
    if isinstance(fov, bool) or not isinstance(fov, int | float) or not 1 <= fov <= 170:
        raise SceneError(f"{where}.fov must be a vertical field of view of 1..170 degrees")
    size = {}
    for key, default in (("width", 160), ("height", 120)):
        value = data.get(key, default)
        if isinstance(value, bool) or not isinstance(value, int) or not 16 <= value <= 1024:
            raise SceneError(f"{where}.{key} must be an integer of 16..1024 pixels, got {value!r}")
        size[key] = value
    return Camera(position, target, fov=float(fov), **size)


def scenario_from_dict(data: Any, where: str = "scenario") -> Scenario:
    """Build a user scenario from its JSON form (the fields of :class:`Scenario`)."""
    if not isinstance(data, dict):
        raise SceneError(f"{where} must be a JSON object")
    name = data.get("name")
    if not isinstance(name, str) or not name:
        raise SceneError(f"{where}.name must be a non-empty string")
    statics = []
    for i, box in enumerate(data.get("statics", [])):
        if not isinstance(box, dict):
            raise SceneError(f"{where}.statics[{i}] must be an object")
        statics.append(
            StaticBox(
                _triple(box, "centre", f"{where}.statics[{i}]"),
                _triple(box, "half_extents", f"{where}.statics[{i}]"),
            )
        )
    fields = {k: _triple(data, k, where) for k in ("workspace_lo", "workspace_hi", "gripper_start")}
    if not np.all(np.array(fields["workspace_hi"]) > np.array(fields["workspace_lo"])):
        raise SceneError(f"{where}: workspace_hi must exceed workspace_lo on every axis")
    access = np.array(_triple(data, "access", where) if "access" in data else (-1.0, 0.0, 0.0))
    length = float(np.linalg.norm(access))
    if length < 1e-9:
        raise SceneError(f"{where}.access must be a non-zero vector")
    if abs(length - 1.0) > 1e-12:  # a unit vector stays bit for bit: a round trip is exact
        access = access / length
    friction = data.get("static_friction", 100.0)
    if isinstance(friction, bool) or not isinstance(friction, int | float) or friction <= 0:
        raise SceneError(f"{where}.static_friction must be a positive number, got {friction!r}")
    max_objects = data.get("max_objects", 12)
    if isinstance(max_objects, bool) or not isinstance(max_objects, int) or max_objects < 1:
        raise SceneError(f"{where}.max_objects must be a whole number of at least 1")
    reach = data.get("reach", 2.0)
    if not isinstance(reach, int | float) or not 0 < reach < 100:
        raise SceneError(f"{where}.reach must be a positive number of metres, got {reach!r}")
    object_set = data.get("object_set", [])
    if not isinstance(object_set, list) or not all(isinstance(t, str) for t in object_set):
        raise SceneError(f"{where}.object_set must be a list of type names")
    return Scenario(
        name=name,
        statics=tuple(statics),
        access=tuple(access.tolist()),
        shoulder=_triple(data, "shoulder", where)
        if "shoulder" in data
        else fields["gripper_start"],
        reach=float(reach),
        spawn_lo=_triple(data, "spawn_lo", where) if "spawn_lo" in data else fields["workspace_lo"],
        spawn_hi=_triple(data, "spawn_hi", where) if "spawn_hi" in data else fields["workspace_hi"],
        object_set=tuple(object_set),
        static_friction=float(friction),
        max_objects=max_objects,
        description=str(data.get("description", "")),
        camera=_camera_from_dict(data["camera"], f"{where}.camera") if "camera" in data else None,
        **fields,
    )


def scenario_to_dict(scenario: Scenario) -> dict[str, Any]:
    """The JSON form of ``scenario``, which :func:`scenario_from_dict` reads back equal."""
    camera = scenario.camera
    return {
        "name": scenario.name,
        "workspace_lo": list(scenario.workspace_lo),
        "workspace_hi": list(scenario.workspace_hi),
        "statics": [
            {"centre": list(box.centre), "half_extents": list(box.half_extents)}
            for box in scenario.statics
        ],
        "gripper_start": list(scenario.gripper_start),
        "access": list(scenario.access),
        "shoulder": list(scenario.shoulder),
        "reach": scenario.reach,
        "spawn_lo": list(scenario.spawn_lo),
        "spawn_hi": list(scenario.spawn_hi),
        "object_set": list(scenario.object_set),
        "static_friction": scenario.static_friction,
        "max_objects": scenario.max_objects,
        "description": scenario.description,
        "camera": {
            "position": list(camera.position), "target": list(camera.target),
            "fov": camera.fov, "width": camera.width, "height": camera.height,
        },
    }  # fmt: skip


def is_builtin(scenario: Scenario) -> bool:
    """Whether ``scenario`` is the built-in scenario of its name (then its name stands for it)."""
    return BUILTIN_SCENARIOS.get(scenario.name) == scenario


def load_scenario(name_or_path: str, base_dir: Path | None = None) -> Scenario:
    """A built-in scenario by name, or a user scenario from a JSON file."""
    if name_or_path in BUILTIN_SCENARIOS:
        return BUILTIN_SCENARIOS[name_or_path]
    if not name_or_path.endswith(".json"):
        known = ", ".join(sorted(BUILTIN_SCENARIOS))
        raise SceneError(
            f"unknown scenario {name_or_path!r}: use one of {known} or a scenario .json file"
        )
    path = Path(name_or_path) if base_dir is None else base_dir / name_or_path
    return scenario_from_dict(read_json(path, "scenario", SceneError), where=path.name)
