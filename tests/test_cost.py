"""Tests of the damage cost: weighted swept convex volume (Algorithm 1, Eq. 3.1-3.3)."""

import numpy as np
import pytest
from scipy.spatial import ConvexHull, QhullError
from scipy.spatial.transform import Rotation

from mentalsim import cost
from mentalsim.errors import SceneError

BOX = (0.1, 0.06, 0.2)  # metres
UNWEIGHTED = (1, 1, 1, 1, 1, 1)
STEPS_PER_SECOND = 240  # pybullet's default rate


def _poses(translations, rotvecs=None):
    """(m, 7) pybullet poses from (m, 3) translations and optional (m, 3) rotation vectors."""
    translations = np.asarray(translations, dtype=float)
    rotvecs = np.zeros_like(translations) if rotvecs is None else np.asarray(rotvecs, float)
    return np.column_stack([translations, Rotation.from_rotvec(rotvecs).as_quat()])


def _line(direction, distance, steps=20):
    """Poses moving from the origin by ``distance`` metres along ``direction``."""
    return _poses(np.outer(np.linspace(0.0, distance, steps), direction))


def _tumble(seconds=5.0):
    """A box's removal gone wrong: pushed along, falls 0.4 m while spinning, rolls, rests."""
    t = np.arange(int(seconds * STEPS_PER_SECOND)) / STEPS_PER_SECOND
    fall = np.clip(t - 1.0, 0.0, np.sqrt(2 * 0.4 / 9.81))
    translations = np.column_stack(
        [0.3 * np.minimum(t, 3.0), 0.05 * np.sin(2.0 * t), -0.5 * 9.81 * fall**2]
    )
    spin = np.clip(t - 1.0, 0.0, 2.0)[:, None] * np.array([4.0, -2.5, 1.5])  # rad/s
    return _poses(translations, spin)


def _reference(points, poses, weights):
    """Algorithm 1 without subsampling, for weights that leave rotations unweighted."""
    t0 = poses[0, :3]
    translations = t0 + np.asarray(weights[:3]) * (poses[:, :3] - t0)
    rotations = Rotation.from_quat(poses[:, 3:]).as_matrix()
    placed = np.einsum("nij,kj->nki", rotations, points) + translations[:, None, :]
    return ConvexHull(placed.reshape(-1, 3)).volume / ConvexHull(points).volume


def test_object_at_rest_costs_exactly_one_without_a_hull(monkeypatch):
    def no_hull(*args, **kwargs):
        raise AssertionError("qhull called for an object at rest")

    monkeypatch.setattr(cost, "ConvexHull", no_hull)
    rng = np.random.default_rng(0)
    poses = np.tile(_poses([[0.2, -0.1, 0.8]], [[0.0, 0.0, 0.7]]), (600, 1))
    poses[1:, :3] += rng.uniform(-1.0, 1.0, (599, 3)) * cost.REST_TRANSLATION / 2
    poses[1:, 3:] += rng.uniform(-1.0, 1.0, (599, 4)) * cost.REST_ROTATION / 10
    assert cost.swept_convex_volume(cost.box_points(BOX), poses) == 1.0
    assert cost.swept_convex_volume(cost.box_points(BOX), poses[:1]) == 1.0


def test_box_translated_along_x_gives_length_ratio():
    length, d = BOX[0], 0.05
    volume = cost.swept_convex_volume(cost.box_points(BOX), _line([1, 0, 0], d))
    assert volume == pytest.approx((length + d) / length, rel=1e-9)


def test_vertical_drop_costs_more_than_equal_horizontal_slide():
    cube, d = cost.box_points((0.1, 0.1, 0.1)), 0.05
    slide = cost.swept_convex_volume(cube, _line([1, 0, 0], d))
    drop = cost.swept_convex_volume(cube, _line([0, 0, -1], d))
    assert slide == pytest.approx(1.5, rel=1e-9)
    assert drop == pytest.approx(2.0, rel=1e-9)  # w_z = 2 (Eq. 3.3)


def test_vertical_weight_two_equals_unweighted_double_move():
    points, d = cost.box_points(BOX), 0.03
    weighted = cost.swept_convex_volume(points, _line([0, 0, -1], d))
    unweighted = cost.swept_convex_volume(points, _line([0, 0, -1], 2 * d), UNWEIGHTED)
    assert weighted == pytest.approx(unweighted, rel=1e-12)
    assert weighted == pytest.approx((BOX[2] + 2 * d) / BOX[2], rel=1e-9)


def test_unit_rotation_weights_use_rotations_as_given():
    steps = np.arange(12)[:, None]
    poses = _poses(steps * [0.01, 0.0, -0.02], steps * [0.3, 0.2, -0.4])  # no pose dropped
    points = cost.box_points(BOX)
    for weights in (cost.DEFAULT_WEIGHTS, UNWEIGHTED, (3, 0, 2, 1, 1, 1)):
        volume = cost.swept_convex_volume(points, poses, weights)
        assert volume == pytest.approx(_reference(points, poses, weights), rel=1e-12)


def test_yaw_weight_two_doubles_the_turn():
    points, degrees = cost.box_points(BOX), np.arange(0, 61, 10)[:, None]
    yaw = np.radians(degrees) * [0.0, 0.0, 1.0]
    weighted = cost.swept_convex_volume(points, _poses(np.zeros_like(yaw), yaw), (1, 1, 1, 1, 1, 2))
    unweighted = cost.swept_convex_volume(points, _poses(np.zeros_like(yaw), 2 * yaw), UNWEIGHTED)
    assert weighted == pytest.approx(unweighted, rel=1e-9)
    assert weighted > 1.5


