"""``mentalsim soak`` (issue 14): a seeded chaos soak of a real factory and its invariants."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import psutil
import pytest
from sqlalchemy import delete, select, update

from mentalsim.app.soak import LABELS, Postgres, check_invariants, exit_status
from mentalsim.factory.storage import (
    Evaluation,
    Features,
    Job,
    Model,
    Scene,
    Variant,
    make_engine,
    make_sessions,
)

pytestmark = pytest.mark.integration  # a chaos soak of a real factory

CLI = [sys.executable, "-m", "mentalsim.app.cli.main"]
#: .ci/run sets MENTALSIM_TEST_SOAK_MINUTES=4: this test is then the issue's 4-minute CI soak
MINUTES, SEED = os.environ.get("MENTALSIM_TEST_SOAK_MINUTES", "1.5"), 0


@pytest.fixture(scope="module")
def soak(tmp_path_factory):
    """One short soak of the real factory: its exit status, JSON report and directory."""
    out = tmp_path_factory.mktemp("soak") / "run"
    done = subprocess.run(
        [*CLI, "soak", "--minutes", MINUTES, "--seed", str(SEED), "--out", str(out), "--json"],
        capture_output=True, text=True, timeout=float(MINUTES) * 60 + 480,
    )  # fmt: skip
    assert done.stdout, f"the soak wrote no report (exit {done.returncode}): {done.stderr[-3000:]}"
    return done.returncode, json.loads(done.stdout), out


def _ours(process: psutil.Process, out: Path) -> bool:
    try:
        return str(out) in " ".join(process.cmdline()) or process.environ().get(
            "MENTALSIM_VAR", ""
        ).startswith(str(out))
    except (psutil.NoSuchProcess, psutil.AccessDenied, psutil.ZombieProcess):
        return False


def test_a_short_soak_with_killed_workers_redis_and_trainer_keeps_every_invariant(soak):
    returncode, report, out = soak
    counts = {f["kind"]: f["count"] for f in report["faults"]}
    assert counts[LABELS["worker_kill"]] >= 1
    assert counts[LABELS["redis_kill"]] >= 1
    assert counts[LABELS["trainer_kill_training"]] + counts[LABELS["trainer_kill_idle"]] >= 1
    assert report["fault_count"] >= 6  # at least one of each kind
    broken = [i for i in report["invariants"] if not i["held"]]
    assert (returncode, broken, len(report["invariants"])) == (0, [], 5)
    assert report["drain"] == "finished"
    assert [p.pid for p in psutil.process_iter() if _ours(p, out)] == []  # nothing left running


def test_the_checker_reports_each_invariant_a_tampered_database_breaks(soak):
    """The finished soak's database, changed by hand: a job failed, a done job's features
    gone, no champion, batch 0 rejected after later models trained on it, the last batch's
    evaluation deleted. Each invariant is reported broken, and the soak would exit 1."""
    _, report, out = soak
    postgres = Postgres(out / "postgres")  # the soak's stopped server, started again
    engine = make_engine(postgres.url)
    try:
        sessions = make_sessions(engine)
        assert exit_status(check_invariants(sessions, "soak")) == 0
        with sessions.begin() as session:
            first = session.scalar(select(Job.id).order_by(Job.id))
            second = session.scalar(  # a test scene's: no training set has its features
                select(Job.id).join(Variant, Variant.id == Job.variant_id)
                .join(Scene, Scene.id == Variant.scene_id).where(Scene.split == "test")
            )  # fmt: skip
            lost = "gave up after 3 attempts: the worker was lost each time"
            session.execute(update(Job).where(Job.id == first).values(status="failed", error=lost))
            variant = select(Job.variant_id).where(Job.id == second).scalar_subquery()
            session.execute(delete(Features).where(Features.variant_id == variant))
            session.execute(
                update(Model).where(Model.status == "champion").values(status="retired")
            )
            session.execute(update(Evaluation).where(Evaluation.batch == 0).values(promoted=False))
            last = session.scalar(select(Evaluation.batch).order_by(Evaluation.batch.desc()))
            session.execute(delete(Evaluation).where(Evaluation.batch == last))
        invariants = check_invariants(sessions, "soak")
    finally:
        engine.dispose()
        postgres.close()
    details = {i.name: (i.held, i.detail) for i in invariants}
    assert [held for held, _ in details.values()] == [False] * 5
    stored, jobs, champion, rejected, curve = details.values()
    assert "1 done jobs without features" in stored[1]
    assert f"job {first} of a valid scene failed: gave up after 3 attempts" in jobs[1]
    assert champion[1].endswith(": none")
    assert "samples of rejected batches not marked rejected" in rejected[1]
    assert "trained on batch(es) [0]" in rejected[1]
    assert f"batch(es) {last} not evaluated" in curve[1]
    assert exit_status(invariants) == 1


@pytest.mark.parametrize(
    "arguments, message",
    [
        (["--minutes", "0"], "--minutes must be positive, got '0'"),
        (["--minutes", "four"], "--minutes must be a number of minutes, got 'four'"),
        (["--minutes", "1", "--out", str(Path(__file__).parent)], "must be a new or an empty"),
    ],
)
def test_a_bad_argument_is_one_line_and_exit_status_2(arguments, message):
    done = subprocess.run([*CLI, "soak", *arguments], capture_output=True, text=True, timeout=60)
    assert done.returncode == 2
    assert done.stderr.strip().count("\n") == 0 and message in done.stderr
    assert done.stdout == ""
