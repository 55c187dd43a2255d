"""Object catalogue: the abstract simulation representations of Section 2.1.1.

The paper models every object by a simple primitive (Fig. 3) so that spawned scenes are stable.
A :class:`Shape` is a box, an upright cylinder (axis along its local z) or the convex hull of a
mesh file; an :class:`ObjectType` adds mass and friction. The published objects and their
numbers come from ``docs/facts.md#objects``. Units: metres, kilograms.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from mentalsim.errors import SceneError, read_json

_MAX_SIZE = 5.0  # metres: larger than any container side; a larger object is a typo
_MAX_MASS = 1000.0  # kilograms
_CYLINDER_SEGMENTS = 16  # rim points of a cylinder's convex model


@dataclass(frozen=True)
class Shape:
    """Geometry of one rigid object in its own frame (origin at the centre of its bounding box)."""

    kind: str  # "box" | "cylinder" | "mesh"
    size: tuple[float, float, float] = (0.0, 0.0, 0.0)  # box: full extents
    radius: float = 0.0  # cylinder
    height: float = 0.0  # cylinder
    vertices: tuple[tuple[float, float, float], ...] = ()  # mesh: convex hull vertices, centred
    source: str = ""  # mesh: the file it came from

    @property
    def extents(self) -> np.ndarray:
        """Full extents of the local axis-aligned bounding box, shape (3,)."""
        if self.kind == "box":
            return np.array(self.size)
        if self.kind == "cylinder":
            return np.array([2 * self.radius, 2 * self.radius, self.height])
        points = np.array(self.vertices)
        return points.max(axis=0) - points.min(axis=0)

    @property
    def volume(self) -> float:
        """Volume of the convex model in m³."""
        if self.kind == "box":
            return float(np.prod(self.size))
        if self.kind == "cylinder":
            return math.pi * self.radius**2 * self.height
        from scipy.spatial import ConvexHull

        return float(ConvexHull(np.array(self.vertices)).volume)

    def model_points(self) -> np.ndarray:
        """Points whose convex hull is the object's model, shape (k, 3) (Algorithm 1, line 2);
        made once per shape (an API request asks for them about 20 times): never modify them.
        Not flagged read-only, since scipy's ``Rotation.apply`` refuses read-only arrays."""
        return self._model_points

    @cached_property
    def _model_points(self) -> np.ndarray:
        from mentalsim import cost

        if self.kind == "box":
            return cost.box_points(self.size)
        if self.kind == "cylinder":
            return cost.cylinder_points(self.radius, self.height, segments=_CYLINDER_SEGMENTS)
        return np.array(self.vertices)

    def principal_axes(self) -> np.ndarray:
        """Unit outward normals of the grasp faces in the object frame, shape (6, 3) (Sec. 2.1.2).

        Grasp configurations lie on the principal axes: ±x, ±y, ±z of the object frame (for a
        cylinder, ±z is its axis and ±x, ±y two radial directions).
        """
        eye = np.eye(3)
        return np.concatenate([eye, -eye])

    def half_extent_along(self, axis: np.ndarray) -> float:
        """Distance from the centre to the model's surface along a local unit axis."""
        return float(np.max(self.model_points() @ axis))


@dataclass(frozen=True)
class ObjectType:
    """A kind of object the robot handles: its shape, mass and contact properties."""

    name: str
    shape: Shape
    mass: float
    friction: float = 1.0  # mu = mu2 = 1 on every object (docs/facts.md#physics-of-the-original)
    damping: float = 0.0  # linear/angular damping; cylinders had 0.005 in the original
    description: str = ""
    extra: dict[str, Any] = field(default_factory=dict, compare=False)


def _box(name: str, size: tuple[float, float, float], mass: float, text: str) -> ObjectType:
    return ObjectType(name, Shape("box", size=size), mass, description=text)


def _cylinder(name: str, radius: float, height: float, mass: float, text: str) -> ObjectType:
    shape = Shape("cylinder", radius=radius, height=height)
    return ObjectType(name, shape, mass, damping=0.005, description=text)


#: The seven objects of the published worlds plus a sack (docs/facts.md#objects), in catalogue
#: order.
#: This order is the canonical label order of a scene's objects.
BUILTIN_TYPES: dict[str, ObjectType] = {
    t.name: t
    for t in (
        _box("dhl_box", (0.372, 0.126, 0.298), 0.25, "DHL parcel box"),
        _cylinder("detergent_bottle", 0.054, 0.20, 0.08, "detergent bottle"),
        _cylinder("barrel", 0.082, 0.242, 0.54, "small barrel"),
        _box("cornflakes_box", (0.195, 0.07, 0.29), 0.5, "cornflakes box"),
        _box("salt_box", (0.06, 0.045, 0.14), 0.51, "salt box"),
        _cylinder("can", 0.0425, 0.085, 0.1, "food can"),
        _box("tomato_sauce_box", (0.075, 0.05, 0.11), 0.4, "tomato-sauce box"),
        _box("sack", (0.74, 0.99, 0.28), 16.0, "pellets sack (abstracted as a box)"),
    )
}


