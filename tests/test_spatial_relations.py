"""The attentional vector sum: spatial prepositions as a person facing the scene uses them."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import ConvexHull

from conftest import make_scene
from mentalsim.catalogue import BUILTIN_TYPES
from mentalsim.spatial_relations import (
    PREPOSITIONS,
    acceptabilities,
    landmark_points,
    spatial_relations,
)


def _relations(*objects):
    """Relations of the first object (trajector) to the second (landmark), by preposition."""
    scene = make_scene("logistics", *objects)
    trajector, landmark = (scene.object(i) for i, _, _ in objects)
    return dict(zip(PREPOSITIONS, spatial_relations(trajector, landmark), strict=True))


def test_box_stacked_on_another_is_above_it_and_not_below():
    r = _relations(("top", "dhl_box", [2.8, 0.0, 0.608]), ("bottom", "dhl_box", [2.8, 0.0, 0.309]))
    assert r["above"] > 0.95
    assert r["below"] < 0.05
    assert max(r[p] for p in ("in_front_of", "behind", "left_of", "right_of")) < 0.05


def test_box_under_another_is_below_it_and_not_above():
    r = _relations(("bottom", "dhl_box", [2.8, 0.0, 0.309]), ("top", "dhl_box", [2.8, 0.0, 0.608]))
    assert r["below"] > 0.95
    assert r["above"] < 0.05


def test_object_on_the_robots_left_is_left_of_and_not_right_of():
    r = _relations(("barrel", "barrel", [2.8, 0.4, 0.281]), ("box", "dhl_box", [2.8, 0.0, 0.309]))
    assert r["left_of"] > 0.9
    assert r["right_of"] == 0.0
    mirrored = _relations(
        ("barrel", "barrel", [2.8, -0.4, 0.281]), ("box", "dhl_box", [2.8, 0.0, 0.309])
    )
    assert mirrored["right_of"] > 0.9
    assert mirrored["left_of"] == 0.0


def test_object_closer_to_the_robot_is_in_front_of_and_not_behind():
    r = _relations(
        ("bottle", "detergent_bottle", [2.4, 0.0, 0.26]), ("box", "dhl_box", [2.9, 0.0, 0.309])
    )
    assert r["in_front_of"] > 0.9
    assert r["behind"] == 0.0
    behind = _relations(
        ("bottle", "detergent_bottle", [3.4, 0.0, 0.26]), ("box", "dhl_box", [2.9, 0.0, 0.309])
    )
    assert behind["behind"] > 0.9
    assert behind["in_front_of"] == 0.0


def test_above_grows_with_the_height_over_the_landmarks_top():
    # straight above the top face: the direction term is 1, the height term decides
    landmark = landmark_points(BUILTIN_TYPES["dhl_box"].shape)  # top face at z = 0.149
    above = PREPOSITIONS.index("above")
    just_above = acceptabilities(np.array([0.0, 0.0, 0.159]), landmark, 0.5)[above]
    high_above = acceptabilities(np.array([0.0, 0.0, 0.349]), landmark, 0.5)[above]
    assert 0.7 < just_above < 0.9 < high_above


def test_acceptabilities_lie_in_the_unit_interval():
    rng = np.random.default_rng(0)
    landmark = landmark_points(BUILTIN_TYPES["dhl_box"].shape)
    for trajector in rng.normal(0.0, 0.5, (200, 3)):
        values = acceptabilities(trajector, landmark, 0.5)
        assert np.all((values >= 0.0) & (values <= 1.0))


@pytest.mark.parametrize("name", ["dhl_box", "barrel", "can"])
def test_landmark_points_fill_the_convex_model(name):
    shape = BUILTIN_TYPES[name].shape
    points = landmark_points(shape)
    hull = ConvexHull(shape.model_points())
    assert len(points) > 200
    assert np.all(points @ hull.equations[:, :3].T + hull.equations[:, 3] <= 1e-9)
    assert ConvexHull(points).volume == pytest.approx(hull.volume)
