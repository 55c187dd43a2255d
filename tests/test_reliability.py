"""Reliability findings (issue 14, ``review-reliability.md``): each test reproduces a fault
the factory must survive, on the real databases."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace
from functools import partial
from pathlib import Path

import pytest
import redis
from celery.exceptions import SoftTimeLimitExceeded
from sqlalchemy import func, insert, literal, select, update
from sqlalchemy.exc import OperationalError

from factory_support import (
    WorkerProcess,
    factory_env,
    fresh_database,
    job_states,
    redis_server,
    wait_for,
)
from mentalsim.factory import campaigns, jobs
from mentalsim.factory.campaigns import CampaignExistsError, create_campaign
from mentalsim.factory.jobs import (
    CampaignSpec,
    dispatch,
    enqueue_scenes,
    execute_job,
    get_or_create_campaign,
    mark_sent,
    plan_variant,
    reap_stale_jobs,
    send_and_mark,
    send_queued,
)
from mentalsim.factory.queue import QUEUE, BrokerUnavailable, producer, send_jobs
from mentalsim.factory.settings import load_settings
from mentalsim.factory.storage import (
    Campaign,
    Job,
    Scene,
    Variant,
    database_now,
    make_engine,
    make_sessions,
    utcnow,
)
from mentalsim.generation import generate_scenes
from mentalsim.scenarios import load_scenario
from mentalsim.scene import load_scene

pytestmark = pytest.mark.integration  # Redis, databases and worker processes

EXAMPLES = Path(__file__).parent.parent / "examples"

SPEC = CampaignSpec(
    name="twice", scenario="logistics", object_set=[], variants=1, repetitions=1,
    initial=3, batch=1, max_scenes=4,
)  # fmt: skip


@pytest.mark.parametrize("kind", ["sqlite", "postgresql"])
def test_two_concurrent_creates_of_one_campaign_store_one_initial_batch(
    kind, tmp_path, monkeypatch
):
    """R1: both requests generate their scenes at once; one stores batch 0, the other is told
    the name is taken (409 in the API), never a second batch 0."""
    groups = generate_scenes(load_scenario("logistics"), 3, seed=0, variants=1)
    object_set = sorted(o.type.name for o in groups[0][0].objects)
    both_generated = threading.Barrier(2, timeout=30)

    def generate(*args, **kwargs):
        both_generated.wait()  # each has passed the first name check
        return groups, object_set

    monkeypatch.setattr(campaigns, "_generate", generate)
    with fresh_database(kind, tmp_path) as url:
        engine = make_engine(url)
        sessions = make_sessions(engine)

        def create():
            try:
                return create_campaign(sessions, SPEC, send=None).name
            except CampaignExistsError as error:
                return str(error)

        with ThreadPoolExecutor(2) as pool:
            answers = sorted(pool.map(lambda _: create(), range(2)))
        assert answers == ["campaign 'twice' exists already", "twice"]
        with sessions() as session:
            assert session.scalar(select(func.count()).select_from(Campaign)) == 1
            assert session.scalar(select(func.count()).select_from(Scene)) == 3
            assert session.scalar(select(func.count()).select_from(Job)) == 3
        engine.dispose()


@pytest.fixture
def one_job(sessions):
    """A queued job of the example logistics scene, planned once."""
    scene = load_scene(str(EXAMPLES / "logistics_scene.json"))
    spec = CampaignSpec(name="one", scenario="logistics", object_set=[], repetitions=1)
    with sessions.begin() as session:
        (job_id,) = enqueue_scenes(session, get_or_create_campaign(session, spec), [[scene]])
    return job_id


class _HeartbeatFails:
    """The sessions, except that the first write of a heartbeat thread raises "database is
    locked", as a busy SQLite or a PostgreSQL failover does."""

    def __init__(self, sessions):
        self.sessions, self.failures = sessions, 0

    def __call__(self, *args, **kwargs):
        return self.sessions(*args, **kwargs)

    def begin(self):
        if threading.current_thread().name.startswith("heartbeat") and not self.failures:
            self.failures += 1
            raise OperationalError("UPDATE jobs", {}, Exception("database is locked"))
        return self.sessions.begin()


