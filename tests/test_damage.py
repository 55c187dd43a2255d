"""Carrying out a given removal order in simulation, and the baseline orders."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from mentalsim.damage import BASELINES, execute, execute_many
from mentalsim.noise import Noise, NoiseDraw


def _mean_cost(scene, order, runs=4):
    return np.mean(
        [execute(scene, order, rng=np.random.default_rng([7, r])).cost for r in range(runs)]
    )


def test_pulling_the_bottom_box_first_does_more_damage_than_taking_the_top_one_off(
    stacked_boxes,
):
    top_first = _mean_cost(stacked_boxes, ["top", "bottom", "barrel", "bottle"])
    bottom_first = _mean_cost(stacked_boxes, ["bottom", "top", "barrel", "bottle"])
    assert top_first < 3.5  # three nodes that barely move anything
    assert bottom_first > top_first + 1.0


def test_a_box_dragged_out_of_the_container_is_lost(stacked_boxes):
    done = execute(
        stacked_boxes, ["bottom", "top", "barrel", "bottle"], rng=np.random.default_rng(0)
    )
    assert done.lost == ["top"]
    assert "top" not in done.sequence
    assert len(done.node_costs) == 2  # bottom (disturbing top, barrel, bottle), then barrel


def test_every_removal_but_the_last_is_a_node_of_the_executed_sequence(stacked_boxes):
    done = execute(
        stacked_boxes, ["top", "bottom", "barrel", "bottle"], rng=np.random.default_rng(1)
    )
    assert done.sequence == ["top", "bottom", "barrel", "bottle"]
    assert len(done.node_costs) == 3
    assert done.cost == pytest.approx(sum(done.node_costs))
    assert all(c >= 1.0 for c in done.node_costs)  # an object at rest costs exactly 1 (Eq. 3.1)


def test_execution_is_deterministic_given_the_seed(stacked_boxes):
    order = ["barrel", "top", "bottom", "bottle"]
    first = execute(stacked_boxes, order, rng=np.random.default_rng(5))
    again = execute(stacked_boxes, order, rng=np.random.default_rng(5))
    assert first == again


def test_orders_carried_out_together_do_what_each_does_alone(stacked_boxes):
    """``execute_many`` simulates a shared beginning once and restores its saved state for each
    continuation: every one of the 24 orders still meets exactly what it meets alone."""
    orders = [list(order) for order in itertools.permutations(stacked_boxes.ids)]
    draw = NoiseDraw.from_rng(np.random.default_rng(3), Noise())
    together = execute_many(stacked_boxes, orders, draw=draw)
    assert together == [execute(stacked_boxes, order, draw=draw) for order in orders]
    assert len({round(e.damage, 6) for e in together}) > 3  # orders that differ, not one outcome


def test_an_order_that_is_not_a_permutation_of_the_scene_is_rejected(stacked_boxes):
    with pytest.raises(ValueError, match="not an order"):
        execute(stacked_boxes, ["top", "bottom"], rng=np.random.default_rng(0))


def test_highest_first_takes_the_box_on_top_before_the_one_below(stacked_boxes):
    order = BASELINES["highest_first"](stacked_boxes, np.random.default_rng(0))
    assert order.index("top") < order.index("bottom")


def test_nearest_first_starts_with_the_object_nearest_the_gripper(stacked_boxes):
    order = BASELINES["nearest_first"](stacked_boxes, np.random.default_rng(0))
    start = np.asarray(stacked_boxes.scenario.gripper_start)
    distances = [
        np.linalg.norm(np.asarray(stacked_boxes.object(i).position) - start) for i in order
    ]
    assert distances == sorted(distances)


def test_random_order_is_a_seeded_permutation(stacked_boxes):
    first = BASELINES["random"](stacked_boxes, np.random.default_rng(3))
    assert sorted(first) == sorted(stacked_boxes.ids)
    assert first == BASELINES["random"](stacked_boxes, np.random.default_rng(3))
