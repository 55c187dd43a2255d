"""``Physics`` on its own (Sec. 3.1): a scene's world in pybullet, stepped, saved and reused."""

from __future__ import annotations

import math

import numpy as np
import pytest

from conftest import make_scene
from mentalsim.errors import SceneError
from mentalsim.simulation import REST_CHECK, TIMESTEP, Physics

BOTTOM_Z = 0.309  # a DHL box lying on the container floor (conftest.stacked_boxes)


def test_boxes_stacked_at_rest_stay_where_they_are_and_settle_at_the_first_rest_check(
    stacked_boxes,
):
    with Physics(stacked_boxes) as physics:
        before = physics.poses(stacked_boxes.ids)
        assert physics.settle(stacked_boxes.ids) == REST_CHECK
        after = physics.poses(stacked_boxes.ids)
    for i in stacked_boxes.ids:
        assert np.linalg.norm(after[i][:3] - before[i][:3]) < 0.002  # contacts give 1 mm


def test_a_box_let_go_in_the_air_falls_to_the_floor_and_comes_to_rest():
    scene = make_scene("logistics", ("box", "dhl_box", [2.8, 0.0, BOTTOM_Z + 0.2]))
    with Physics(scene) as physics:
        steps = physics.settle(["box"])
        assert physics.at_rest(["box"])
        resting = physics.pose("box")
    assert steps * TIMESTEP > math.sqrt(2 * 0.2 / 9.8)  # at least the time of a 20 cm fall
    assert resting[2] == pytest.approx(BOTTOM_Z, abs=0.005)


def test_a_restored_state_puts_back_the_poses_a_removal_changed(stacked_boxes):
    with Physics(stacked_boxes) as physics:
        saved, before = physics.save(), physics.poses(stacked_boxes.ids)
        physics.place("bottom", [3.0, 0.0, 0.9], [0, 0, 0, 1])  # the top box loses its support
        physics.settle(stacked_boxes.ids)
        assert physics.pose("top")[2] < 0.5  # it fell
        physics.restore(saved)
        physics.discard(saved)
        after = physics.poses(stacked_boxes.ids)
    for i in stacked_boxes.ids:
        np.testing.assert_allclose(after[i], before[i], atol=1e-9)


def test_a_parked_object_is_out_of_the_workspace_and_back_in_when_placed(stacked_boxes):
    with Physics(stacked_boxes) as physics:
        home = physics.pose("barrel")
        physics.park("barrel")
        assert not physics.in_workspace("barrel")
        physics.place("barrel", home[:3], home[3:])
        assert physics.in_workspace("barrel")


def test_a_world_loaded_with_another_scene_steps_as_a_new_world_of_it(stacked_boxes):
    moved = make_scene(
        "logistics",
        ("bottom", "dhl_box", [2.7, 0.1, BOTTOM_Z]),
        ("top", "dhl_box", [2.7, 0.1, BOTTOM_Z + 0.35]),  # dropped 5 cm onto the bottom box
        ("barrel", "barrel", [3.3, 0.4, 0.281]),
        ("bottle", "detergent_bottle", [3.3, -0.4, 0.26]),
    )
    with Physics(moved) as fresh:
        fresh_steps = fresh.settle(moved.ids)
        expected = fresh.poses(moved.ids)
    with Physics(stacked_boxes) as reused:
        reused.settle(stacked_boxes.ids)
        reused.load(moved)
        assert reused.settle(moved.ids) == fresh_steps
        got = reused.poses(moved.ids)
    for i in moved.ids:
        np.testing.assert_allclose(got[i], expected[i], atol=1e-9)


def test_boxes_that_interpenetrate_are_refused_with_both_names():
    scene = make_scene(
        "logistics",
        ("one", "dhl_box", [2.8, 0.0, BOTTOM_Z]),
        ("two", "dhl_box", [2.85, 0.0, BOTTOM_Z]),
    )
    with pytest.raises(SceneError, match="one.*two|two.*one"):
        Physics(scene)