def test_a_heartbeat_that_meets_a_database_error_beats_on_and_the_job_is_not_reaped(
    sessions, one_job
):
    """R3: one failed heartbeat write used to end the heartbeat thread; the reaper then took
    the live job away and a second worker ran it in parallel."""
    flaky, reaped = _HeartbeatFails(sessions), []

    def slow_plan(*args):
        for _ in range(12):  # 3 s: three times the staleness limit, the reaper looking
            time.sleep(0.25)
            reaped.extend(reap_stale_jobs(sessions, stale_after=1.0))
        return plan_variant(*args)

    status = execute_job(flaky, one_job, worker="w", max_attempts=3, heartbeat=0.2,
                         stale_after=1.0, work=slow_plan)  # fmt: skip
    assert flaky.failures == 1 and reaped == []
    with sessions() as session:
        job = session.get(Job, one_job)
        assert (status, job.status, job.attempts) == ("done", "done", 1)


def test_a_job_claimed_while_the_database_is_locked_runs_once_the_lock_is_gone(sessions, one_job):
    """A claim that met "database is locked" used to leave the job queued, unclaimed, until
    its message was resent minutes later (seen in CI: a 300 s timeout)."""
    import sqlite3

    from sqlalchemy import event

    engine = sessions.kw["bind"]
    engine.dispose()  # new connections wait only 0.1 s for a lock: the claim fails at once
    event.listen(engine, "connect", lambda c, _: c.execute("PRAGMA busy_timeout=100"))
    locker = sqlite3.connect(engine.url.database, isolation_level=None, check_same_thread=False)
    locker.execute("BEGIN EXCLUSIVE")  # another process holding the write lock for 2 s
    threading.Timer(2.0, locker.rollback).start()
    start = time.monotonic()
    status = execute_job(sessions, one_job, worker="w", max_attempts=3, heartbeat=60,
                         stale_after=120)  # fmt: skip
    locker.close()
    assert status == "done" and 2.0 <= time.monotonic() - start < 60
    with sessions() as session:
        job = session.get(Job, one_job)
        assert (job.status, job.attempts) == ("done", 1)


@pytest.mark.parametrize("kind", ["sqlite", "postgresql"])
def test_a_worker_whose_clock_is_five_minutes_behind_keeps_its_job_alive(
    kind, tmp_path, monkeypatch
):
    """R5: heartbeats carried the worker's own clock and the reaper compared them with its
    own, so a worker 300 s behind had every job reaped while it ran it. Now both read the
    database's clock: the host clocks of this test disagree by five minutes and nothing is
    reaped, while a job whose heartbeats stop is still reaped."""
    from datetime import timedelta

    from mentalsim.factory import storage

    host = storage.utcnow

    def clock():  # the worker's threads run 300 s behind the reaper's host
        behind = threading.current_thread().name != "reaper"
        return host() - timedelta(seconds=300 if behind else 0)

    monkeypatch.setattr(storage, "utcnow", clock)
    monkeypatch.setattr(jobs, "utcnow", clock, raising=False)  # where it was imported
    reaped, planning = [], threading.Event()

    def reaper():
        while not planning.wait(0.25):
            reaped.extend(reap_stale_jobs(sessions, stale_after=1.0))

    def slow_plan(*args):
        time.sleep(2.0)  # twice the staleness limit, the reaper looking
        return plan_variant(*args)

    with fresh_database(kind, tmp_path) as url:
        engine = make_engine(url)
        sessions = make_sessions(engine)
        scene = load_scene(str(EXAMPLES / "logistics_scene.json"))
        spec = CampaignSpec(name="skew", scenario="logistics", object_set=[], repetitions=1)
        with sessions.begin() as session:
            campaign = get_or_create_campaign(session, spec)
            first, second = enqueue_scenes(session, campaign, [[scene], [scene]])
        watcher = threading.Thread(target=reaper, name="reaper")
        watcher.start()
        try:
            status = execute_job(sessions, first, worker="behind", max_attempts=3,
                                 heartbeat=0.2, stale_after=1.0, work=slow_plan)  # fmt: skip
        finally:
            planning.set()
            watcher.join()
        assert (status, reaped) == ("done", [])
        with sessions.begin() as session:  # a worker that took the second job, then died
            session.execute(update(Job).where(Job.id == second).values(
                status="running", worker="dead", attempts=1, heartbeat_at=storage.db_utcnow()
            ))  # fmt: skip
        time.sleep(1.2)
        assert reap_stale_jobs(sessions, stale_after=1.0) == [second]
        engine.dispose()