def _number(value: Any, where: str, *, low: float, high: float) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise SceneError(f"{where} must be a number, got {value!r}")
    if not math.isfinite(value):
        raise SceneError(f"{where} must be finite, got {value!r}")
    if not low < value <= high:
        raise SceneError(f"{where} must be in ({low}, {high}], got {value!r}")
    return float(value)


def _vector(value: Any, where: str, n: int, *, low: float, high: float) -> tuple[float, ...]:
    if not isinstance(value, list | tuple) or len(value) != n:
        raise SceneError(f"{where} must be a list of {n} numbers, got {value!r}")
    return tuple(_number(v, f"{where}[{i}]", low=low, high=high) for i, v in enumerate(value))


def _load_mesh(path: Path, where: str, scale: float) -> Shape:
    import trimesh

    if not path.is_file():
        raise SceneError(f"{where}: mesh file {str(path)!r} not found")
    try:
        mesh = trimesh.load(path, force="mesh")
    except Exception as error:  # trimesh raises many types for unreadable files
        raise SceneError(f"{where}: cannot read mesh {str(path)!r}: {error}") from error
    if len(mesh.vertices) < 4:
        raise SceneError(f"{where}: mesh {str(path)!r} has fewer than 4 vertices")
    hull = mesh.convex_hull
    vertices = np.asarray(hull.vertices) * scale
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    vertices = vertices - (lo + hi) / 2
    if np.any(hi - lo <= 1e-4) or np.any(hi - lo > _MAX_SIZE):
        raise SceneError(f"{where}: mesh {str(path)!r} has an absurd size {(hi - lo).tolist()}")
    return Shape("mesh", vertices=tuple(map(tuple, vertices.tolist())), source=str(path))


def parse_shape(spec: dict[str, Any], where: str, base_dir: Path | None = None) -> Shape:
    """Read an explicit shape: ``{"shape": "box", "size": [x, y, z]}``,
    ``{"shape": "cylinder", "radius": r, "height": h}`` or ``{"shape": "mesh", "mesh": FILE}``."""
    kind = spec.get("shape")
    if kind == "box":
        return Shape(
            "box", size=_vector(spec.get("size"), f"{where}.size", 3, low=0, high=_MAX_SIZE)
        )
    if kind == "cylinder":
        radius = _number(spec.get("radius"), f"{where}.radius", low=0, high=_MAX_SIZE / 2)
        height = _number(spec.get("height"), f"{where}.height", low=0, high=_MAX_SIZE)
        return Shape("cylinder", radius=radius, height=height)
    if kind == "mesh":
        mesh = spec.get("mesh")
        if not isinstance(mesh, str):
            raise SceneError(f"{where}.mesh must be a file path")
        scale = _number(spec.get("scale", 1.0), f"{where}.scale", low=0, high=1000)
        path = Path(mesh) if base_dir is None else base_dir / mesh
        return _load_mesh(path, where, scale)
    raise SceneError(f"{where}.shape must be 'box', 'cylinder' or 'mesh', got {kind!r}")


def parse_object_type(spec: Any, where: str, base_dir: Path | None = None) -> ObjectType:
    """Read a user-defined object type (a JSON object with a name, a shape and a mass)."""
    if not isinstance(spec, dict):
        raise SceneError(f"{where} must be a JSON object")
    name = spec.get("name", spec.get("type", ""))
    if not isinstance(name, str) or not name:
        raise SceneError(f"{where}.name must be a non-empty string")
    shape = parse_shape(spec, where, base_dir)
    mass = _number(spec.get("mass"), f"{where}.mass", low=0, high=_MAX_MASS)
    friction = _number(spec.get("friction", 1.0), f"{where}.friction", low=0, high=1000)
    return ObjectType(name, shape, mass, friction=friction)


def load_object_types(path: str | Path) -> dict[str, ObjectType]:
    """Load user object types from a JSON file: one object or a list of them."""
    path = Path(path)
    data = read_json(path, "object", SceneError)
    specs = data if isinstance(data, list) else [data]
    types = [parse_object_type(s, f"{path.name}[{i}]", path.parent) for i, s in enumerate(specs)]
    return {t.name: t for t in types}
