"""The scene model and its JSON format.

A scene is ``{"scenario": NAME, "objects": [...]}`` where each object is
``{"id": "box1", "type": "dhl_box", "position": [x, y, z], "orientation": [qx, qy, qz, qw]}``
or gives its own shape instead of a type (``"shape": "box", "size": [...]``,
``"shape": "cylinder", "radius": r, "height": h`` or ``"shape": "mesh", "mesh": FILE``) and a
``"mass"``. Units: metres, kilograms; quaternions in pybullet's (x, y, z, w) order.

:func:`parse_scene` checks everything that can be checked without physics (types, numbers,
duplicate ids, the workspace, the object count); interpenetration is checked when the physics
is built (:class:`mentalsim.simulation.Physics`).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from mentalsim.catalogue import BUILTIN_TYPES, ObjectType, parse_object_type
from mentalsim.errors import SceneError, read_json
from mentalsim.scenarios import (
    BUILTIN_SCENARIOS,
    Scenario,
    is_builtin,
    load_scenario,
    scenario_from_dict,
    scenario_to_dict,
)

WORKSPACE_TOLERANCE = 0.01  # metres an object's bounding box may stick out of the workspace
_MAX_COORDINATE = 100.0  # metres from the origin: anything further is a unit error
_QUATERNION_TOLERANCE = 0.01  # |norm - 1| above this is an error, below it is normalised


@dataclass(frozen=True)
class SceneObject:
    """One object of a scene at its pose."""

    id: str
    type: ObjectType
    position: tuple[float, float, float]
    orientation: tuple[float, float, float, float]  # (qx, qy, qz, qw)

    def with_pose(self, position, orientation) -> SceneObject:
        return replace(
            self,
            position=tuple(float(v) for v in position),
            orientation=tuple(float(v) for v in orientation),
        )

    def world_points(self) -> np.ndarray:
        """The object's model points at its pose, shape (k, 3)."""
        return transform_points(self.type.shape.model_points(), self.position, self.orientation)


@dataclass(frozen=True)
class Scene:
    """A scenario and the objects in it, in canonical label order (see :func:`canonical_order`)."""

    scenario: Scenario
    objects: tuple[SceneObject, ...]

    @property
    def ids(self) -> list[str]:
        return [o.id for o in self.objects]

    def object(self, object_id: str) -> SceneObject:
        for o in self.objects:
            if o.id == object_id:
                return o
        raise KeyError(object_id)

    def with_objects(self, objects) -> Scene:
        return Scene(self.scenario, tuple(canonical_order(list(objects))))

    def to_dict(self) -> dict[str, Any]:
        """The JSON form (user-defined types are written inline with their shape and mass)."""
        scenario = self.scenario
        return {
            "scenario": scenario.name if is_builtin(scenario) else scenario_to_dict(scenario),
            "objects": [_object_to_dict(o) for o in self.objects],
        }


def object_set_key(types: Iterable[str]) -> str:
    """The key of an object set, by which the registry files a scene's model (Section 4): its
    type names, sorted, comma-separated."""
    return ",".join(sorted(types))


def rotation_matrix(orientation) -> np.ndarray:
    """The rotation matrix of a quaternion (x, y, z, w), normalised first, shape (3, 3): scipy's
    ``Rotation.from_quat(q).as_matrix()`` without its per-call overhead."""
    x, y, z, w = (float(v) for v in orientation)
    norm = math.hypot(x, y, z, w)
    x, y, z, w = x / norm, y / norm, z / norm, w / norm
    return np.array(
        [
            [x * x - y * y - z * z + w * w, 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), -x * x + y * y - z * z + w * w, 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), -x * x - y * y + z * z + w * w],
        ]
    )