@pytest.mark.parametrize("kind", ["sqlite", "postgresql"])
def test_two_concurrent_enqueues_into_one_campaign_store_four_different_scenes(
    kind, tmp_path, monkeypatch
):
    """R13: both runs generated their scenes for the same next index and stored them at a
    re-read one: the same two scenes twice. The second now generates again for its index."""
    from factory_support import free_port
    from mentalsim import generation
    from mentalsim.app.cli.factory import enqueue_campaign

    real, lock, calls = generation.generate_scenes, threading.Lock(), []
    both_generated = threading.Barrier(2, timeout=30)

    def generate(*args, **kwargs):
        groups = real(*args, **kwargs)
        with lock:
            calls.append(kwargs["first"])
            first_round = len(calls) <= 2
        if first_round:
            both_generated.wait()  # each has its scenes for the same index before storing
        return groups

    monkeypatch.setattr(generation, "generate_scenes", generate)
    with fresh_database(kind, tmp_path) as url:  # migrated: Alembic is not for two threads
        monkeypatch.setattr("mentalsim.factory.storage.migrate", lambda url: None)
        monkeypatch.setenv("DATABASE_URL", url)
        monkeypatch.setenv("REDIS_URL", f"redis://127.0.0.1:{free_port()}/0")  # nobody there
        with ThreadPoolExecutor(2) as pool:
            spec = CampaignSpec(name="c", scenario="logistics", object_set=[], variants=1,
                                repetitions=1)  # fmt: skip
            stored = list(pool.map(lambda _: enqueue_campaign(spec, scenes=2), range(2)))
        engine = make_engine(url)
        with make_sessions(engine)() as session:
            rows = session.execute(select(Scene.index, Variant.scene_json).join(Variant)).all()
        engine.dispose()
    assert sorted(calls) == [0, 0, 2] and [len(s) for s in stored] == [2, 2]
    assert sorted(index for index, _ in rows) == [0, 1, 2, 3]
    assert len({repr(scene) for _, scene in rows}) == 4  # four different scenes


def test_a_reaper_round_longer_than_a_heartbeat_keeps_the_others_out(tmp_path):
    """R11: the reaper lock lived int(heartbeat) + 1 s and was never renewed, so a round slowed
    by a backlog or a busy database let a second worker reap and dispatch beside it."""
    from mentalsim.factory.queue import lease

    with redis_server(tmp_path) as server:
        client = redis.Redis.from_url(server.url)
        with lease(client, "reaper", "w1", hold=4.0, rest=0.5) as first:
            time.sleep(1.5)  # longer than the old lock's 1 s at a heartbeat of 0.5 s
            with lease(client, "reaper", "w2", hold=4.0, rest=0.5) as second:
                assert first and not second
        assert 0 < client.pttl("reaper") <= 500  # one heartbeat's rest after the round
        time.sleep(0.6)
        with lease(client, "reaper", "w2", hold=0.3, rest=0.5) as later:
            assert later
            time.sleep(0.4)  # w2's round outlives even its lease, and w3 takes it
            client.set("reaper", "w3", px=4000)
        assert client.get("reaper") == b"w3" and client.pttl("reaper") > 3000  # left alone
        client.close()


def test_services_starting_together_on_a_new_postgresql_database_migrate_it_once():
    """E1: every service migrates at start; on a new database they raced, each creating the
    tables: one of four failed with a duplicate key of alembic_version."""
    import uuid

    import psycopg

    from factory_support import postgres_admin, postgres_url
    from mentalsim.factory.storage import Model

    name = f"mentalsim_test_{uuid.uuid4().hex[:10]}"
    with psycopg.connect(postgres_admin(), autocommit=True) as admin:
        admin.execute(f'CREATE DATABASE "{name}"')
    url = postgres_url(name).replace("postgresql://", "postgresql+psycopg://", 1)
    code = f"from mentalsim.factory.storage import migrate; migrate({url!r})"
    try:
        services = [subprocess.Popen([sys.executable, "-c", code], stderr=subprocess.PIPE)
                    for _ in range(4)]  # fmt: skip
        errors = [p.communicate(timeout=120)[1].decode() for p in services]
        assert [p.returncode for p in services] == [0] * 4, errors
        engine = make_engine(url)
        with make_sessions(engine)() as session:
            champions = list(session.scalars(select(Model.object_set)))
        engine.dispose()
        assert sorted(champions) == sorted(set(champions)) and len(champions) == 2
    finally:
        with psycopg.connect(postgres_admin(), autocommit=True) as admin:
            admin.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


