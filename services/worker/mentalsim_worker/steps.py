"""A consumer bootstep in the worker's main process: heartbeat, load-free times, reaper.

Every ``MENTALSIM_HEARTBEAT`` seconds it samples the host CPU and its own, takes off what the
other live workers of its host reported as theirs (:func:`mentalsim.factory.jobs.sibling_cpu`;
issue 15), lets the :class:`LoadGate` decide whether the worker may take new work (cancelling
or re-adding the queue consumer), stores the worker's state, host and own CPU with its
heartbeat (:func:`mentalsim.factory.jobs.record_worker`: a changed state also goes into the
workers' history), touches ``MENTALSIM_ALIVE_FILE`` once the database took it (the
container's healthcheck: a file's age costs nothing to read), and, holding a Redis lease so
that one worker of the pool does it at a time (:func:`mentalsim.factory.queue.lease`), requeues jobs
whose heartbeat went stale and sends the queued jobs that have no message (enqueued while the
broker was down, requeued, or lost in a broker restart).
"""

from __future__ import annotations

import logging
import os
import threading
from datetime import datetime
from functools import partial

import redis
from celery import bootsteps
from celery.worker import state as worker_state
from sqlalchemy import select

from mentalsim.factory.jobs import dispatch, reap_stale_jobs, record_worker, requeue, sibling_cpu
from mentalsim.factory.load_gate import CpuMeter, LoadGate, host_id, other_work
from mentalsim.factory.queue import QUEUE, lease, send_jobs
from mentalsim.factory.storage import Job, JobStatus, WorkerStatus, make_engine, make_sessions

log = logging.getLogger("mentalsim.worker")
_REAPER_LOCK = "mentalsim:reaper"
_REDIS_TIMEOUT = 5.0  # seconds of a reaper lock or queue-length call before it gives up


class FactoryStep(bootsteps.StartStopStep):
    requires = {"celery.worker.consumer.tasks:Tasks"}

    def __init__(self, consumer, **kwargs):
        super().__init__(consumer, **kwargs)
        self.thread: threading.Thread | None = None
        self.stopping = threading.Event()
        self.broker: redis.Redis | None = None
        self.engine = None

    def start(self, consumer) -> None:
        from mentalsim_worker.app import settings

        self.consumer, self.queue, self.settings = consumer, QUEUE, settings
        self.name = consumer.hostname
        if self.engine is not None:  # a consumer restart (the broker came back): one engine
            self.engine.dispose()
        self.engine = make_engine(settings.database_url)
        self.sessions = make_sessions(self.engine)
        self.gate = LoadGate(settings.load_threshold, settings.window)
        self.meter = CpuMeter(os.getpid())
        self.host = host_id(settings.host_id)
        self.state = WorkerStatus.WORKING
        self.stopping.clear()
        self.thread = threading.Thread(target=self._loop, daemon=True, name="mentalsim-step")
        self.thread.start()

    def stop(self, consumer) -> None:
        self.stopping.set()
        if self.thread is not None:
            self.thread.join(timeout=5)
        self._record(WorkerStatus.STOPPED, None, None)
        if worker_state.should_stop is not None or worker_state.should_terminate is not None:
            self._release()  # shutting down, not a consumer restart after a broker outage

    def _release(self) -> None:
        """The worker is shutting down (Ctrl-C of ``mentalsim up``, SIGTERM): its running jobs
        go back to the queue at once, their attempts not counted, instead of waiting to be
        reaped as lost. A job that still finishes here stores as usual (done stays done)."""
        with self.sessions() as session:
            mine = list(session.scalars(select(Job.id).where(
                Job.status == JobStatus.RUNNING, Job.worker.like(f"{self.name}:%"))))  # fmt: skip
        requeue(self.sessions, mine, "its worker was shut down")
        for job_id in mine:
            log.warning("job %s: requeued, its worker shut down (attempt not counted)", job_id)

    def _loop(self) -> None:
        while not self.stopping.wait(self.settings.heartbeat):
            try:
                self._tick()
            except Exception:  # a database or broker hiccup must not kill the worker
                log.exception("worker heartbeat failed; retrying at the next beat")

    def _tick(self) -> None:
        host, own = self.meter.sample()
        with self.sessions() as session:  # a sibling beating within 3 beats is alive
            siblings = sibling_cpu(session, self.name, self.host, 3 * self.settings.heartbeat)
        other = other_work(host, own, siblings)
        state = self.gate.update(other, datetime.now())
        if state != self.state:
            if state == WorkerStatus.WORKING:
                self.consumer.add_task_queue(self.queue)
            elif self.state == WorkerStatus.WORKING:
                self.consumer.cancel_task_queue(self.queue)
            log.info("worker %s: %s -> %s (other CPU %.0f%%)", self.name, self.state, state, other)
            self.state = state
        self._record(state, host, other, own)
        if alive := self.settings.alive_file:
            alive.parent.mkdir(parents=True, exist_ok=True)
            alive.touch()
        self._reap()

    def _record(
        self, state: str, host: float | None, other: float | None, own: float | None = None
    ) -> None:
        with self.sessions.begin() as session:  # a changed state goes into its history too
            record_worker(
                session, self.name, state, host_cpu=host, other_cpu=other, own_cpu=own,
                host=self.host, concurrency=self.consumer.pool.num_processes,
            )  # fmt: skip

    def _reap(self) -> None:
        """One worker at a time: requeue stale jobs, then send every job without a message."""
        if self.broker is None:  # one client, with timeouts: a black-holed Redis cannot hang
            self.broker = redis.Redis.from_url(  # the heartbeat thread
                self.settings.redis_url, socket_timeout=_REDIS_TIMEOUT,
                socket_connect_timeout=_REDIS_TIMEOUT,
            )  # fmt: skip
        broker, settings = self.broker, self.settings
        hold = max(settings.stale_after, 2 * settings.heartbeat)  # longer than a slow round
        with lease(broker, _REAPER_LOCK, self.name, hold=hold, rest=settings.heartbeat) as mine:
            if not mine:
                return
            for job_id in reap_stale_jobs(self.sessions, stale_after=settings.stale_after):
                log.warning("job %s: heartbeat went stale, requeued", job_id)
            sent = dispatch(
                self.sessions,
                partial(send_jobs, self.consumer.app),
                queue_empty=broker.llen(self.queue) == 0,
                resend_after=settings.stale_after,
            )
        if sent:
            log.info("sent %d queued job(s) to the broker", sent)