def transform_points(points: np.ndarray, position, orientation) -> np.ndarray:
    """Points of an object frame moved to a world pose, shape (k, 3)."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_quat(orientation).apply(points) + np.asarray(position)


def _type_rank(object_type: ObjectType) -> tuple[int, str]:
    names = list(BUILTIN_TYPES)
    if object_type.name in BUILTIN_TYPES and BUILTIN_TYPES[object_type.name] == object_type:
        return names.index(object_type.name), ""
    return len(names), object_type.name


def canonical_order(objects: list[SceneObject]) -> list[SceneObject]:
    """The canonical label order of a scene's objects.

    Catalogue order of the types first (user types after the built-in ones, by name); objects of
    identical type are ordered by a spatial rule seen from the robot: nearest to the robot first
    (smaller x), then right before left (smaller y), then lower before higher, each rounded to
    1 cm so that pose noise does not swap them, and finally by id.
    """

    def key(o: SceneObject):
        x, y, z = (round(v, 2) for v in o.position)
        return (*_type_rank(o.type), x, y, z, o.id)

    return sorted(objects, key=key)


def _object_to_dict(o: SceneObject) -> dict[str, Any]:
    out: dict[str, Any] = {"id": o.id}
    if o.type.name in BUILTIN_TYPES and BUILTIN_TYPES[o.type.name] == o.type:
        out["type"] = o.type.name
    else:
        shape = o.type.shape
        out["type"] = o.type.name
        if shape.kind == "box":
            out.update(shape="box", size=list(shape.size))
        elif shape.kind == "cylinder":
            out.update(shape="cylinder", radius=shape.radius, height=shape.height)
        else:
            out.update(shape="mesh", mesh=shape.source)
        out["mass"] = o.type.mass
    out["position"] = [round(v, 6) for v in o.position]
    out["orientation"] = [round(v, 8) for v in o.orientation]
    return out


def _finite_vector(value: Any, where: str, n: int) -> np.ndarray:
    if not isinstance(value, list | tuple) or len(value) != n:
        raise SceneError(f"{where} must be a list of {n} numbers, got {value!r}")
    for i, v in enumerate(value):
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise SceneError(f"{where}[{i}] must be a number, got {v!r}")
        if not math.isfinite(v):
            raise SceneError(f"{where}[{i}] must be finite, got {v!r}")
        if abs(v) > _MAX_COORDINATE:
            raise SceneError(f"{where}[{i}] = {v!r} is absurd (more than {_MAX_COORDINATE} m)")
    return np.array(value, dtype=float)


def _parse_object(
    spec: Any, where: str, types: dict[str, ObjectType], base_dir: Path | None
) -> SceneObject:
    if not isinstance(spec, dict):
        raise SceneError(f"{where} must be a JSON object")
    object_id = spec.get("id")
    if not isinstance(object_id, str) or not object_id or len(object_id) > 64:
        raise SceneError(f"{where}.id must be a non-empty string of at most 64 characters")
    where = f"{where} ({object_id})"
    if "shape" in spec:
        object_type = parse_object_type(
            {"name": spec.get("type", object_id), **spec}, where, base_dir
        )
    else:
        type_name = spec.get("type")
        if type_name not in types:
            known = ", ".join(types)
            raise SceneError(f"{where}.type: unknown object type {type_name!r} (known: {known})")
        object_type = types[type_name]
    position = _finite_vector(spec.get("position"), f"{where}.position", 3)
    quaternion = _finite_vector(spec.get("orientation", [0, 0, 0, 1]), f"{where}.orientation", 4)
    norm = float(np.linalg.norm(quaternion))
    if abs(norm - 1) > _QUATERNION_TOLERANCE:
        raise SceneError(f"{where}.orientation must be a unit quaternion, its norm is {norm:.4f}")
    return SceneObject(object_id, object_type, tuple(position), tuple(quaternion / norm))


def check_in_workspace(scenario: Scenario, o: SceneObject, tolerance=WORKSPACE_TOLERANCE) -> None:
    """Raise :class:`SceneError` if the object's bounding box leaves the workspace."""
    points = o.world_points()
    lo = np.array(scenario.workspace_lo) - tolerance
    hi = np.array(scenario.workspace_hi) + tolerance
    if np.any(points < lo) or np.any(points > hi):
        low, high = points.min(axis=0).round(3).tolist(), points.max(axis=0).round(3).tolist()
        raise SceneError(
            f"object {o.id!r} is outside the {scenario.name} workspace: it spans {low}..{high}, "
            f"the workspace is {list(scenario.workspace_lo)}..{list(scenario.workspace_hi)}"
        )


def parse_scene(data: Any, *, base_dir: Path | None = None, files: bool = True) -> Scene:
    """Validate a scene's JSON form and build the :class:`Scene`; raises :class:`SceneError`.

    ``files=False`` refuses what would read a file (a scenario file, a mesh): a scene posted to
    a server must not name the server's files.
    """
    if not isinstance(data, dict):
        raise SceneError("a scene must be a JSON object with 'scenario' and 'objects'")
    scenario = _parse_scenario(data.get("scenario"), base_dir, files)
    specs = data.get("objects")
    if not isinstance(specs, list) or not specs:
        raise SceneError("scene.objects must be a non-empty list")
    if len(specs) > scenario.max_objects:
        raise SceneError(
            f"scene has {len(specs)} objects; at most {scenario.max_objects} are supported"
        )
    for i, spec in enumerate(specs):
        if not files and isinstance(spec, dict) and spec.get("shape") == "mesh":
            raise SceneError(
                f"objects[{i}].shape: a mesh is a file on the server and cannot be posted; "
                "use a box or a cylinder"
            )
    types = dict(BUILTIN_TYPES)
    objects = [
        _parse_object(spec, f"objects[{i}]", types, base_dir) for i, spec in enumerate(specs)
    ]
    seen: set[str] = set()
    for o in objects:
        if o.id in seen:
            raise SceneError(f"duplicate object id {o.id!r}")
        seen.add(o.id)
    for o in objects:
        check_in_workspace(scenario, o)
    return Scene(scenario, tuple(canonical_order(objects)))


def _parse_scenario(value: Any, base_dir: Path | None, files: bool) -> Scenario:
    """A scene's scenario: a built-in's name, a user scenario's file, or the scenario itself
    (its JSON form, as a user scenario's scenes are stored)."""
    if isinstance(value, dict):
        return scenario_from_dict(value, "scene.scenario")
    if not isinstance(value, str):
        raise SceneError("scene.scenario must be a scenario name or a scenario .json file")
    if not files and value not in BUILTIN_SCENARIOS:
        raise SceneError(
            f"scene.scenario must be one of {', '.join(BUILTIN_SCENARIOS)}, got {value!r}"
        )
    return load_scenario(value, base_dir)


def load_scene(path: str | Path) -> Scene:
    """Read and validate a scene file."""
    path = Path(path)
    return parse_scene(read_json(path, "scene", SceneError), base_dir=path.parent)