def test_a_long_read_on_sqlite_does_not_hold_up_a_writer(sessions, one_job):
    """R3: every SQLite transaction used to begin IMMEDIATE, so a dashboard's or trainer's
    read held the write lock and a worker's heartbeat waited behind it."""
    with sessions() as reader:
        reader.scalars(select(Job)).all()  # the read transaction stays open
        started = time.perf_counter()
        with sessions.begin() as writer:
            writer.execute(update(Job).where(Job.id == one_job).values(heartbeat_at=utcnow()))
        assert time.perf_counter() - started < 2.0


def test_a_backlog_beyond_postgresqls_parameter_limit_is_sent_once_in_ticks(tmp_path):
    """R2: 70,000 unsent jobs used to be marked sent in one statement of 70,001 parameters,
    which PostgreSQL refuses, so every tick resent the whole backlog."""
    backlog = 70_000
    with fresh_database("postgresql", tmp_path) as url:
        engine = make_engine(url)
        sessions = make_sessions(engine)
        with sessions.begin() as session:
            campaign = get_or_create_campaign(session, replace(SPEC, name="backlog"))
            scene = Scene(campaign_id=campaign.id, index=0, split="train", batch=0)
            session.add(scene)
            session.flush()
            session.execute(insert(Variant), [
                {"scene_id": scene.id, "variant": v, "scene_json": {}} for v in range(backlog)
            ])  # fmt: skip
            session.execute(
                insert(Job).from_select(
                    ["variant_id", "campaign_id", "status"],
                    select(Variant.id, campaign.id, literal("queued")),
                )
            )
        sends: list[int] = []
        ticks = [dispatch(sessions, lambda ids: sends.extend(ids) or ids) for _ in range(8)]
        assert ticks == [10_000] * 7 + [0]
        assert len(sends) == backlog == len(set(sends))
        engine.dispose()


def test_a_job_whose_attempt_failed_before_its_send_was_recorded_is_sent_again(sessions, one_job):
    """R8: the message was taken and the attempt failed (requeued, no message) before the
    sender recorded the send; recording it then hid the job from the dispatcher for good."""
    with sessions() as session:  # the sender takes the database's time and sends (as
        before = database_now(session)  # dispatch does); a worker takes the message

    def transient_failure(*args):
        raise RuntimeError("connection reset")

    assert execute_job(sessions, one_job, worker="w", max_attempts=3, heartbeat=60,
                       stale_after=120, work=transient_failure) == "retry"  # fmt: skip
    mark_sent(sessions, [one_job], before)  # the sender, late
    assert dispatch(sessions, lambda ids: ids) == 1


def test_a_broker_that_refuses_writes_leaves_the_jobs_queued_to_send_later(
    sessions, one_job, tmp_path, monkeypatch
):
    """E3: Redis out of memory (or read-only, or its disk full) used to escape as a raw error,
    a 500 after the jobs were stored."""
    with redis_server(tmp_path / "redis") as server:
        broker = redis.Redis.from_url(server.url)
        broker.config_set("maxmemory-policy", "noeviction")
        broker.config_set("maxmemory", "1")  # every write is refused: OOM
        monkeypatch.setenv("REDIS_URL", server.url)
        app = producer(load_settings())
        assert send_queued(sessions, partial(send_jobs, app), [one_job]) is False
        broker.config_set("maxmemory", "0")
        assert dispatch(sessions, partial(send_jobs, app)) == 1  # a worker's tick, later


class _FillsUp:
    """A producer whose Redis refuses every write (out of memory) from its ``after``-th
    message on."""

    def __init__(self, app, broker: redis.Redis, after: int):
        self.app, self.conf, self.broker, self.after, self.count = app, app.conf, broker, after, 0

    def send_task(self, *args, **kwargs):
        if self.count == self.after:
            self.broker.config_set("maxmemory", "1")
        self.count += 1
        return self.app.send_task(*args, **kwargs)