def test_cylinder_at_rest_costs_one_and_hull_matches_polygon_prism():
    radius, height, segments = 0.04, 0.12, 16
    points = cost.cylinder_points(radius, height, segments)
    assert points.shape == (2 * segments, 3)
    assert np.allclose(np.hypot(points[:, 0], points[:, 1]), radius)
    assert sorted(set(points[:, 2])) == [-height / 2, height / 2]
    assert cost.swept_convex_volume(points, _poses([[0.5, 0.5, 0.1]])) == 1.0
    prism = segments / 2 * radius**2 * np.sin(2 * np.pi / segments) * height
    assert ConvexHull(points).volume == pytest.approx(prism, rel=1e-9)
    assert ConvexHull(points).volume == pytest.approx(np.pi * radius**2 * height, rel=0.03)


def test_box_points_are_the_eight_corners():
    corners = cost.box_points(BOX)
    assert corners.shape == (8, 3)
    assert len(np.unique(corners, axis=0)) == 8
    assert np.allclose(np.abs(corners), np.divide(BOX, 2))


@pytest.mark.parametrize(
    "make",
    [
        lambda: cost.box_points((0.1, 0.0, 0.2)),
        lambda: cost.box_points((0.1, 0.2)),
        lambda: cost.cylinder_points(-0.04, 0.1),
        lambda: cost.cylinder_points(0.04, 0.1, segments=2),
    ],
)
def test_invalid_model_dimensions_raise_scene_error(make):
    with pytest.raises(SceneError):
        make()


def test_node_cost_is_max_over_passive_objects():
    cube = cost.box_points((0.1, 0.1, 0.1))
    passive = {
        "resting": (cube, _poses([[0.0, 0.0, 0.0]])),
        "slid": (cube, _line([1, 0, 0], 0.05)),
        "dropped": (cube, _line([0, 0, -1], 0.05)),
    }
    node = cost.node_cost(passive)
    assert node.per_object == pytest.approx({"resting": 1.0, "slid": 1.5, "dropped": 2.0})
    assert node.cost == node.per_object["dropped"]


def test_node_without_passive_objects_costs_zero():
    node = cost.node_cost({})
    assert node.cost == 0.0
    assert node.per_object == {}


@pytest.mark.parametrize("points", [cost.box_points(BOX), cost.cylinder_points(0.04, 0.12)])
def test_subsampling_changes_long_tumble_volume_by_less_than_two_percent(points):
    poses = _tumble()
    expected = _reference(points, poses, cost.DEFAULT_WEIGHTS)
    assert expected > 50  # a long tumble, not a near-rest case
    assert cost.swept_convex_volume(points, poses) == pytest.approx(expected, rel=0.02)


def test_long_tumble_hull_sees_a_fraction_of_the_poses(monkeypatch):
    sizes = []

    def counting_hull(points, *args, **kwargs):
        sizes.append(len(points))
        return ConvexHull(points, *args, **kwargs)

    monkeypatch.setattr(cost, "ConvexHull", counting_hull)
    points, poses = cost.cylinder_points(0.04, 0.12), _tumble(seconds=2.6)  # 624 steps
    cost.swept_convex_volume(points, poses)
    assert max(sizes) <= len(poses) * len(points) / 4


def test_resting_stretch_keeps_only_its_last_pose():
    moving = _line([1, 0, 0], 0.1, steps=50)
    poses = np.vstack([moving, np.tile(moving[-1], (500, 1))])
    points = cost.box_points(BOX)
    kept = cost._kept_poses(points, poses[:, :3], poses[:, 3:], np.ones(6))
    assert kept[0] == 0
    assert kept[-1] == len(poses) - 1
    assert np.all(kept[:-1] < len(moving))


def test_qhull_precision_error_is_retried_with_joggle(monkeypatch):
    options = []

    def fragile_hull(points, qhull_options=None):
        options.append(qhull_options)
        if qhull_options is None:
            raise QhullError("QH6271 qhull precision error")
        return ConvexHull(points, qhull_options=qhull_options)

    monkeypatch.setattr(cost, "ConvexHull", fragile_hull)
    volume = cost.swept_convex_volume(cost.box_points(BOX), _line([1, 0, 0], 0.05))
    assert volume == pytest.approx(1.5, rel=1e-6)
    assert "QJ" in options


@pytest.mark.parametrize("poses", [_poses([[0.0, 0.0, 0.0]]), _line([1, 0, 0], 0.05)])
def test_flat_model_points_raise_scene_error(poses):
    square = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], dtype=float) * 0.1
    with pytest.raises(SceneError, match="span no volume"):
        cost.swept_convex_volume(square, poses)


@pytest.mark.parametrize(
    ("points", "poses", "weights", "message"),
    [
        (np.zeros((8, 2)), _poses([[0, 0, 0]]), UNWEIGHTED, "points must be"),
        (cost.box_points(BOX)[:3], _poses([[0, 0, 0]]), UNWEIGHTED, "points must be"),
        (cost.box_points(BOX), np.zeros((0, 7)), UNWEIGHTED, "poses must be"),
        (cost.box_points(BOX), np.full((2, 7), np.nan), UNWEIGHTED, "non-finite"),
        (cost.box_points(BOX), np.zeros((2, 7)), UNWEIGHTED, "zero quaternion"),
        (cost.box_points(BOX), _poses([[0, 0, 0]]), (1, 1, 2), "weights must be"),
        (cost.box_points(BOX), _poses([[0, 0, 0]]), (1, 1, -2, 1, 1, 1), "weights must be"),
    ],
)
def test_malformed_input_raises_value_error(points, poses, weights, message):
    with pytest.raises(ValueError, match=message):
        cost.swept_convex_volume(points, poses, weights)
