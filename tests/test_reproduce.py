"""``mentalsim reproduce`` in a reduced form (issue 9): a few scenes of one scenario, run as a
user runs it, with the numbers checked against the paper's definitions and the stored samples."""

from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
import sys
from datetime import timedelta
from pathlib import Path

import numpy as np
import pytest

from factory_support import (
    WorkerProcess,
    factory_env,
    fresh_database,
    job_states,
    redis_server,
    wait_for,
)
from mentalsim.app.reproduction import Config, estimate_seconds, live_factory
from mentalsim.factory.storage import Worker, make_engine, make_sessions, migrate, utcnow
from mentalsim.planner import PRUNE_CATEGORIES

pytestmark = pytest.mark.integration  # a factory and the CLI

TINY = ["--scenario", "logistics", "--scenes", "4", "--variants", "1", "--repetitions", "3",
        "--splits", "3", "--executions", "2"]  # fmt: skip


def _reproduce(*args: str, env=None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "mentalsim.app.cli.main", "reproduce", *args],
        capture_output=True,
        text=True,
        timeout=600,
        env=env,
    )


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("reproduce")
    done = _reproduce(*TINY, "--out", str(out))
    assert done.returncode == 0, done.stderr
    return out, json.loads((out / "results.json").read_text()), done.stdout


def _samples(out):
    with sqlite3.connect(out / "reproduce.db") as db:
        rows = db.execute(
            'SELECT scenes."index", samples.node_costs, samples.second_node_costs, '
            "samples.pruned, samples.total_nodes, samples.significant_nodes, samples.sequence "
            "FROM samples JOIN variants ON variants.id = samples.variant_id "
            "JOIN scenes ON scenes.id = variants.scene_id"
        ).fetchall()
    return [(i, *(json.loads(v) if isinstance(v, str) else v for v in rest)) for i, *rest in rows]


def test_report_and_figures_are_written(run):
    out, results, stdout = run
    report = (out / "report.md").read_text()
    for heading in ("## Table 2", "## Figs. 11-12", "## Fig. 13", "## Fig. 14", "## Damage",
                    "## Discussion", "actual wall time"):  # fmt: skip
        assert heading in report
    figures = sorted(p.name for p in out.glob("*.png"))
    assert figures == [
        "damage.png",
        "fig11_12_logistics_scene0.png",
        "fig11_12_logistics_scene1.png",
        "fig13_logistics.png",
        "fig14_logistics.png",
    ]
    for name in figures:
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert f"]({name})" in report


def test_time_estimates_are_printed_up_front_and_recorded(run):
    _, results, stdout = run
    lines = stdout.splitlines()
    assert "estimated" in lines[1] and "the full run (80 x 5 x 100" in lines[2]
    timing = results["timing"]
    assert timing["actual_seconds"] > 0
    assert timing["estimated_full_run_seconds"] > timing["estimated_seconds"] > 0
    assert set(timing["seconds_per_plan"]) == {"logistics", "supermarket"}


def test_table2_matches_the_stored_samples(run):
    out, results, _ = run
    samples = _samples(out)
    assert len(samples) == 4 * 1 * 3  # scenes x variants x repetitions
    ours = results["table2"]["scenarios"]["logistics"]
    assert [c["scene"] for c in ours["scenes"]] == [0, 1, 2, 3]
    for column in ours["scenes"]:
        mine = [s for s in samples if s[0] == column["scene"]]
        first = [np.mean(s[1]) for s in mine if s[1]]
        assert column["first_cost_per_node"]["mean"] == pytest.approx(np.mean(first))
        assert column["first_cost_per_node"]["std"] == pytest.approx(np.std(first))
        pruned = np.mean([sum(s[3].values()) / s[4] for s in mine])
        assert column["pruned"]["total"] == pytest.approx(pruned)
        significant = np.mean([s[5] / s[4] for s in mine])
        assert column["significant"] == pytest.approx(significant)
    for column in [*ours["scenes"], ours["total"], results["table2"]["total"]]:
        shares = [column["pruned"][k] for k in PRUNE_CATEGORIES]
        assert all(0.0 <= v <= 1.0 for v in [*shares, column["pruned"]["total"]])
        assert sum(shares) == pytest.approx(column["pruned"]["total"])
        assert 0.0 <= column["significant"] <= 1.0
        assert column["first_cost_per_node"]["mean"] >= 1.0  # a node that moves nothing costs 1
    assert results["table2"]["paper"]["total"]["pruned"]["total"] == pytest.approx(0.513)