def test_jobs_handed_to_the_broker_are_marked_sent_and_the_rest_stay_queued_when_it_fails_midway(
    sessions, tmp_path, monkeypatch
):
    """``send_and_mark``: chunks of two, the broker full after three messages (mid-chunk). The
    three it took are marked sent, the fourth and fifth stay queued without a message, and the
    next dispatch (a worker's reaper tick) sends those two once the broker takes writes again."""
    scene = load_scene(str(EXAMPLES / "logistics_scene.json"))
    spec = CampaignSpec(name="five", scenario="logistics", object_set=[], repetitions=1)
    with sessions.begin() as session:
        ids = enqueue_scenes(session, get_or_create_campaign(session, spec), [[scene]] * 5)
    monkeypatch.setattr(jobs, "SEND_CHUNK", 2)
    with redis_server(tmp_path / "redis") as server:
        broker = redis.Redis.from_url(server.url)
        broker.config_set("maxmemory-policy", "noeviction")
        monkeypatch.setenv("REDIS_URL", server.url)
        app = producer(load_settings())
        with pytest.raises(BrokerUnavailable):
            send_and_mark(sessions, partial(send_jobs, _FillsUp(app, broker, after=3)), ids)
        with sessions() as session:
            query = select(Job.status, Job.sent_at).where(Job.id.in_(ids)).order_by(Job.id)
            rows = session.execute(query).all()
        assert [status for status, _ in rows] == ["queued"] * 5
        assert [sent is not None for _, sent in rows] == [True, True, True, False, False]
        assert broker.llen(QUEUE) == 3
        broker.config_set("maxmemory", "0")
        assert dispatch(sessions, partial(send_jobs, app)) == 2
        assert broker.llen(QUEUE) == 5


def test_a_worker_shut_down_mid_job_requeues_it_without_counting_the_attempt(tmp_path):
    """R4: Ctrl-C of ``mentalsim up`` (SIGTERM to the worker) used to leave the job running
    until the reaper took it, an attempt spent; three such stops failed it for good."""
    with fresh_database("sqlite", tmp_path) as url, redis_server(tmp_path / "redis") as broker:
        engine = make_engine(url)
        sessions = make_sessions(engine)
        scene = load_scene(str(EXAMPLES / "logistics_scene.json"))
        spec = CampaignSpec(name="long", scenario="logistics", object_set=[], repetitions=500)
        with sessions.begin() as session:
            (job_id,) = enqueue_scenes(session, get_or_create_campaign(session, spec), [[scene]])
        worker = WorkerProcess(factory_env(url, broker.url, tmp_path), tmp_path / "w.log")
        try:
            wait_for(lambda: job_states(url)[job_id][0] == "running", 120, "the job to start")
            os.kill(worker.pid, signal.SIGTERM)  # what Ctrl-C of mentalsim up sends
            wait_for(lambda: job_states(url)[job_id][0] == "queued", 30, "the job requeued")
        finally:
            worker.kill()
        with sessions() as session:
            job = session.get(Job, job_id)
            assert (job.attempts, job.error) == (0, "requeued: its worker was shut down")
        engine.dispose()


def test_failed_jobs_are_requeued_with_fresh_attempts_by_one_command(
    sessions, one_job, tmp_path, monkeypatch, capsys
):
    """R4: ``mentalsim jobs requeue --failed`` after an outage failed jobs at the cap."""
    from mentalsim.app.cli.main import main

    with sessions.begin() as session:
        job = session.get(Job, one_job)
        job.status, job.attempts, job.error = "failed", 3, "gave up after 3 attempts"
    monkeypatch.setenv("DATABASE_URL", str(sessions.kw["bind"].url))
    assert main(["jobs", "requeue", "--failed", "--campaign", "one"]) == 0
    assert "requeued 1 failed job(s) of campaign one" in capsys.readouterr().out
    with sessions() as session:
        job = session.get(Job, one_job)
        assert (job.status, job.attempts, job.sent_at) == ("queued", 0, None)
        assert job.error == "requeued by the operator; was: gave up after 3 attempts"
    assert main(["jobs", "requeue", "--failed", "--campaign", "nothing"]) == 2
    assert "no campaign 'nothing'" in capsys.readouterr().err


def test_a_job_over_its_soft_time_limit_fails_at_once_saying_so(sessions, one_job):
    """R4: the soft limit used to count as a transient error: three full runs before failing."""

    def too_long(*args):
        raise SoftTimeLimitExceeded()

    assert execute_job(sessions, one_job, worker="w", max_attempts=3, heartbeat=60,
                       stale_after=120, work=too_long) == "failed"  # fmt: skip
    with sessions() as session:
        job = session.get(Job, one_job)
        assert job.attempts == 1 and job.error.startswith("soft time limit exceeded")


