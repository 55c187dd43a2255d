"""The job lifecycle as a state machine (issue 14): deliveries that finish, crash, fail
transiently or stall past the reaper, the reaper, the dispatcher and a broker that loses its
messages, in every order hypothesis finds, on a real SQLite database. After every step nothing
is stored twice and every job is in a state the factory can finish; at the end the factory
finishes every job."""

from __future__ import annotations

import functools
import sqlite3
import tempfile
import threading
from pathlib import Path

from hypothesis import settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, invariant, precondition, rule
from sqlalchemy import func, select

from mentalsim.factory.jobs import (
    CampaignSpec,
    dispatch,
    execute_job,
    get_or_create_campaign,
    reap_stale_jobs,
)
from mentalsim.factory.storage import (
    Job,
    Sample,
    Scene,
    Variant,
    make_engine,
    make_sessions,
    migrate,
)

JOBS, REPETITIONS, MAX_ATTEMPTS = 3, 2, 3


class _Killed(BaseException):
    """The worker process dies mid-job: nothing after the claim is written."""


def _samples():
    return [
        {"repetition": r, "sequence": ["a", "b"], "cost": 2.0, "node_costs": [1.0],
         "second_cost": None, "second_node_costs": [], "pruned": {}, "total_nodes": 2,
         "simulated_nodes": 2, "significant_nodes": 0, "relaxed": False, "seconds": 0.0}
        for r in range(REPETITIONS)
    ]  # fmt: skip


@functools.cache
def _initial_database() -> tuple[tempfile.TemporaryDirectory, Path]:
    """A migrated database holding one campaign's JOBS queued jobs, none sent, made once per
    process: every example starts from a copy of it (migrating was most of an example's
    cost). The directory is removed when the process exits."""
    directory = tempfile.TemporaryDirectory(prefix="mentalsim-lifecycle-initial-")
    url = f"sqlite:///{Path(directory.name) / 'jobs.db'}"
    migrate(url, shipped_champions=False)
    engine = make_engine(url)
    spec = CampaignSpec(name="c", scenario="logistics", object_set=[], repetitions=REPETITIONS)
    with make_sessions(engine).begin() as session:
        campaign = get_or_create_campaign(session, spec)
        scene = Scene(campaign_id=campaign.id, index=0, split="train", batch=0)
        session.add(scene)
        session.flush()
        for v in range(JOBS):
            variant = Variant(scene_id=scene.id, variant=v, scene_json={})
            session.add(variant)
            session.flush()
            session.add(Job(variant_id=variant.id, campaign_id=campaign.id))
    engine.dispose()
    return directory, Path(directory.name) / "jobs.db"


def _copy_database(source: Path, target: Path) -> None:
    """SQLite's online backup: a consistent copy, whatever of it is still in the WAL."""
    source_connection, target_connection = sqlite3.connect(source), sqlite3.connect(target)
    try:
        source_connection.backup(target_connection)
    finally:
        source_connection.close()
        target_connection.close()


class JobLifecycle(RuleBasedStateMachine):
    def __init__(self):
        super().__init__()
        self.directory = tempfile.TemporaryDirectory(prefix="mentalsim-lifecycle-")
        path = Path(self.directory.name) / "jobs.db"
        _copy_database(_initial_database()[1], path)
        self.engine = make_engine(f"sqlite:///{path}")
        self.sessions = make_sessions(self.engine)
        self.queue: list[int] = []  # the broker: messages of job ids, at least once
        self.stalled: list[tuple[threading.Event, threading.Thread]] = []
        self.workers = 0

    def _run(self, job_id: int, work) -> str:
        self.workers += 1
        return execute_job(self.sessions, job_id, worker=f"w{self.workers}",
                           max_attempts=MAX_ATTEMPTS, heartbeat=3600, stale_after=3600,
                           work=work)  # fmt: skip

    @rule()
    def send_unsent(self):
        """A worker's reaper tick: send what has no message, and, the queue being empty,
        what was sent long ago and is still queued."""
        dispatch(self.sessions, lambda ids: self.queue.extend(ids) or ids,
                 queue_empty=not self.queue, resend_after=0)  # fmt: skip

    @rule()
    def lose_the_broker(self):
        self.queue.clear()

    @rule()
    def reap(self):
        reap_stale_jobs(self.sessions, stale_after=0)  # every running job looks lost

    @precondition(lambda self: self.queue)
    @rule(outcome=st.sampled_from(["done", "crash", "transient", "stall"]), data=st.data())
    def deliver(self, outcome, data):
        job_id = self.queue.pop(data.draw(st.integers(0, len(self.queue) - 1)))
        if outcome == "done":
            self._run(job_id, lambda *a: (_samples(), None))
        elif outcome == "crash":
            try:
                self._run(job_id, lambda *a: (_ for _ in ()).throw(_Killed()))
            except _Killed:
                self.queue.append(job_id)  # unacknowledged: the broker redelivers it
        elif outcome == "transient":
            self._run(job_id, lambda *a: (_ for _ in ()).throw(RuntimeError("reset")))
        else:  # the worker stalls (SIGSTOP, a long GC) and finishes whenever it is resumed
            go, started = threading.Event(), threading.Event()

            def stalled(*args):
                started.set()
                go.wait(60)
                return _samples(), None

            def run():
                try:
                    self._run(job_id, stalled)
                finally:  # a job it cannot claim (done, failed, busy) returns without working
                    started.set()

            thread = threading.Thread(target=run)
            thread.start()
            started.wait(10)  # it works, or it has returned: not 10 s for a finished job
            self.stalled.append((go, thread))

    @precondition(lambda self: self.stalled)
    @rule(data=st.data())
    def resume(self, data):
        go, thread = self.stalled.pop(data.draw(st.integers(0, len(self.stalled) - 1)))
        go.set()
        thread.join(30)

    @invariant()
    def nothing_is_stored_twice_and_done_jobs_are_complete(self):
        with self.sessions() as session:
            rows = session.execute(select(Sample.variant_id, Sample.repetition)).all()
            assert len(rows) == len(set(rows))
            for job in session.scalars(select(Job)):
                assert job.status in ("queued", "running", "done", "failed")
                assert 0 <= job.attempts <= MAX_ATTEMPTS
                stored = session.scalar(
                    select(func.count()).where(Sample.variant_id == job.variant_id)
                )
                if job.status == "done":
                    assert stored == REPETITIONS

    def teardown(self):
        for go, thread in self.stalled:
            go.set()
            thread.join(30)
        for _ in range(4 * JOBS * MAX_ATTEMPTS):  # the factory, undisturbed, finishes
            self.reap()
            self.send_unsent()
            while self.queue:
                self._run(self.queue.pop(0), lambda *a: (_samples(), None))
            with self.sessions() as session:
                states = session.scalars(select(Job.status)).all()
            if set(states) <= {"done", "failed"}:
                break  # finished: the reaper, the dispatcher and a delivery leave such jobs be
        self.engine.dispose()
        self.directory.cleanup()
        assert set(states) <= {"done", "failed"}, states


JobLifecycle.TestCase.settings = settings(max_examples=30, stateful_step_count=25, deadline=None)
test_every_interleaving_of_deliveries_faults_reaper_and_dispatcher_keeps_the_jobs_sound = (
    JobLifecycle.TestCase
)