def test_showcase_taus_follow_the_definitions(run):
    _, results, _ = run
    for entry in results["showcase"]["logistics"]:
        w = np.array(entry["weights"])
        off = ~np.eye(len(w), dtype=bool)
        assert np.allclose((w + w.T)[off], 1.0)  # Eq. 4.5: w_ij + w_ji = 1
        sequences = entry["histogram"]
        assert sum(s["count"] for s in sequences) == entry["repetitions"] == 3
        assert sequences[0]["tau"] == sequences[0]["tau_w"] == 1.0
        for s in sequences:
            assert -1.0 <= s["tau"] <= s["tau_w"] <= 1.0  # d_ij <= 1, so tau_w >= tau


def test_pattern_shares_count_every_sample_pair(run):
    out, results, _ = run
    tendencies = results["tendencies"]["logistics"]
    for name in ("higher", "right", "front"):
        assert 0.0 <= tendencies[name]["share_first"] <= 1.0
        assert 0 < tendencies[name]["pairs"] <= 6 * 12  # 6 pairs in each of the 12 samples


def test_fig13_scores_every_configuration_on_every_split(run):
    _, results, _ = run
    rows = results["fig13"]["logistics"]
    configs = {(r["voting"], r["weights"]) for r in rows}
    assert configs == {("soft", False), ("soft", True), ("binary", False), ("binary", True)}
    assert {r["samples"] for r in rows} == {1, 3}  # all samples and a fifth (at least one)
    assert {r["scenes"] for r in rows} == {4}
    assert len(rows) == 4 * 2 * 3  # configurations x sample levels x splits
    assert all(-1.0 <= r["tau_w"] <= 1.0 for r in rows)


def test_fig14_is_the_gate_after_every_batch(run):
    _, results, _ = run
    config = results["config"]
    evaluations = results["fig14"]["logistics"]["evaluations"]
    assert len(evaluations) == 1 + (config["scenes"] - config["initial"]) // config["batch"]
    assert [e["batch"] for e in evaluations] == list(range(len(evaluations)))
    assert evaluations[0]["promoted"]  # the first model of the object set
    for e in evaluations:
        assert -1.0 <= e["tau_w_q1"] <= e["tau_w_median"] <= e["tau_w_q3"] <= 1.0
        if e["champion_tau_w_median"] is not None:
            assert e["promoted"] == (e["tau_w_median"] >= e["champion_tau_w_median"])


def test_damage_is_measured_for_every_strategy_on_test_scenes(run):
    out, results, _ = run
    damage = results["damage"]["logistics"]
    with sqlite3.connect(out / "reproduce.db") as db:
        test = {i for (i,) in db.execute("SELECT \"index\" FROM scenes WHERE split = 'test'")}
    assert {r["scene"] for r in damage["runs"]} == test
    summary = damage["summary"]
    assert set(summary) == {"learned", "planner", "random", "highest_first", "nearest_first"}
    for entry in summary.values():
        assert entry["executions"] == 2 * len(test)
        assert entry["mean"] >= 3.0  # three removals with passive objects, each costs >= 1
        low, high = entry["capped_ci95"]
        assert low <= entry["capped_mean"] <= high
    for r in damage["runs"]:
        assert all(sorted(o) == sorted(damage["runs"][0]["orders"][0]) for o in r["orders"])


def test_a_fall_worth_a_hundred_nodes_is_capped_and_the_interval_is_over_scenes():
    from mentalsim.app.reproduction import RUN_CAP, summarise_damage

    def scene(index, strategy, costs):
        n = len(costs)
        return {"scene": index, "strategy": strategy, "costs": costs, "lost": [0] * n,
                "failures": [0] * n, "orders": [[]] * n}  # fmt: skip

    runs = [scene(0, "planner", [3.0, 3.0]), scene(1, "planner", [5.0, 5.0]),
            scene(0, "random", [3.0, 2499.5]), scene(1, "random", [5.0, 5.0])]  # fmt: skip
    summary = summarise_damage(runs)
    assert summary["random"]["mean"] == pytest.approx((3 + 2499.5 + 10) / 4)
    assert summary["random"]["capped_mean"] == pytest.approx(((3 + RUN_CAP) / 2 + 5) / 2)
    low, high = summary["planner"]["capped_ci95"]
    assert (low, high) == pytest.approx((3.0, 5.0))  # two scenes resampled: 3, 4 or 5
    assert summary["random"]["worse_than_planner_scenes"] == 1


def test_the_planner_order_damages_less_than_a_random_order(run):
    # held on every test scene of the quick run (12 of 12) and of this tiny run; seed 0 is fixed
    summary = run[1]["damage"]["logistics"]["summary"]
    assert summary["planner"]["mean"] <= summary["random"]["mean"]