def test_a_store_that_fails_is_retried_and_then_requeued_uncharged(sessions, one_job, monkeypatch):
    """R4: a database error while storing used to escape, leaving the job to be reaped with its
    attempt spent."""
    monkeypatch.setattr(jobs, "STORE_RETRIES", (0.01, 0.01))
    calls = []

    def store_fails(*args):
        calls.append(1)
        raise OperationalError("INSERT INTO samples", {}, Exception("disk full"))

    monkeypatch.setattr(jobs, "_store", store_fails)
    assert execute_job(sessions, one_job, worker="w", max_attempts=3, heartbeat=60,
                       stale_after=120, work=plan_variant) == "retry"  # fmt: skip
    assert len(calls) == 3
    with sessions() as session:
        job = session.get(Job, one_job)
        assert (job.status, job.attempts) == ("queued", 0)
        assert job.error == "requeued: store failed (OperationalError)"


def test_a_store_retried_through_an_outage_longer_than_staleness_keeps_its_job(
    sessions, one_job, monkeypatch
):
    """The soak found it: the heartbeat stopped when planning ended, so a store retried for
    longer than MENTALSIM_STALE_AFTER (a PostgreSQL restart) had the job reaped and its attempt
    spent. The heartbeat now beats until the samples are stored."""
    monkeypatch.setattr(jobs, "STORE_RETRIES", (0.5, 0.5, 0.5))
    real, calls, reaped = jobs._store, [], []

    def store_after_an_outage(*args):
        calls.append(1)
        reaped.extend(reap_stale_jobs(sessions, stale_after=0.8))  # the reaper, meanwhile
        if len(calls) < 4:  # 1.5 s of outage: longer than the staleness limit
            raise OperationalError("INSERT INTO samples", {}, Exception("connection is bad"))
        return real(*args)

    monkeypatch.setattr(jobs, "_store", store_after_an_outage)
    assert execute_job(sessions, one_job, worker="w", max_attempts=3, heartbeat=0.2,
                       stale_after=0.8, work=plan_variant) == "done"  # fmt: skip
    assert reaped == [] and len(calls) == 4
    with sessions() as session:
        job = session.get(Job, one_job)
        assert (job.status, job.attempts) == ("done", 1)


def test_a_reaped_workers_late_writes_leave_the_new_attempts_claim_alone(sessions, one_job):
    """R6: a worker presumed lost (reaped) that is still alive used to write over the job that
    a second worker had taken: requeue it under it, or flip its state."""
    release_a, release_b = threading.Event(), threading.Event()

    def zombie(*args):  # worker A: stalls past the reaper, then fails transiently
        release_a.wait(30)
        raise RuntimeError("connection reset")

    def successor(*args):
        release_b.wait(30)
        return plan_variant(*args)

    def run(worker, work):
        return execute_job(sessions, one_job, worker=worker, max_attempts=3, heartbeat=60,
                           stale_after=120, work=work)  # fmt: skip

    def state():
        with sessions() as session:
            job = session.get(Job, one_job)
            return job.status, job.worker, job.attempts

    with ThreadPoolExecutor(2) as pool:
        a = pool.submit(run, "A", zombie)
        wait_for(lambda: state() == ("running", "A", 1), 10, "A to start")
        assert reap_stale_jobs(sessions, stale_after=0) == [one_job]  # A looks lost
        b = pool.submit(run, "B", successor)
        wait_for(lambda: state() == ("running", "B", 2), 10, "B to take the job over")
        release_a.set()
        assert a.result() == "superseded" and state() == ("running", "B", 2)
        release_b.set()
        assert b.result() == "done" and state() == ("done", "B", 2)


def test_no_password_of_a_database_or_broker_url_is_printed(tmp_path):
    """S5: the factory printed its URLs as given, passwords and all."""
    from mentalsim.factory.settings import redacted

    assert redacted("redis://:hunter2-pw@redis:6379/0") == "redis://:***@redis:6379/0"
    assert redacted("postgresql://me:hunter2-pw@db/mentalsim") == "postgresql://me:***@db/mentalsim"
    assert redacted("sqlite:///var/mentalsim.db") == "sqlite:///var/mentalsim.db"
    with fresh_database("postgresql", tmp_path) as url:
        with_password = url.replace("postgres@", "postgres:hunter2-pw@", 1)  # trust auth
        done = subprocess.run(
            [sys.executable, "-m", "mentalsim.app.cli.main", "migrate"], capture_output=True,
            text=True, env=os.environ | {"DATABASE_URL": with_password}, timeout=120,
        )  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert "postgres:***@" in done.stdout and "hunter2-pw" not in done.stdout + done.stderr
