"""The mental simulation planner: physics that matches intuition, pruning that keeps the optimum."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from conftest import make_scene
from mentalsim.clustering import by_cluster, clusters, plan_scene
from mentalsim.cost import LOST_COST
from mentalsim.generation import generate_scenes
from mentalsim.noise import Noise
from mentalsim.planner import PRUNE_RULES, plan, pruned_counts, tree_size
from mentalsim.repetitions import plan_repetitions
from mentalsim.scenarios import BUILTIN_SCENARIOS
from mentalsim.scene import parse_scene


def test_tree_of_four_objects_has_forty_removal_nodes():
    assert tree_size(4) == 40
    assert tree_size(3) == 9
    assert tree_size(2, extra_passive=True) == 4


def test_box_lying_on_top_of_another_is_removed_before_it(stacked_boxes):
    result = plan(stacked_boxes)
    sequence = result.sequence
    assert sequence.index("top") < sequence.index("bottom")


def test_pulling_the_bottom_box_disturbs_the_box_on_top(stacked_boxes):
    result = plan(stacked_boxes, exhaustive=True, active=["bottom", "top"])
    # removing "bottom" first drags "top" out of the container: that branch is infeasible
    assert result.pruned["out_of_workspace"] >= 1
    assert result.sequence[0] == "top"


def test_pruned_nodes_are_counted_per_rule_in_the_order_of_the_table(stacked_boxes):
    keys = [rule.key for rule in PRUNE_RULES]
    assert list(plan(stacked_boxes).pruned) == keys
    assert pruned_counts() == dict.fromkeys(keys, 0)
    both = pruned_counts({"cost_exceeded": 2}, {"cost_exceeded": 1, "active_moved": 3})
    assert list(both) == keys and list(both.values()) == [0, 3, 3, 0, 0]


def test_object_in_front_is_removed_before_the_one_behind():
    scene = make_scene(
        "logistics",
        ("front", "dhl_box", [2.6, 0.0, 0.309]),
        ("behind", "dhl_box", [3.1, 0.0, 0.309]),
    )
    result = plan(scene, exhaustive=True)
    assert result.sequence == ["front", "behind"]


def test_can_in_front_on_the_shelf_is_removed_before_the_box_behind():
    scene = make_scene(
        "supermarket",
        ("box", "cornflakes_box", [1.60, -0.25, 0.7775]),
        ("can", "can", [1.45, -0.25, 0.675]),
    )
    assert plan(scene, exhaustive=True).sequence == ["can", "box"]


def test_objects_far_apart_cost_one_per_node_whatever_the_order():
    scene = make_scene(
        "logistics",
        ("a", "dhl_box", [2.5, -0.8, 0.309]),
        ("b", "dhl_box", [2.5, 0.8, 0.309]),
        ("c", "barrel", [3.6, -0.6, 0.281]),
        ("d", "detergent_bottle", [3.6, 0.6, 0.26]),
    )
    result = plan(scene, exhaustive=True)
    assert result.node_costs == pytest.approx([1.0, 1.0, 1.0], abs=0.02)
    assert result.second_node_costs == pytest.approx([1.0, 1.0, 1.0], abs=0.02)


def test_passive_object_that_does_not_move_costs_exactly_one():
    scene = make_scene(
        "logistics",
        ("a", "dhl_box", [2.6, -0.6, 0.309]),
        ("b", "barrel", [3.4, 0.6, 0.281]),
    )
    result = plan(scene, exhaustive=True)
    assert result.node_costs == [1.0]
    assert result.cost == 1.0


def test_noisy_plans_are_identical_for_the_same_seed(stacked_boxes):
    first = plan_repetitions(stacked_boxes, 3, seed=7, processes=1)
    again = plan_repetitions(stacked_boxes, 3, seed=7, processes=1)
    assert [p.sequence for p in first.plans] == [p.sequence for p in again.plans]
    assert [p.node_costs for p in first.plans] == [p.node_costs for p in again.plans]


def test_repetitions_in_parallel_match_repetitions_in_one_process(stacked_boxes):
    serial = plan_repetitions(stacked_boxes, 4, seed=3, processes=1)
    parallel = plan_repetitions(stacked_boxes, 4, seed=3, processes=2)
    assert [p.sequence for p in serial.plans] == [p.sequence for p in parallel.plans]


def test_preference_weights_of_repetitions_are_complementary(stacked_boxes):
    result = plan_repetitions(stacked_boxes, 6, seed=1, noise=Noise(), processes=2)
    w = result.weights()
    off_diagonal = ~np.eye(4, dtype=bool)
    assert np.allclose((w + w.T)[off_diagonal], 1.0)
    top, bottom = result.labels.index("top"), result.labels.index("bottom")
    assert w[top, bottom] == 1.0
    assert sum(c for _, c in result.frequencies()) == 6


@pytest.mark.parametrize("scenario", ["logistics", "supermarket"])
def test_pruned_search_finds_the_exhaustive_optimum_on_generated_scenes(scenario):
    scenes = generate_scenes(BUILTIN_SCENARIOS[scenario], 2, seed=11, variants=1)
    for (scene,) in scenes:
        pruned, full = plan(scene), plan(scene, exhaustive=True)
        assert pruned.sequence == full.sequence
        assert math.isclose(pruned.cost, full.cost, rel_tol=1e-9)
        assert pruned.simulated_nodes <= full.simulated_nodes
        assert pruned.pruned_nodes + pruned.simulated_nodes <= pruned.total_nodes


def test_nominal_plan_does_not_depend_on_the_rng(stacked_boxes):
    a = plan(stacked_boxes, rng=np.random.default_rng(1))
    b = plan(stacked_boxes, rng=np.random.default_rng(2))
    assert a.sequence == b.sequence and a.node_costs == b.node_costs


def test_scene_without_a_strictly_feasible_order_still_gets_a_full_sequence():
    # a cornflakes box leaning on a can, a tomato-sauce box in front of the salt box: under this
    # draw of noise every order pushes an object to grasp away twice or drops something, so the
    # relaxed search decides
    scene = parse_scene(
        {
            "scenario": "supermarket",
            "objects": [
                {
                    "id": "cornflakes_box",
                    "type": "cornflakes_box",
                    "position": [1.609936, -0.255442, 0.732696],
                    "orientation": [0.8331656, 0.21321138, 0.12648242, 0.49434623],
                },
                {
                    "id": "salt_box",
                    "type": "salt_box",
                    "position": [1.643681, -0.538919, 0.65499],
                    "orientation": [0.70595426, -0.04035568, -0.04035554, 0.70595427],
                },
                {
                    "id": "can",
                    "type": "can",
                    "position": [1.556464, -0.186461, 0.674942],
                    "orientation": [-0.429929, -0.5611746, -0.11974875, 0.6970684],
                },
                {
                    "id": "tomato_sauce_box",
                    "type": "tomato_sauce_box",
                    "position": [1.520218, -0.481617, 0.68749],
                    "orientation": [-1.5e-07, -3e-08, 0.67542833, 0.73742563],
                },
            ],
        }
    )
    result = plan(scene, rng=np.random.default_rng(11), noise=Noise())
    assert result.relaxed
    assert sorted(result.sequence) == sorted(scene.ids)
    assert result.lost and result.sequence[-len(result.lost) :] == result.lost  # listed last
    assert result.damage == pytest.approx(result.cost + LOST_COST * len(result.lost))
    assert result.pruned["active_moved"] > 0


@pytest.mark.serial  # the robust answers' wall time
def test_planner_benchmark_reports_the_figures_the_issue_names():
    from mentalsim.app.benchmarks import planner as planner_benchmark

    speed = planner_benchmark.speed(scenes_per_scenario=1)
    for key in ("seconds_per_plan", "pruned_fraction", "speedup_2_processes", "physics_fraction"):
        assert speed[key] > 0
    assert speed["scenes"] == 2 and speed["optimum_unchanged"] == 1.0
    oracle = planner_benchmark.oracle(scenes_per_scenario=1)
    assert oracle["scenes"] == 2 and oracle["within_target"] == 2  # within 5 % + 0.05
    noise = planner_benchmark.noise(scenes_per_scenario=1, test_draws=2, selection_draws=2)
    for name in ("logistics", "supermarket"):
        figures = noise[name]
        assert figures["robust_cost"] >= 3.0 and figures["nearest_first_cost"] >= 3.0
        assert figures["robust_seconds_max"] <= 1.5 * planner_benchmark.DEFAULT_BUDGET
    table2 = planner_benchmark.table2(scenes_per_scenario=1, variants=1, repetitions=1)
    assert 0 <= table2["logistics"]["active_moved_share"] <= 1
    assert table2["supermarket"]["plans"] == 1


def test_a_reused_physics_client_plans_exactly_like_a_new_one(stacked_boxes):
    from mentalsim import simulation

    simulation._SPARE_CLIENTS.clear()
    fresh = plan(stacked_boxes, exhaustive=True)
    assert simulation._SPARE_CLIENTS  # the closed Physics left its emptied client behind
    reused = plan(stacked_boxes, exhaustive=True)
    assert reused.sequence == fresh.sequence
    assert reused.node_costs == fresh.node_costs
    assert reused.simulated_nodes == fresh.simulated_nodes


def test_a_plan_out_of_time_stops_even_before_it_found_a_complete_sequence(stacked_boxes):
    """The deadline holds before the first complete sequence too (S1): no sequence, and the
    caller decides (the robust plan answers nearest-first)."""
    result = plan(stacked_boxes, exhaustive=True, time_budget=0.0)
    assert not result.complete and result.sequence is None and result.simulated_nodes == 0
    assert plan(stacked_boxes, exhaustive=True).complete


def test_pulling_the_bottom_box_first_has_a_large_pair_regret_and_far_objects_none(stacked_boxes):
    result = plan(stacked_boxes, exhaustive=True)
    regret = np.array(result.pair_regret)
    k = {object_id: i for i, object_id in enumerate(stacked_boxes.ids)}
    assert regret[k["bottom"], k["top"]] >= 10.0  # drags the top box out of the container
    assert regret[k["top"], k["bottom"]] == 0.0  # the best order's own direction
    assert regret[k["barrel"], k["bottle"]] == pytest.approx(0.0, abs=0.05)  # they never touch
    assert regret[k["bottle"], k["barrel"]] == pytest.approx(0.0, abs=0.05)


def test_pruned_pair_regrets_never_exceed_the_exhaustive_ones_on_generated_scenes():
    (scene,), (other,) = generate_scenes(BUILTIN_SCENARIOS["supermarket"], 2, seed=5, variants=1)
    for s in (scene, other):
        pruned, full = plan(s), plan(s, exhaustive=True)
        assert np.all(np.array(pruned.pair_regret) <= np.array(full.pair_regret) + 1e-6)


def test_a_repetition_whose_noisy_world_does_not_settle_fails_alone():
    # a generated shelf scene (full-size supermarket run, variant of job 61) whose can rolls off
    # the shelf in some draws of perception noise while the scene settles
    path = Path(__file__).parent / "data" / "supermarket_rolling_can_scene.json"
    scene = parse_scene(json.loads(path.read_text()))
    result = plan_repetitions(scene, 25, seed=1, processes=2)
    assert result.unsettled == [22, 24]
    assert len(result.plans) == 23 and sorted(result.numbers + result.unsettled) == list(range(25))
    assert result.to_dict()["repetitions"] == 25


def _twelve_objects():
    path = Path(__file__).parent / "data" / "logistics_12_scene.json"
    return parse_scene(json.loads(path.read_text()))


def test_each_cluster_starts_without_the_earlier_clusters_and_the_rest_where_they_left_it():
    scene = _twelve_objects()
    groups, seen = clusters(scene), []

    def step(current, group):  # every other object moves 1 cm along x
        seen.append(current)
        others = [o for o in current.objects if o.id not in group]
        return group, {
            o.id: [o.position[0] + 0.01, *o.position[1:], *o.orientation] for o in others
        }

    assert by_cluster(scene, step) == groups
    for k, current in enumerate(seen):
        assert sorted(current.ids) == sorted(i for g in groups[k:] for i in g)
        for o in current.objects:
            assert o.position[0] == pytest.approx(scene.object(o.id).position[0] + 0.01 * k)
    assert by_cluster(scene, lambda current, group: (group, None)) == groups[:1]  # failed: stop


def test_plan_scene_of_twelve_objects_removes_every_object_once_cluster_by_cluster():
    scene = _twelve_objects()
    result = plan_scene(scene)
    groups = clusters(scene)
    assert len(groups) == 3
    assert [sorted(result.sequence[4 * k : 4 * k + 4]) for k in range(3)] == [
        sorted(g) for g in groups
    ]
    # clusters plan with 8, then 4 extra passive objects (64 nodes each), the last without (40)
    assert result.total_nodes == 64 + 64 + 40 and len(result.node_costs) == 11