def _assert_close(a, b):
    if isinstance(a, dict):
        assert a.keys() == b.keys()
        for key in a:
            _assert_close(a[key], b[key])
    elif isinstance(a, list):
        assert len(a) == len(b)
        for x, y in zip(a, b, strict=True):
            _assert_close(x, y)
    elif isinstance(a, float):
        assert a == pytest.approx(b, rel=1e-12, abs=1e-12)
    else:
        assert a == b


def test_same_seed_gives_the_same_numbers(run, tmp_path):
    _, results, _ = run
    again = _reproduce(*TINY, "--out", str(tmp_path))
    assert again.returncode == 0, again.stderr
    other = json.loads((tmp_path / "results.json").read_text())
    for key in ("table2", "fig13", "fig14", "damage"):
        if key == "fig14":  # seconds and model versions aside, the curve is the same
            strip = [{k: e[k] for k in ("tau_w_median", "promoted")}
                     for e in results[key]["logistics"]["evaluations"]]  # fmt: skip
            same = [{k: e[k] for k in ("tau_w_median", "promoted")}
                    for e in other[key]["logistics"]["evaluations"]]  # fmt: skip
            assert strip == same
        else:  # the same samples; sums may run in another order (jobs finish in any order)
            _assert_close(other[key], results[key])


def test_a_reproduction_from_an_exported_data_set_plans_nothing_and_trains_again(run, tmp_path):
    out, results, _ = run
    dataset = tmp_path / "run.json.gz"
    env = os.environ | {"DATABASE_URL": f"sqlite:///{out / 'reproduce.db'}"}
    name = Config(scenarios=("logistics",), scenes=4, variants=1, repetitions=3).campaign_name(
        "logistics"
    )
    export = subprocess.run(
        [sys.executable, "-m", "mentalsim.app.cli.main", "dataset", "export", "--campaign", name,
         "--out", str(dataset)], capture_output=True, text=True, env=env, timeout=120,
    )  # fmt: skip
    assert export.returncode == 0, export.stderr
    again = _reproduce("--dataset", str(dataset), "--splits", "3", "--executions", "2",
                       "--out", str(tmp_path / "again"))  # fmt: skip
    assert again.returncode == 0, again.stderr
    other = json.loads((tmp_path / "again" / "results.json").read_text())
    _assert_close(other["table2"], results["table2"])  # the same plans, none made again
    with sqlite3.connect(tmp_path / "again" / "reproduce.db") as db:
        assert db.execute("SELECT count(*) FROM samples").fetchone()[0] == 12
        assert db.execute("SELECT count(*) FROM evaluations").fetchone()[0] == len(
            results["fig14"]["logistics"]["evaluations"]
        )
    wrong = _reproduce("--dataset", str(tmp_path / "missing.json.gz"), "--out", str(tmp_path))
    assert wrong.returncode == 2 and "cannot read data set" in wrong.stderr


def test_an_interrupted_runs_partial_data_set_continues_with_the_same_plans(run, tmp_path):
    """A run stopped while its last batch (scene 3) was planned exports its first batch only;
    ``--dataset`` with that file plans the missing batch, and gets the uninterrupted plans."""
    out, results, _ = run
    copy = tmp_path / "interrupted.db"
    with sqlite3.connect(out / "reproduce.db") as db, sqlite3.connect(copy) as target:
        db.backup(target)
    with sqlite3.connect(copy) as db:
        last = (
            "SELECT variants.id FROM variants JOIN scenes ON scenes.id = variants.scene_id "
            'WHERE scenes."index" = 3'
        )
        db.execute(f"DELETE FROM samples WHERE variant_id IN ({last})")
        db.execute(f"DELETE FROM features WHERE variant_id IN ({last})")
        db.execute(f"UPDATE jobs SET status = 'running' WHERE variant_id IN ({last})")
    dataset = tmp_path / "partial.json.gz"
    name = Config(scenarios=("logistics",), scenes=4, variants=1, repetitions=3).campaign_name(
        "logistics"
    )
    export = subprocess.run(
        [sys.executable, "-m", "mentalsim.app.cli.main", "dataset", "export", "--campaign", name,
         "--out", str(dataset)], capture_output=True, text=True, timeout=120,
        env=os.environ | {"DATABASE_URL": f"sqlite:///{copy}"},
    )  # fmt: skip
    assert export.returncode == 0, export.stderr
    assert "3 scenes, 9 samples" in export.stdout and "partial" in export.stdout
    again = _reproduce("--dataset", str(dataset), "--splits", "3", "--executions", "2",
                       "--out", str(tmp_path / "again"))  # fmt: skip
    assert again.returncode == 0, again.stderr
    other = json.loads((tmp_path / "again" / "results.json").read_text())
    _assert_close(other["table2"], results["table2"])  # scene 3 planned again, alike


