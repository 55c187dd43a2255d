"""Reliability findings (issue 14, ``review-reliability.md``): each test reproduces a fault
the factory must survive, on the real databases."""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest
from sqlalchemy import func, select, update
from sqlalchemy.exc import OperationalError

from factory_support import fresh_database
from mentalsim import campaigns
from mentalsim.campaigns import CampaignExistsError, create_campaign
from mentalsim.factory import (
    CampaignSpec,
    enqueue_scenes,
    execute_job,
    get_or_create_campaign,
    plan_variant,
    reap_stale_jobs,
)
from mentalsim.generation import generate_scenes
from mentalsim.scenarios import load_scenario
from mentalsim.scene import load_scene
from mentalsim.storage import Campaign, Job, Scene, make_engine, make_sessions, utcnow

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


def test_a_long_read_on_sqlite_does_not_hold_up_a_writer(sessions, one_job):
    """R3: every SQLite transaction used to begin IMMEDIATE, so a dashboard's or trainer's
    read held the write lock and a worker's heartbeat waited behind it."""
    with sessions() as reader:
        reader.scalars(select(Job)).all()  # the read transaction stays open
        started = time.perf_counter()
        with sessions.begin() as writer:
            writer.execute(update(Job).where(Job.id == one_job).values(heartbeat_at=utcnow()))
        assert time.perf_counter() - started < 2.0
