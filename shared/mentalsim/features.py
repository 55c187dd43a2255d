"""Scene features (Section 4.3, Table 1): the numbers describing one scene, in a named encoding.

The features describe the scene's initial state after it has settled in the simulation (the
state the planner starts from), for n objects and p = n(n-1)/2 pairs, in the canonical label
order of the scene's objects (:func:`mentalsim.scene.canonical_order`). Slot ``obj<k>`` is the
k-th object in that order, pair ``obj<i>-obj<j>`` (i < j) its two objects; names are built from
slots, not ids, so every scene of one object set has the same feature names.

Encoding ``"paper"``: Table 1's 23n + 17p values. Per object (23): pose (6), vectors to the
workspace bottom (3), to its back (3) and to the gripper's start (3), the visibility score
rho_vis (1), axis-aligned (3) and oriented (3) bounding-box size, free space (1). Per pair (17):
distance vector (3), Euclidean distance (1), contact point (3), contact normal (3), contact
force (1), and the attentional vector sum for six prepositions (6).

Encoding ``"linear"``: the same information in a form a linear model can use, 17n + 18p
values. Per object (17): position (3); orientation as the second-moment tensor of the model's
points in world axes (6: continuous, and equal for orientations the shape cannot tell apart);
rho_vis (1); axis-aligned bounding box (3); free space (1); the gap to the open front (1) and to
the nearest side edge of the workspace (1); the distance to the gripper's start (1). Per pair
(18): distance vector (3) and distance (1); a 0/1 contact indicator (1), the contact point
relative to the pair's midpoint (3), normal (3) and force (1), all 0 without contact; AVS (6).
No column is a copy of another (the paper's vectors to fixed points are affine copies of the
position; its oriented box size is constant per type).

All pair vectors point from the second object to the first (``obj<j>`` -> ``obj<i>``), and the
prepositions read "obj<i> is <preposition> obj<j>". Units: metres, radians, newtons; rho_vis is
a probability density (1 / unit of r_vis). See ``docs/features.md``.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from scipy.spatial.transform import Rotation

from mentalsim.catalogue import Shape
from mentalsim.errors import CalibrationError, FeatureError
from mentalsim.scenarios import Scenario
from mentalsim.scene import Scene, SceneObject, rotation_matrix
from mentalsim.simulation import Physics, reused_physics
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

_MOMENTS = ("xx", "yy", "zz", "xy", "xz", "yz")
LINEAR_OBJECT_FEATURES = (
    *(f"pose.{a}" for a in _XYZ),
    *(f"second_moment.{m}" for m in _MOMENTS),
    "rho_vis",
    *(f"aabb.{a}" for a in _XYZ),
    "free_space",
    "to_front",
    "to_side",
    "to_gripper.distance",
)
"""Names of the 17 features of one object in the ``"linear"`` encoding."""

LINEAR_PAIR_FEATURES = (
    *(f"delta.{a}" for a in _XYZ),
    "distance",
    "contact.touching",
    *(f"contact.offset.{a}" for a in _XYZ),
    *(f"contact.normal.{a}" for a in _XYZ),
    "contact.force",
    *(f"avs.{p}" for p in PREPOSITIONS),
)
"""Names of the 18 features of one pair in the ``"linear"`` encoding."""

_ENCODINGS = {
    "paper": (OBJECT_FEATURES, PAIR_FEATURES),
    "linear": (LINEAR_OBJECT_FEATURES, LINEAR_PAIR_FEATURES),
}
ENCODINGS = tuple(_ENCODINGS)
"""The feature encodings: ``"paper"`` (Table 1) and ``"linear"``."""

DEFAULT_ENCODING = "paper"
"""The encoding new campaigns, ``mentalsim features`` and :func:`scene_features` use."""

CONTACT_DISTANCE = 0.001  # metres: contact points further apart than this are not touching


class Tolerance(NamedTuple):
    """``|a - b| <= atol + rtol * |b|``, as :func:`numpy.allclose`."""

    rtol: float
    atol: float


FEATURE_TOLERANCE = Tolerance(rtol=1e-3, atol=1e-9)
"""How far :func:`scene_features` may be from the features computed before issue 16 (a new
``Physics``, the whole image): ``|new - old| <= atol + rtol * |old|`` for every value. The
physics is bitwise the same; rho_vis moves because the image is rendered in the window of the
objects (depth buffers equal to float32 rounding), the rest by float64 rounding only."""


def slot_names(n: int) -> list[str]:
    """The label slots ``obj0`` .. ``obj<n-1>``."""
    return [f"obj{k}" for k in range(n)]


def pairs(n: int) -> list[tuple[int, int]]:
    """The p = n(n-1)/2 slot pairs (i, j), i < j, in feature order."""
    return [(i, j) for i in range(n) for j in range(i + 1, n)]


def check_encoding(encoding: str) -> str:
    """``encoding`` if it is one of :data:`ENCODINGS`; else a FeatureError naming them."""
    if encoding not in _ENCODINGS:
        raise FeatureError(
            f"unknown feature encoding {encoding!r}: choose one of {', '.join(ENCODINGS)}"
        )
    return encoding


def feature_names(n: int, encoding: str = DEFAULT_ENCODING) -> list[str]:
    """The feature names of a scene of n objects in an encoding, in feature order."""
    per_object, per_pair = _ENCODINGS[check_encoding(encoding)]
    slots = slot_names(n)
    names = [f"{slot}.{feature}" for slot in slots for feature in per_object]
    names += [f"{slots[i]}-{slots[j]}.{feature}" for i, j in pairs(n) for feature in per_pair]
    return names


def encoding_of(names) -> str:
    """The encoding whose feature names ``names`` are (e.g. a model's ``feature_names_in_``)."""
    names = list(names or ())
    for encoding, (per_object, per_pair) in _ENCODINGS.items():
        n = 1
        while len(per_object) * n + len(per_pair) * n * (n - 1) // 2 < len(names):
            n += 1
        if names == feature_names(n, encoding):
            return encoding
    raise FeatureError(
        f"the feature names {names[:2]}... are of no encoding ({', '.join(ENCODINGS)})"
    )


@dataclass(frozen=True)
class SceneFeatures:
    """The feature vector of one scene.

    Attributes
    ----------
    names : tuple of str
        One name per value (:func:`feature_names`).
    values : ndarray of shape (n_features,)
        23n + 17p values in the ``"paper"`` encoding, 17n + 18p in ``"linear"``.
    slots : dict of str to str
        Label slot (``obj0``, ...) -> object id, in canonical label order.
    encoding : str
        The encoding (:data:`ENCODINGS`).
    """

    names: tuple[str, ...]
    values: np.ndarray
    slots: dict[str, str]
    encoding: str

    def to_dict(self) -> dict[str, Any]:
        return {
            "encoding": self.encoding,
            "names": list(self.names),
            "values": self.values.tolist(),
            "slots": self.slots,
        }


def scene_features(
    scene: Scene,
    *,
    encoding: str = DEFAULT_ENCODING,
    visibility: VisibilityCalibration | None = None,
    cache_dir: str | Path | None = None,
    progress: bool = False,
) -> SceneFeatures:
    """The features of a scene's initial settled state.

    The scene is settled in an idle world of its scenario and object types
    (:func:`mentalsim.simulation.reused_physics`, issue 16), which simulates bitwise as a new
    ``Physics``; the values are those of issue 4's path within :data:`FEATURE_TOLERANCE`.

    Parameters
    ----------
    scene : Scene
        A validated scene (its objects in canonical label order).
    encoding : {"paper", "linear"}
        The feature encoding (module docstring); default :data:`DEFAULT_ENCODING`.
    visibility : VisibilityCalibration, optional
        The visibility mixtures; by default the shipped or cached calibration of the scene's
        scenario, calibrated now for the object types it lacks
        (:func:`mentalsim.visibility.load_calibration`).
    cache_dir : path, optional
        Where computed calibrations are cached (default ``var/visibility``).
    progress : bool
        Show a progress bar if a calibration has to be computed.
    """
    check_encoding(encoding)
    if visibility is None:
        types = [o.type for o in scene.objects]
        visibility = load_calibration(scene.scenario, types, cache_dir=cache_dir, progress=progress)
    with reused_physics(scene) as physics:
        physics.settle(scene.ids)
        return physics_features(physics, visibility, encoding=encoding)


def physics_features(
    physics: Physics, visibility: VisibilityCalibration, *, encoding: str = DEFAULT_ENCODING
) -> SceneFeatures:
    """The features of the scene in a physics' current state.

    The caller has stepped the simulation (contact forces are those of the last step), e.g.
    settled it as :func:`scene_features` does.
    """
    check_encoding(encoding)
    scene, scenario = physics.scene, physics.scenario
    if visibility.scenario_key != scenario_key(scenario):
        raise CalibrationError(
            f"the visibility calibration of {visibility.scenario!r} was made for another "
            f"camera or geometry than scenario {scenario.name!r}"
        )
    objects = [o.with_pose(*np.split(physics.pose(o.id), [3])) for o in scene.objects]
    ids = [o.id for o in objects]
    reach = float(np.linalg.norm(np.subtract(scenario.workspace_hi, scenario.workspace_lo)))
    r_vis = visibility_ratios(physics, scenario.camera)
    object_values, pair_values = _VALUES[encoding]
    values = []
    for k, o in enumerate(objects):
        rho = visibility.rho(o.type, r_vis[k])
        free = physics.surface_distance(o.id, ids[:k] + ids[k + 1 :], reach)  # <= diagonal
        values += object_values(o, scenario, rho, free)
    for i, j in pairs(len(objects)):
        contact = physics.contact(ids[i], ids[j], max_distance=CONTACT_DISTANCE)
        values += pair_values(objects[i], objects[j], contact)
    return SceneFeatures(
        tuple(feature_names(len(objects), encoding)),
        np.concatenate([np.asarray(v, float) for v in values]),
        dict(zip(slot_names(len(objects)), ids, strict=True)),
        encoding,
    )


def _paper_object(o: SceneObject, scenario: Scenario, rho: float, free: float) -> list:
    """Table 1's 23 values of one object."""
    lo, hi = np.asarray(scenario.workspace_lo), np.asarray(scenario.workspace_hi)
    middle = (lo + hi) / 2
    bottom = np.array([middle[0], middle[1], lo[2]])  # centre of the workspace floor
    back = np.array([hi[0], middle[1], middle[2]])  # centre of the workspace's back face
    position = np.asarray(o.position)
    rotation = Rotation.from_quat(o.orientation)
    return [
        position,
        _euler(rotation),
        bottom - position,
        back - position,
        np.asarray(scenario.gripper_start) - position,
        [rho],
        _aabb_size(o.type.shape, rotation_matrix(o.orientation)),
        o.type.shape.extents,
        [free],
    ]


def _linear_object(o: SceneObject, scenario: Scenario, rho: float, free: float) -> list:
    """The 17 values of one object in the ``"linear"`` encoding."""
    lo, hi = np.asarray(scenario.workspace_lo), np.asarray(scenario.workspace_hi)
    position = np.asarray(o.position)
    rotation = rotation_matrix(o.orientation)
    aabb = _aabb_size(o.type.shape, rotation)
    near, far = position - aabb / 2, position + aabb / 2  # the world bounding box's corners
    points = o.type.shape.model_points()
    moment = rotation @ (points.T @ points / len(points)) @ rotation.T
    return [
        position,
        moment[[0, 1, 2, 0, 0, 1], [0, 1, 2, 1, 2, 2]],  # xx, yy, zz, xy, xz, yz
        [rho],
        aabb,
        [free],
        [near[0] - scenario.front_x],
        [min(near[1] - lo[1], hi[1] - far[1])],
        [np.linalg.norm(np.asarray(scenario.gripper_start) - position)],
    ]


def _paper_pair(a: SceneObject, b: SceneObject, contact) -> list:
    """Table 1's 17 values of a pair; the contact's point and normal are 0 without contact."""
    delta, distance = np.subtract(a.position, b.position), math.dist(a.position, b.position)
    point, normal, force = contact or (np.zeros(3), np.zeros(3), 0.0)
    return [delta, [distance], point, normal, [force], spatial_relations(a, b)]


def _linear_pair(a: SceneObject, b: SceneObject, contact) -> list:
    """The 18 values of a pair in the ``"linear"`` encoding."""
    delta = np.asarray(a.position) - np.asarray(b.position)
    if contact is None:
        touching, offset, normal, force = 0.0, np.zeros(3), np.zeros(3), 0.0
    else:
        point, normal, force = contact
        touching, offset = 1.0, point - (np.asarray(a.position) + np.asarray(b.position)) / 2
    return [
        delta,
        [np.linalg.norm(delta)],
        [touching],
        offset,
        normal,
        [force],
        spatial_relations(a, b),
    ]


_VALUES = {"paper": (_paper_object, _paper_pair), "linear": (_linear_object, _linear_pair)}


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