@pytest.mark.parametrize(
    "args, message",
    [
        (["--scenes", "2"], "--scenes must be at least 3"),
        (["--scenario", "moon"], "unknown scenario 'moon': choose from logistics, supermarket"),
        (["--variants", "0"], "expected a positive integer, got '0'"),
    ],
)
def test_bad_arguments_give_a_one_line_error(tmp_path, args, message):
    done = _reproduce(*args, "--out", str(tmp_path / "out"))
    assert done.returncode == 2
    assert message in done.stderr
    assert "Traceback" not in done.stderr
    assert not (tmp_path / "out").exists()


def test_a_factory_counts_as_running_only_with_fresh_worker_heartbeats(tmp_path):
    url = f"sqlite:///{tmp_path / 'factory.db'}"
    assert not live_factory(f"sqlite:///{tmp_path / 'missing' / 'none.db'}")
    migrate(url, shipped_champions=False)
    assert not live_factory(url)
    engine = make_engine(url)
    with make_sessions(engine).begin() as session:
        session.add(Worker(name="old", state="working",
                           heartbeat_at=utcnow() - timedelta(hours=1)))  # fmt: skip
    assert not live_factory(url)
    with make_sessions(engine).begin() as session:
        session.add(Worker(name="new", state="working", heartbeat_at=utcnow()))
    assert live_factory(url)
    engine.dispose()


def test_estimate_grows_with_the_planned_count_and_shrinks_with_processes():
    per_plan = {"logistics": 0.2, "supermarket": 0.1}
    small = Config(scenes=10, variants=2, repetitions=10, executions=2, processes=1)
    double = Config(scenes=10, variants=2, repetitions=20, executions=2, processes=1)
    extra = 10 * 2 * 10 * (0.2 + 0.1)  # ten more plans per variant, seconds per plan summed
    assert estimate_seconds(double, per_plan) == pytest.approx(
        estimate_seconds(small, per_plan) + extra
    )
    two = Config(scenes=10, variants=2, repetitions=10, executions=2, processes=2)
    assert estimate_seconds(two, per_plan) == pytest.approx(estimate_seconds(small, per_plan) / 2)


def test_a_running_factory_plans_and_trains_the_campaigns(tmp_path):
    with fresh_database("sqlite", tmp_path) as url, redis_server(tmp_path / "redis") as redis:
        env = factory_env(url, redis.url, tmp_path / "var")
        worker = WorkerProcess(env, tmp_path / "worker.log", concurrency=2)
        trainer = subprocess.Popen(
            [sys.executable, "-m", "mentalsim.app.cli.main", "trainer"], env=env,
            stdout=open(tmp_path / "trainer.log", "ab"), stderr=subprocess.STDOUT,  # noqa: SIM115
            start_new_session=True,
        )  # fmt: skip
        try:
            wait_for(lambda: live_factory(url), 60, "the worker's first heartbeat")
            done = _reproduce(*TINY, "--scenes", "3", "--out", str(tmp_path / "out"), env=env)
        finally:
            os.killpg(trainer.pid, signal.SIGTERM)
            trainer.wait(timeout=30)
            worker.stop()
        assert done.returncode == 0, done.stderr[-2000:]
        assert "a running factory does the work" in done.stdout
        results = json.loads((tmp_path / "out" / "results.json").read_text())
        assert results["mode"] == "factory"
        assert not (tmp_path / "out" / "reproduce.db").exists()
        states = job_states(url)
        assert len(states) == 3 and all(s == "done" for s, _, _ in states.values())
        assert all(not w.startswith("reproduce-") for _, _, w in states.values())  # its workers
        evaluations = results["fig14"]["logistics"]["evaluations"]
        assert len(evaluations) == 1 and evaluations[0]["promoted"]  # by the factory's trainer


def test_a_damage_run_whose_noisy_world_does_not_settle_is_drawn_again(monkeypatch):
    """An object falling out while the noisy scene settles, before any removal, used to end
    the whole run after hours of planning; that draw is replaced by the next one."""
    from mentalsim import damage
    from mentalsim.app.reproduction import _damage_task
    from mentalsim.errors import SceneError

    real, draws = damage.execute, []

    def execute(scene, order, *, rng):
        draws.append(rng.integers(2**32))
        if len(draws) == 1:
            raise SceneError("object 'can' is not stable: it leaves the workspace")
        return real(scene, order, rng=rng)

    monkeypatch.setattr(damage, "execute", execute)
    scene = json.loads(
        (Path(__file__).parents[1] / "examples" / "logistics_scene.json").read_text()
    )
    order = ["box_top", "box_bottom", "barrel", "bottle"]
    result = _damage_task((0, 0, scene, "planner", order, 2, 0))
    assert len(result["costs"]) == 2 and len(draws) == 3 and len(set(draws)) == 3
