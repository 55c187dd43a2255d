"""The data factory against a real Redis, real databases and real worker processes."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from datetime import datetime
from datetime import time as clock

import pytest
from sqlalchemy import func, select

from factory_support import (
    WorkerProcess,
    all_finished,
    factory_env,
    fresh_database,
    job_states,
    redis_server,
    wait_for,
)
from mentalsim.catalogue import BUILTIN_TYPES
from mentalsim.factory.jobs import (
    CampaignSpec,
    campaign_scenario,
    enqueue_scenes,
    get_or_create_campaign,
    send_queued,
)
from mentalsim.factory.load_gate import LoadGate, in_window
from mentalsim.factory.queue import sender
from mentalsim.factory.settings import load_settings
from mentalsim.factory.storage import (
    Features,
    Job,
    Sample,
    Scene,
    Variant,
    make_engine,
    make_sessions,
)
from mentalsim.generation import generate_scenes
from mentalsim.scenarios import load_scenario
from mentalsim.scene import load_scene
from mentalsim.visibility import load_calibration

pytestmark = pytest.mark.integration  # Redis, databases and worker processes

EXAMPLES = os.path.join(os.path.dirname(__file__), "..", "examples")


def _enqueue(database_url, redis_url, monkeypatch, *, scenes=2, repetitions=4, raw=None):
    """Store jobs for the example scenes (or raw scene JSON) and send their ids."""
    monkeypatch.setenv("REDIS_URL", redis_url)
    engine = make_engine(database_url)
    sessions = make_sessions(engine)
    scene = load_scene(os.path.join(EXAMPLES, "logistics_scene.json"))
    spec = CampaignSpec(
        name="test", scenario="logistics", object_set=[], variants=1, repetitions=repetitions
    )
    with sessions.begin() as session:
        campaign = get_or_create_campaign(session, spec)
        ids = enqueue_scenes(session, campaign, [[scene]] * scenes)
        if raw is not None:
            variant = session.get(Variant, session.get(Job, ids[-1]).variant_id)
            variant.scene_json = raw
    send_queued(sessions, sender(load_settings()), ids)
    engine.dispose()
    return ids


def _counts(database_url):
    engine = make_engine(database_url)
    with make_sessions(engine)() as session:
        samples = session.scalar(select(func.count()).select_from(Sample))
        unique = session.scalar(
            select(func.count()).select_from(
                select(Sample.variant_id, Sample.repetition).distinct().subquery()
            )
        )
        features = session.scalar(select(func.count()).select_from(Features))
    engine.dispose()
    return samples, unique, features


@pytest.fixture(params=["sqlite", "postgresql"])
def database(request, tmp_path):
    with fresh_database(request.param, tmp_path) as url:
        yield url


@pytest.fixture
def broker(tmp_path):
    with redis_server(tmp_path / "redis") as server:
        yield server


def test_queued_jobs_are_planned_and_every_sample_is_stored_once(
    database, broker, tmp_path, monkeypatch
):
    ids = _enqueue(database, broker.url, monkeypatch, scenes=3, repetitions=3)
    worker = WorkerProcess(factory_env(database, broker.url, tmp_path), tmp_path / "w.log", 2)
    try:
        wait_for(lambda: all_finished(database), 180, "all jobs to finish")
    finally:
        worker.stop()
    assert {s for s, _, _ in job_states(database).values()} == {"done"}
    assert _counts(database) == (len(ids) * 3, len(ids) * 3, len(ids))


def test_a_killed_worker_leaves_its_job_to_another_and_nothing_is_stored_twice(
    broker, tmp_path, monkeypatch
):
    with fresh_database("postgresql", tmp_path) as database:
        ids = _enqueue(database, broker.url, monkeypatch, scenes=4, repetitions=12)
        env = factory_env(database, broker.url, tmp_path)
        victim = WorkerProcess(env, tmp_path / "victim.log")
        running = wait_for(
            lambda: [i for i, (s, _, w) in job_states(database).items() if s == "running"],
            120,
            "the first worker to start a job",
        )
        victim.kill()
        survivor = WorkerProcess(env, tmp_path / "survivor.log")
        try:
            wait_for(lambda: all_finished(database), 240, "the survivor to finish every job")
        finally:
            survivor.stop()
        states = job_states(database)
        assert {s for s, _, _ in states.values()} == {"done"}
        assert states[running[0]][1] == 2  # started by the victim, finished by the survivor
        assert _counts(database) == (len(ids) * 12, len(ids) * 12, len(ids))


def test_a_redis_killed_and_restarted_loses_no_job(tmp_path, monkeypatch):
    """SIGKILL, not a graceful stop: messages of the last second may be gone with it, and the
    jobs table brings them back (a job queued long after its message was sent is resent)."""
    with fresh_database("sqlite", tmp_path) as database:
        with redis_server(tmp_path / "redis") as broker:
            ids = _enqueue(database, broker.url, monkeypatch, scenes=6, repetitions=4)
            worker = WorkerProcess(factory_env(database, broker.url, tmp_path), tmp_path / "w.log")
            try:
                wait_for(
                    lambda: any(s == "done" for s, _, _ in job_states(database).values()),
                    120,
                    "a first job to finish",
                )
                broker.kill()
                time.sleep(2)
                broker.start()
                wait_for(lambda: all_finished(database), 240, "every job after the restart")
            finally:
                worker.stop()
        assert {s for s, _, _ in job_states(database).values()} == {"done"}
        assert _counts(database)[0] == len(ids) * 4


def test_a_job_that_crashes_its_worker_every_time_fails_after_the_attempt_cap(
    tmp_path, monkeypatch
):
    with fresh_database("sqlite", tmp_path) as database, redis_server(tmp_path / "r") as broker:
        ids = _enqueue(database, broker.url, monkeypatch, scenes=3, repetitions=40)
        poisoned = ids[0]
        worker = WorkerProcess(factory_env(database, broker.url, tmp_path), tmp_path / "w.log")
        killed = set()

        def crash_poisoned_job():
            status, attempts, who = job_states(database)[poisoned]
            if status == "running" and (attempts, who) not in killed:
                killed.add((attempts, who))
                os.kill(int(who.rsplit(":", 1)[1]), signal.SIGKILL)  # as a segfault would
            return all_finished(database)

        try:
            wait_for(crash_poisoned_job, 300, "the campaign to end", every=0.05)
        finally:
            worker.stop()
        states = job_states(database)
        assert states[poisoned][0] == "failed"
        assert states[poisoned][1] == 3
        assert all(states[i][0] == "done" for i in ids[1:])
        engine = make_engine(database)
        with make_sessions(engine)() as session:
            error = session.get(Job, poisoned).error
        engine.dispose()
        assert "gave up after 3 attempts" in error


def test_a_scene_that_fails_validation_becomes_a_failed_job_with_a_readable_reason(
    tmp_path, monkeypatch
):
    bad = {
        "scenario": "logistics",
        "objects": [{"id": "x", "type": "piano", "position": [3, 0, 1]}],
    }
    with fresh_database("sqlite", tmp_path) as database, redis_server(tmp_path / "r") as broker:
        ids = _enqueue(database, broker.url, monkeypatch, scenes=2, repetitions=2, raw=bad)
        worker = WorkerProcess(factory_env(database, broker.url, tmp_path), tmp_path / "w.log")
        try:
            wait_for(lambda: all_finished(database), 120, "both jobs to end")
        finally:
            worker.stop()
        engine = make_engine(database)
        with make_sessions(engine)() as session:
            failed = session.get(Job, ids[-1])
            done = session.get(Job, ids[0])
        engine.dispose()
        assert failed.status == "failed" and failed.attempts == 1
        assert "unknown object type 'piano'" in failed.error
        assert done.status == "done"


@pytest.mark.serial  # the gate reads the host's CPU load
def test_a_worker_pauses_while_the_host_is_busy_with_other_work_and_resumes_after(tmp_path):
    burn = "import time\nend = time.time() + 60\nwhile time.time() < end: pass\n"
    with fresh_database("sqlite", tmp_path) as database, redis_server(tmp_path / "r") as broker:
        env = factory_env(database, broker.url, tmp_path, MENTALSIM_LOAD_THRESHOLD="40")
        worker = WorkerProcess(env, tmp_path / "w.log")
        engine = make_engine(database)
        sessions = make_sessions(engine)

        def state():
            from mentalsim.factory.storage import Worker

            with sessions() as session:
                row = session.scalars(select(Worker)).first()
                return row.state if row else None

        burners = []
        try:
            wait_for(lambda: state() == "working", 60, "the worker to report working")
            burners = [subprocess.Popen([sys.executable, "-c", burn]) for _ in range(2)]
            wait_for(lambda: state() == "paused_load", 30, "the worker to pause for load")
            for b in burners:
                b.kill()
            wait_for(lambda: state() == "working", 30, "the worker to resume")
        finally:
            for b in burners:
                b.kill()
            worker.stop()
        # its history (issue 17): a row per change of state, none per heartbeat
        from mentalsim.factory.storage import Worker, WorkerState

        with sessions() as session:
            history = session.scalars(select(WorkerState).order_by(WorkerState.id)).all()
            stopped = session.scalars(select(Worker)).one()
        engine.dispose()
        states = [h.state for h in history]
        assert states[0] == "working" and states[-1] == "stopped" == stopped.state
        assert all(a != b for a, b in zip(states, states[1:], strict=False))  # changes only
        assert "working,paused_load,working" in ",".join(states)
        assert [h.at for h in history] == sorted(h.at for h in history)
        assert history[-1].at == stopped.heartbeat_at  # the stop is the last beat


def test_load_gate_pauses_and_resumes_with_hysteresis():
    gate = LoadGate(threshold=50)
    now = datetime(2026, 1, 1, 12, 0)
    assert gate.update(80, now) == "working"  # one busy sample is not enough
    assert gate.update(80, now) == "paused_load"
    assert gate.update(45, now) == "paused_load"  # below the threshold, not below it - 15
    assert gate.update(30, now) == "paused_load"
    assert gate.update(30, now) == "working"


def test_time_window_wraps_past_midnight():
    window = (clock(22, 0), clock(6, 0))
    assert in_window(clock(23, 30), window) and in_window(clock(5, 59), window)
    assert not in_window(clock(12, 0), window)
    gate = LoadGate(threshold=50, window=window)
    assert gate.update(0, datetime(2026, 1, 1, 12, 0)) == "outside_window"
    assert gate.update(0, datetime(2026, 1, 1, 23, 0)) == "working"


def test_scenes_of_a_campaign_keep_their_variants_and_splits(tmp_path):
    with fresh_database("sqlite", tmp_path) as database:
        engine = make_engine(database)
        sessions = make_sessions(engine)
        scene = load_scene(os.path.join(EXAMPLES, "supermarket_scene.json"))
        with sessions.begin() as session:
            campaign = get_or_create_campaign(
                session, CampaignSpec(name="c", scenario="supermarket", object_set=[])
            )
            enqueue_scenes(session, campaign, [[scene, scene]], splits=["test"])
            enqueue_scenes(session, campaign, [[scene]])
        with sessions() as session:
            scenes = session.scalars(select(Scene).order_by(Scene.index)).all()
            assert [(s.index, s.split, len(s.variants)) for s in scenes] == [
                (0, "test", 2),
                (1, "train", 1),
            ]
        engine.dispose()


def test_factory_benchmark_compares_the_factory_with_direct_planning():
    from mentalsim.app.benchmarks.factory import run_benchmark

    report = run_benchmark(jobs=2, repetitions=2, progress=False)
    assert report["jobs"] == 2
    assert report["plans_per_hour_1_worker"] > 0 and report["plans_per_hour_2_workers"] > 0
    assert report["overhead_1_worker"] > -0.5  # the factory cannot be much faster than direct


def test_the_external_factory_benchmark_names_a_database_it_cannot_use(tmp_path):
    env = dict(os.environ, DATABASE_URL=f"sqlite:///{tmp_path / 'empty.db'}",
               MENTALSIM_VAR=str(tmp_path / "var"))  # fmt: skip
    done = subprocess.run(
        [sys.executable, "-m", "mentalsim.app.cli.main", "bench", "factory", "--external"],
        env=env, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert done.returncode == 2 and "Traceback" not in done.stderr
    assert "the factory's database (sqlite:///" in done.stderr
    assert "cannot be used: no such table: workers" in done.stderr


def test_a_queued_job_whose_message_was_lost_is_sent_again_once_the_queue_is_empty(
    tmp_path, monkeypatch
):
    from datetime import timedelta

    from sqlalchemy import update

    from mentalsim.factory.jobs import dispatch
    from mentalsim.factory.storage import utcnow

    with fresh_database("sqlite", tmp_path) as database:
        engine = make_engine(database)
        sessions = make_sessions(engine)
        scene = load_scene(os.path.join(EXAMPLES, "logistics_scene.json"))
        with sessions.begin() as session:
            campaign = get_or_create_campaign(
                session, CampaignSpec(name="c", scenario="logistics", object_set=[])
            )
            lost, fresh, unsent = enqueue_scenes(session, campaign, [[scene]] * 3)
            session.execute(
                update(Job).where(Job.id == lost).values(sent_at=utcnow() - timedelta(hours=1))
            )
            session.execute(update(Job).where(Job.id == fresh).values(sent_at=utcnow()))
        sent = []

        def send(ids):
            sent.extend(ids)
            return ids

        assert dispatch(sessions, send, queue_empty=False, resend_after=60) == 1
        assert sent == [unsent]  # messages may still be waiting in a busy queue
        assert dispatch(sessions, send, queue_empty=True, resend_after=60) == 1
        assert sent == [unsent, lost]  # the queue is empty: the old message is gone
        engine.dispose()


def test_a_killed_worker_fails_the_healthcheck_and_shows_as_lost_in_status(broker, tmp_path):
    with fresh_database("sqlite", tmp_path) as database:
        env = factory_env(database, broker.url, tmp_path, MENTALSIM_STALE_AFTER="3")
        check = [sys.executable, "-m", "mentalsim.app.cli.main", "status", "--check-worker"]

        def healthcheck():
            return subprocess.run(check, env=env, capture_output=True, text=True)

        before = healthcheck()
        assert before.returncode == 1 and "no worker on" in before.stderr
        worker = WorkerProcess(env, tmp_path / "worker.log")
        try:
            wait_for(lambda: healthcheck().returncode == 0, 60, "the worker's first heartbeat")
        finally:
            worker.kill()  # SIGKILL: it cannot say goodbye, its heartbeat just stops
        time.sleep(3.5)
        after = healthcheck()
        assert after.returncode == 1
        assert "no heartbeat from a worker on" in after.stderr
        status = subprocess.run([*check[:-1], "--json"], env=env, capture_output=True, text=True)
        assert [w["state"] for w in json.loads(status.stdout)["workers"]] == ["lost"]


TABLE = {  # a user scenario: a table, the default camera
    "name": "table",
    "workspace_lo": [0.5, -0.4, 0.7],
    "workspace_hi": [1.1, 0.4, 1.3],
    "gripper_start": [0.2, 0.0, 1.0],
    "statics": [{"centre": [0.8, 0.0, 0.675], "half_extents": [0.3, 0.4, 0.025]}],
    "object_set": ["can", "salt_box"],
}


def test_a_campaign_on_a_user_json_scenario_completes_through_a_worker_without_its_file(
    broker, tmp_path, monkeypatch
):
    """The scenario travels by value with the campaign and its scenes: the worker, here or on
    another machine, never reads the file (deleted before the worker starts)."""
    path = tmp_path / "user" / "table.json"
    path.parent.mkdir()
    path.write_text(json.dumps(TABLE))
    scenario = load_scenario(str(path))
    var = tmp_path / "var"  # the worker's MENTALSIM_VAR: its visibility cache is var/visibility
    types = [BUILTIN_TYPES[name] for name in TABLE["object_set"]]
    load_calibration(scenario, types, cache_dir=var / "visibility", placements=12)  # quick
    scenes = generate_scenes(scenario, 2, seed=0, variants=1)
    path.unlink()
    monkeypatch.setenv("REDIS_URL", broker.url)
    with fresh_database("sqlite", tmp_path) as database:
        engine = make_engine(database)
        sessions = make_sessions(engine)
        spec = CampaignSpec(name="table", scenario=scenario, object_set=[], repetitions=2)
        with sessions.begin() as session:
            campaign = get_or_create_campaign(session, spec)
            ids = enqueue_scenes(session, campaign, scenes)
        assert campaign.scenario == "table" and campaign.params["scenario"]["name"] == "table"
        send_queued(sessions, sender(load_settings()), ids)
        worker = WorkerProcess(factory_env(database, broker.url, var), tmp_path / "w.log")
        try:
            wait_for(lambda: all_finished(database), 240, "the table campaign's jobs to finish")
        finally:
            worker.stop()
        assert {s for s, _, _ in job_states(database).values()} == {"done"}
        with sessions() as session:
            stored = session.scalars(select(Variant.scene_json)).all()
            assert session.scalar(select(func.count()).select_from(Sample)) == 2 * len(ids)
        engine.dispose()
    assert all(s["scenario"]["name"] == "table" for s in stored)  # by value, not by name


def test_the_trainer_regenerates_a_user_scenario_from_the_value_stored_with_its_campaign(
    tmp_path,
):
    path = tmp_path / "table.json"
    path.write_text(json.dumps(TABLE))
    scenario = load_scenario(str(path))
    with fresh_database("sqlite", tmp_path) as database:
        engine = make_engine(database)
        with make_sessions(engine).begin() as session:
            spec = CampaignSpec(name="t", scenario=str(path), object_set=["can", "salt_box"])
            campaign = get_or_create_campaign(session, spec)
        path.unlink()  # the trainer's machine has no such file
        assert campaign_scenario(campaign) == scenario
        engine.dispose()
