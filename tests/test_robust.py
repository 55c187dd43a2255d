"""One removal semantics for planning and execution, and robust answers under noise."""

from __future__ import annotations

import itertools
import json
import time
from pathlib import Path

import numpy as np
import pytest

from mentalsim.cost import DEFAULT_WEIGHTS, LOST_COST, NODE_COST_CAP
from mentalsim.damage import BASELINES, execute
from mentalsim.noise import NOISELESS, Noise, NoiseDraw
from mentalsim.planner import plan
from mentalsim.removal import remove_object, start_scene
from mentalsim.robust import _Race, plan_robust
from mentalsim.scene import parse_scene
from mentalsim.simulation import Physics

DATA = Path(__file__).parent / "data"


def _scene(name: str):
    return parse_scene(json.loads((DATA / name).read_text()))


@pytest.fixture(scope="module")
def regrasp_scene():
    """A container scene whose cheap order needs a re-grasp of a nudged object."""
    return _scene("logistics_regrasp_scene.json")


@pytest.fixture(scope="module")
def brittle_scene():
    """A shelf scene (generated, supermarket seed 7, scene 12) whose nominal optimum disturbs
    more under perception noise than other orders do."""
    return _scene("supermarket_brittle_scene.json")


def _nominal(scene, order):
    return execute(scene, list(order), draw=NoiseDraw(NOISELESS, (0,)))


@pytest.mark.parametrize("name", ["logistics_regrasp_scene.json", "supermarket_relaxed_scene.json"])
def test_an_order_that_execution_carries_out_cheaply_is_never_worse_in_the_planners_tree(name):
    scene = _scene(name)
    runs = [_nominal(scene, order) for order in itertools.permutations(scene.ids)]
    cheapest = min(run.damage for run in runs if not run.failures)
    answer = plan(scene)
    assert answer.sequence is not None and not answer.relaxed
    assert answer.damage <= 1.05 * cheapest + 0.05


def test_the_planners_nominal_answer_costs_what_carrying_it_out_costs(regrasp_scene):
    answer = plan(regrasp_scene)
    run = _nominal(regrasp_scene, answer.sequence)
    assert run.sequence == answer.sequence and not run.lost
    assert run.node_costs == pytest.approx(answer.node_costs, rel=1e-9)


@pytest.mark.parametrize("seed", [3, 5])
def test_planning_and_execution_of_an_order_under_the_same_noise_draw_give_the_same_node_costs(
    regrasp_scene, seed
):
    planned = plan(regrasp_scene, rng=np.random.default_rng(seed), noise=Noise(), exhaustive=True)
    carried_out = execute(
        regrasp_scene, planned.sequence, rng=np.random.default_rng(seed), noise=Noise()
    )
    assert carried_out.sequence == planned.sequence
    assert carried_out.node_costs == pytest.approx(planned.node_costs, rel=1e-9)


def test_an_object_nudged_by_its_grasp_is_grasped_once_more_and_the_order_stays_feasible():
    scene = _scene("logistics_nudge_scene.json")  # the bottle is pushed by its first approach
    order = ["dhl_box_2", "detergent_bottle", "dhl_box_1", "barrel"]
    draw = NoiseDraw(NOISELESS, (0,))
    with Physics(scene) as physics:
        start_scene(physics, scene, draw)
        first = remove_object(physics, scene, order[0], order[1:], draw)
        assert not first.active_moved and not first.out_of_workspace
        second = remove_object(physics, scene, order[1], order[2:], draw)
    assert second.regrasped and not second.active_moved
    run = _nominal(scene, order)
    assert run.sequence == order and not run.failures  # carried out as given, nothing deferred
    assert plan(scene, exhaustive=True).damage <= run.damage  # the tree did not prune it


@pytest.mark.integration  # a pool of two planning processes
def test_on_a_scene_whose_nominal_optimum_is_brittle_the_robust_answer_does_less_damage(
    brittle_scene,
):
    nominal = plan(brittle_scene)
    answer = plan_robust(brittle_scene, seed=1, time_budget=5.0, processes=2)
    assert answer.sequence != nominal.sequence

    def mean_damage(order):  # fresh draws, none of which the robust plan saw
        draws = [NoiseDraw.from_rng(np.random.default_rng([99, k]), Noise()) for k in range(12)]
        return np.mean([execute(brittle_scene, order, draw=d).damage for d in draws])

    assert mean_damage(answer.sequence) < mean_damage(nominal.sequence)
    assert answer.runs >= 3 and answer.expected_damage > 0


