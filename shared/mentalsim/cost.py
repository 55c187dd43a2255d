"""Damage cost of a removal: the maximum weighted swept convex volume (Section 3.1).

A passive object's cost is its *swept convex volume* (Algorithm 1): the volume of the convex
hull of its model points placed at every pose it covered during the simulated removal,
divided by the volume of their hull at the initial pose p_0. Before placing them, each pose
is weighted by Eq. 3.2 with the weights of Eq. 3.3, which punish vertical motion (drops).
The cost of a tree node is the maximum over its passive objects (Eq. 3.1).

Poses are pybullet world poses ``[x, y, z, qx, qy, qz, qw]`` (metres, scalar-last unit
quaternion); model points are given in the object's own frame (metres). See ``docs/cost.md``.
"""

from __future__ import annotations

from collections.abc import Hashable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial import ConvexHull, QhullError
from scipy.spatial.transform import Rotation

from mentalsim.errors import SceneError

DEFAULT_WEIGHTS = (1, 1, 2, 1, 1, 1)
"""Eq. 3.3: weights of (x, y, z, roll, pitch, yaw); w_z = 2 punishes vertical motion."""

NODE_COST_CAP = 20.0
"""A node's V_w saturates here: one fall must not outweigh a hundred other nodes (Section 3.1)."""

LOST_COST = 20.0
"""Damage charged once per object that leaves the workspace, on top of its node's cost."""

REST_TRANSLATION = 5e-4  # metres: an object whose origin stays this close to p_0 ...
REST_ROTATION = 0.005  # radians: ... and turns at most this far from p_0 has not moved
SUBSAMPLE_STEP = 0.1  # fraction of the object's bounding-box diagonal (see _kept_poses)
FLAT_RATIO = 1e-6  # smallest / largest principal extent below which a point set is flat


@dataclass(frozen=True)
class NodeCost:
    """Cost of one tree node (Eq. 3.1).

    Attributes
    ----------
    cost : float
        V_w, the maximum of ``per_object``; 0.0 for a node without passive objects.
    per_object : dict
        Object id -> its weighted swept convex volume V_s (Algorithm 1 with Eq. 3.2).
    """

    cost: float
    per_object: dict[Hashable, float]


def box_points(size: Sequence[float]) -> np.ndarray:
    """The 8 corners of a box centred on its frame origin.

    Parameters
    ----------
    size : sequence of 3 floats
        Full edge lengths along the local x, y, z axes, metres.

    Returns
    -------
    ndarray of shape (8, 3)
    """
    half = np.asarray(size, dtype=float) / 2.0
    if half.shape != (3,) or not np.all(np.isfinite(half)) or np.any(half <= 0):
        raise SceneError(f"box size must be three positive lengths in metres, got {size!r}")
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
    return signs * half


def cylinder_points(radius: float, height: float, segments: int = 16) -> np.ndarray:
    """Two rim rings of a cylinder centred on its frame origin, axis along local z.

    The rings are regular ``segments``-gons inscribed in the rims, so their hull holds
    ``segments / (2 pi) * sin(2 pi / segments)`` of the true volume (97.4 % for 16).

    Parameters
    ----------
    radius, height : float
        Metres.
    segments : int
        Points per ring, at least 3.

    Returns
    -------
    ndarray of shape (2 * segments, 3)
    """
    if not (np.isfinite(radius) and np.isfinite(height) and radius > 0 and height > 0):
        raise SceneError(
            f"cylinder radius and height must be positive metres, got {radius!r}, {height!r}"
        )
    if int(segments) != segments or segments < 3:
        raise SceneError(f"cylinder segments must be an integer >= 3, got {segments!r}")
    angles = np.linspace(0.0, 2.0 * np.pi, int(segments), endpoint=False)
    ring = np.column_stack([radius * np.cos(angles), radius * np.sin(angles)])
    return np.vstack(
        [np.column_stack([ring, np.full(len(ring), z)]) for z in (-height / 2, height / 2)]
    )


