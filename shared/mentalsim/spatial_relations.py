"""Spatial relations between two objects: the attentional vector sum (Section 4.3.1).

The AVS model of Regier and Carlson (2001) rates how acceptable a spatial preposition is for a
*trajector* (the object located) relative to a *landmark* (the reference object), in [0, 1]:

1. the landmark is a set of points L (here a dense grid through its convex model, at its pose);
   the trajector is one point t (its centre);
2. attention is focused on the landmark point f nearest to t and decays exponentially with
   the distance from f: a_i = exp(-|l_i - f| / (LAMBDA * s)), s the landmark's size (the
   diagonal of its bounding box), so that the beam covers the same share of any landmark;
3. the vector sum is v = sum_i a_i (t - l_i): the attention-weighted directions from the
   landmark points to the trajector;
4. the angle delta between v and the preposition's reference direction gives the direction
   term g(delta) = clip(1 - delta / ANGLE_LIMIT, 0, 1): 1 along the reference direction,
   falling linearly to 0 at ANGLE_LIMIT;
5. for *above* and *below*, g is multiplied by the AVS height term, the mean of two sigmoids
   of the trajector's height over the landmark's top and bottom: about 1 above the top, 1/2
   between top and bottom and 0 below the bottom (mirrored for below).

Directions are the robot's point of view (the robot looks along +x, z is up, y is its left):
*in front of* the landmark is closer to the robot (-x), *behind* further away (+x), *left of*
+y, *right of* -y, *above* +z, *below* -z.

Deviation from the original: Regier and Carlson scale the attentional beam by the distance
between trajector and landmark; here it is scaled by the landmark's size, so that objects that
touch (distance 0, the common case in a cluttered scene) still attend to a part of the
landmark and not to a single point.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
from scipy.spatial import ConvexHull

from mentalsim.catalogue import Shape
from mentalsim.scene import SceneObject, rotation_matrix

PREPOSITIONS = ("in_front_of", "behind", "above", "below", "left_of", "right_of")
"""The six prepositions, in the order of :func:`spatial_relations` and the features."""

REFERENCE_DIRECTIONS = np.array(
    [
        [-1.0, 0.0, 0.0],
        [1.0, 0.0, 0.0],
        [0.0, 0.0, 1.0],
        [0.0, 0.0, -1.0],
        [0.0, 1.0, 0.0],
        [0.0, -1.0, 0.0],
    ]
)
"""Unit reference direction of each preposition (world frame), rows in ``PREPOSITIONS`` order."""

LAMBDA = 0.5  # attentional beam width, in landmark sizes: a point one size from f weighs e^-2
ANGLE_LIMIT = 90.0  # degrees between v and the reference direction where g falls to 0
HEIGHT_GAIN = 50.0  # 1/m, slope of the height sigmoids: 2 cm above the top gives 0.73
GRID_POINTS = 7  # landmark grid points per axis of the model's bounding box (before clipping)
_INSIDE_TOLERANCE = 1e-9  # metres a grid point may lie outside the convex model


@lru_cache(maxsize=64)
def _grid(shape: Shape) -> np.ndarray:
    points = shape.model_points()
    hull = ConvexHull(points)
    lo, hi = points.min(axis=0), points.max(axis=0)
    axes = [np.linspace(lo[k], hi[k], GRID_POINTS) for k in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    inside = np.all(grid @ hull.equations[:, :3].T + hull.equations[:, 3] <= _INSIDE_TOLERANCE, 1)
    grid = np.vstack([grid[inside], points])  # the model's corners and rims always take part
    grid.setflags(write=False)  # shared by every call: handed out as copies
    return grid


def landmark_points(shape: Shape) -> np.ndarray:
    """The landmark points of a shape in its own frame, shape (k, 3), metres.

    A regular grid of ``GRID_POINTS`` per axis through the shape's bounding box, kept where it
    lies inside the convex model, together with the model points (box corners, cylinder rims,
    mesh hull vertices).
    """
    return _grid(shape).copy()


def acceptabilities(
    trajector: np.ndarray, landmark: np.ndarray, landmark_size: float
) -> np.ndarray:
    """AVS acceptability of each preposition for a trajector point and landmark points.

    Parameters
    ----------
    trajector : ndarray of shape (3,)
        The trajector's point (world frame, metres).
    landmark : ndarray of shape (k, 3)
        The landmark's points (world frame, metres).
    landmark_size : float
        The landmark's size s (metres) that scales the attentional beam.

    Returns
    -------
    ndarray of shape (6,)
        Acceptability in [0, 1] of "trajector <preposition> landmark" for each of
        ``PREPOSITIONS``. A trajector point on the landmark's focus (v = 0) accepts none.
    """
    trajector = np.asarray(trajector, float)
    offsets = trajector - landmark  # vectors from the landmark points to the trajector
    focus = landmark[np.argmin(np.einsum("ij,ij->i", offsets, offsets))]
    attention = np.exp(-np.linalg.norm(landmark - focus, axis=1) / (LAMBDA * landmark_size))
    vector = attention @ offsets
    length = math.hypot(*vector)
    if length < 1e-12:
        return np.zeros(len(PREPOSITIONS))
    cosines = np.clip(REFERENCE_DIRECTIONS @ (vector / length), -1.0, 1.0)
    direction = np.clip(1.0 - np.degrees(np.arccos(cosines)) / ANGLE_LIMIT, 0.0, 1.0)
    top, bottom = float(landmark[:, 2].max()), float(landmark[:, 2].min())
    height = trajector[2]
    above = (_sigmoid(height - top) + _sigmoid(height - bottom)) / 2
    below = (_sigmoid(bottom - height) + _sigmoid(top - height)) / 2
    direction[PREPOSITIONS.index("above")] *= above
    direction[PREPOSITIONS.index("below")] *= below
    return direction


def _sigmoid(x: float) -> float:
    return float(0.5 * (1.0 + np.tanh(0.5 * HEIGHT_GAIN * x)))  # 1 / (1 + exp(-gain x))


def spatial_relations(trajector: SceneObject, landmark: SceneObject) -> np.ndarray:
    """Acceptability of "trajector <preposition> landmark" for each of ``PREPOSITIONS``.

    The trajector is its centre; the landmark its :func:`landmark_points` at its pose, of size
    the diagonal of its bounding box. Returns an ndarray of shape (6,) with values in [0, 1].
    """
    shape = landmark.type.shape
    rotation = rotation_matrix(landmark.orientation)
    points = _grid(shape) @ rotation.T + np.asarray(landmark.position)
    size = math.hypot(*shape.extents)
    return acceptabilities(np.asarray(trajector.position), points, size)