def test_with_more_candidates_than_time_to_score_the_nominal_and_the_most_proposed_go_first():
    # twelve candidates, runs of 0.1 s, 1.05 s left on one slot: room for 10 runs. One draw of all
    # twelve would leave none with the three runs an answer needs (the answer would then be the
    # nominal plan's, never carried out); the field is carried to three runs instead: the one
    # with runs, the nominal plan's, the one three plans proposed, then the first proposed of
    # the rest, the search-free baselines last
    scene = _scene("logistics_regrasp_scene.json")
    now = time.perf_counter()
    end = now + 1.05
    race = _Race(scene, (0,), Noise(), DEFAULT_WEIGHTS, None, None, 1, now, end, end, None)
    orders = list(itertools.islice(itertools.permutations(scene.ids), 12))
    race._propose(list(orders[0]), "nearest-first")
    race._propose(list(orders[1]), "highest-first")
    for k, order in enumerate(orders[2:], start=2):
        race._propose(list(order), f"repetition {k}")
    race._propose(list(orders[5]), "nominal")
    race._propose(list(orders[8]), "repetition 12")
    race._propose(list(orders[8]), "repetition 13")
    race.candidates[10].runs = {0: (1.0, 0), 1: (1.2, 0)}
    race.run_seconds = [0.1] * 5
    field = race._field(race.candidates)
    assert [race.candidates.index(c) for c in field] == [10, 5, 8, 2]


@pytest.mark.serial  # wall time: 0.9 s on two processes
def test_a_robust_answer_with_a_budget_full_of_candidates_is_carried_out_under_noise():
    scene = parse_scene(
        json.loads((DATA.parents[1] / "examples" / "logistics_scene.json").read_text())
    )
    answer = plan_robust(scene, seed=0, time_budget=0.9, processes=2, active=scene.ids)
    assert answer.runs >= 3 and answer.expected_damage < LOST_COST  # scored, not just planned


@pytest.mark.integration  # a pool of two planning processes
def test_a_robust_answer_reports_its_expected_damage_spread_and_lost_objects(regrasp_scene):
    # 5 s: time for runs under noise on a machine 3x slower than the development one, where
    # 1.5 s gave only the nominal plan (an answer with no runs reports no spread)
    answer = plan_robust(regrasp_scene, seed=0, time_budget=5, processes=2)
    report = answer.to_dict()
    assert sorted(report["sequence"]) == sorted(regrasp_scene.ids)
    low, high = report["damage_range"]
    assert low <= report["expected_damage"] <= high
    assert report["damage_std"] >= 0 and report["lost_per_run"] >= 0
    best = min(
        (c for c in report["candidates"] if c["runs"] and not c["dropped"]),
        key=lambda c: c["expected_damage"],
    )
    assert best["sequence"] == report["sequence"]
    assert report["nominal"]["sequence"] is not None


@pytest.mark.integration  # a pool of two planning processes
def test_a_robust_answer_is_the_same_in_one_process_and_in_two(regrasp_scene):
    one = plan_robust(regrasp_scene, seed=4, time_budget=60, processes=1)
    two = plan_robust(regrasp_scene, seed=4, time_budget=60, processes=2)
    assert one.sequence == two.sequence  # the race is decided before the budget ends


@pytest.mark.serial  # wall time
def test_a_robust_plan_keeps_to_its_time_budget(regrasp_scene):
    answer = plan_robust(regrasp_scene, seed=2, time_budget=1.0, processes=2)
    assert answer.seconds <= 1.3


@pytest.mark.serial  # wall time
def test_a_robust_plan_out_of_time_before_any_search_finished_answers_nearest_first_and_says_so(
    regrasp_scene,
):
    answer = plan_robust(regrasp_scene, seed=2, time_budget=0.0, processes=1)
    nearest = BASELINES["nearest_first"](regrasp_scene, np.random.default_rng(0))
    assert answer.sequence == nearest and answer.source == "nearest-first"
    assert not answer.complete and answer.nominal is None and answer.seconds < 0.5


def test_a_box_dropped_off_the_shelf_is_reported_as_lost_with_a_bounded_node_cost():
    from conftest import make_scene

    scene = make_scene(  # a salt box on the front edge, a cornflakes box behind it
        "supermarket",
        ("box", "cornflakes_box", [1.375, -0.25, 0.7775]),
        ("salt", "salt_box", [1.24, -0.25, 0.7025]),
    )
    run = _nominal(scene, ["box", "salt"])  # pulling the box out pushes the salt box off
    assert run.lost == ["salt"] and run.sequence == ["box"]
    assert len(run.node_costs) == 1 and 1.0 < run.node_costs[0] <= NODE_COST_CAP
    assert run.damage == pytest.approx(run.cost + LOST_COST)
    answer = plan(scene)
    assert answer.sequence == ["salt", "box"] and not answer.lost