def swept_convex_volume(
    points: np.ndarray,
    poses: np.ndarray,
    weights: Sequence[float] = DEFAULT_WEIGHTS,
) -> float:
    """Weighted swept convex volume V_s of one object (Algorithm 1 with Eq. 3.2).

    Each pose p_i is weighted as p_i^w = p_0 + diag(w) (p_i - p_0) (Eq. 3.2):

    - translation: component-wise on the frame origin, t_i^w = t_0 + w_xyz * (t_i - t_0);
    - rotation: the relative rotation R_i R_0^T as a rotation vector in *world* axes (angle
      <= pi: the net turn, not turns accumulated on the way) has its x, y, z components
      scaled by (w_roll, w_pitch, w_yaw), and the result is applied to R_0. With all three
      rotation weights 1 the rotations are used as given: exactly the unweighted pose.

    An object that has not moved (every pose within ``REST_TRANSLATION`` and
    ``REST_ROTATION`` of p_0) costs exactly 1.0 and no hull is computed. Otherwise the poses
    are thinned (see ``_kept_poses``): every dropped pose lies within ``SUBSAMPLE_STEP``
    bounding-box diagonals of weighted point travel after a kept one; p_0 and the last pose
    are always kept. Hulls failing with a qhull precision error are retried with ``QJ``.

    Parameters
    ----------
    points : ndarray of shape (k, 3)
        The object's convex model points (box corners, cylinder rims, mesh hull vertices) in
        its own frame, metres.
    poses : ndarray of shape (m, 7)
        World poses ``[x, y, z, qx, qy, qz, qw]`` over the simulation; ``poses[0]`` is p_0,
        the pose before the removal.
    weights : sequence of 6 floats
        (w_x, w_y, w_z, w_roll, w_pitch, w_yaw), each >= 0; Eq. 3.3 by default.

    Returns
    -------
    float
        volume(hull of all placed points) / volume(hull of the points at p_0), which is at
        least 1 up to rounding.

    Raises
    ------
    SceneError
        If the model points are flat (no volume at p_0); it is a ``ValueError``.
    ValueError
        If an array has the wrong shape or holds non-finite values or a zero quaternion.
    """
    points, translations, quaternions, weights = _checked(points, poses, weights)
    offsets = translations - translations[0]
    if np.all(np.einsum("ij,ij->i", offsets, offsets) <= REST_TRANSLATION**2) and np.all(
        np.abs(quaternions @ quaternions[0]) >= np.cos(REST_ROTATION / 2)
    ):
        return 1.0
    kept = _kept_poses(points, translations, quaternions, weights)
    rotations, translations = _weighted_poses(translations[kept], quaternions[kept], weights)
    placed = points @ rotations.transpose(0, 2, 1) + translations[:, None, :]
    return _hull_volume(placed.reshape(-1, 3)) / _hull_volume(points)


def node_cost(
    passive: Mapping[Hashable, tuple[np.ndarray, np.ndarray]],
    *,
    weights: Sequence[float] = DEFAULT_WEIGHTS,
) -> NodeCost:
    """Cost V_w of a tree node: the maximum weighted swept convex volume (Eq. 3.1).

    Parameters
    ----------
    passive : mapping
        Object id -> ``(points, poses)`` of each passive object, as for
        :func:`swept_convex_volume`.
    weights : sequence of 6 floats
        Eq. 3.2 weights, Eq. 3.3 by default.

    Returns
    -------
    NodeCost
        A node without passive objects costs 0.0: a tree leaf, whose one remaining object
        disturbs nothing, so leaves never need simulating (Section 3.2).
    """
    per_object = {
        key: swept_convex_volume(points, poses, weights) for key, (points, poses) in passive.items()
    }
    return NodeCost(cost=max(per_object.values(), default=0.0), per_object=per_object)


def sequence_damage(node_costs: Sequence[float], lost: int) -> float:
    """Damage of a carried-out sequence: its node costs plus ``LOST_COST`` per lost object.

    This is what the planner minimises and what the robust planner and the benchmarks compare;
    ``sum(node_costs)`` alone is the sequence cost of Section 3.1.
    """
    return float(sum(node_costs)) + LOST_COST * lost


def _checked(points, poses, weights):
    """Validate the inputs; return points, translations, unit quaternions and weights."""
    points = np.asarray(points, dtype=float)
    poses = np.asarray(poses, dtype=float)
    weights = np.asarray(weights, dtype=float)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) < 4:
        raise ValueError(f"points must be a (k, 3) array with k >= 4, got shape {points.shape}")
    if poses.ndim != 2 or poses.shape[1] != 7 or len(poses) == 0:
        raise ValueError(f"poses must be an (m, 7) array with m >= 1, got shape {poses.shape}")
    if not (np.all(np.isfinite(points)) and np.all(np.isfinite(poses))):
        raise ValueError("points or poses hold non-finite values")
    if weights.shape != (6,) or not np.all(np.isfinite(weights)) or np.any(weights < 0):
        raise ValueError(f"weights must be 6 finite values >= 0, got {weights.tolist()}")
    norms = np.sqrt(np.einsum("ij,ij->i", poses[:, 3:], poses[:, 3:]))
    if np.any(norms < 1e-9):
        raise ValueError("poses hold a zero quaternion")
    extents = np.linalg.svd(points - points.mean(axis=0), compute_uv=False)
    if extents[2] <= FLAT_RATIO * extents[0]:
        raise SceneError(
            f"object model points span no volume (principal extents {extents.tolist()} m): "
            "a convex model needs points that do not all lie in one plane"
        )
    return points, poses[:, :3], poses[:, 3:] / norms[:, None], weights


def _kept_poses(points, translations, quaternions, weights) -> np.ndarray:
    """Indices of the poses to place, first and last always among them.

    The travel of the model points along the trajectory is bounded step by step by
    |w_xyz * dt| + max(w_rot) * r_max * d(angle), r_max the points' largest distance from
    the frame origin. A pose is kept where the accumulated travel crosses a multiple of
    ``SUBSAMPLE_STEP`` times the points' bounding-box diagonal, so every dropped pose lies
    within one step of a kept one, and a resting stretch keeps no pose.
    """
    r_max = np.sqrt(np.einsum("ij,ij->i", points, points).max())
    step = SUBSAMPLE_STEP * np.linalg.norm(np.ptp(points, axis=0))
    travel = np.linalg.norm(weights[:3] * np.diff(translations, axis=0), axis=1)
    turns = np.abs(np.einsum("ij,ij->i", quaternions[1:], quaternions[:-1]))
    travel += weights[3:].max() * r_max * 2.0 * np.arccos(np.minimum(turns, 1.0))
    buckets = np.floor(np.concatenate([[0.0], np.cumsum(travel)]) / step)
    kept = np.flatnonzero(np.diff(buckets, prepend=-1.0) > 0)
    return kept if kept[-1] == len(buckets) - 1 else np.append(kept, len(buckets) - 1)


def _weighted_poses(translations, quaternions, weights):
    """Eq. 3.2 applied to poses whose first row is p_0; returns (R (n,3,3), t (n,3))."""
    translations = translations[0] + weights[:3] * (translations - translations[0])
    rotations = Rotation.from_quat(quaternions)
    if np.any(weights[3:] != 1.0):
        relative = (rotations * rotations[0].inv()).as_rotvec()
        rotations = Rotation.from_rotvec(weights[3:] * relative) * rotations[0]
    return rotations.as_matrix(), translations


def _hull_volume(points: np.ndarray) -> float:
    """Convex hull volume; retried with joggled input (QJ) on a qhull precision error."""
    try:
        return ConvexHull(points).volume
    except QhullError:
        return ConvexHull(points, qhull_options="QJ").volume
