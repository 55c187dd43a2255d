"""Tasks: small, verb-named, take ids, safe to run twice (Celery's examples layout)."""

from __future__ import annotations

import os
import socket

from celery.signals import worker_process_init

import mentalsim.features  # noqa: F401  (imported before the pool forks: no per-child cost)
import mentalsim.repetitions  # noqa: F401
from mentalsim.factory.jobs import execute_job
from mentalsim.factory.queue import PLAN_TASK
from mentalsim.factory.storage import make_engine, make_sessions
from mentalsim_worker.app import app, settings

_sessions = None


@worker_process_init.connect
def _child_init(**_) -> None:
    """Each pool process: lowest CPU priority, its own database engine (made after the fork)."""
    global _sessions
    os.nice(19)
    _sessions = make_sessions(make_engine(settings.database_url))


def sessions():
    global _sessions
    if _sessions is None:
        _sessions = make_sessions(make_engine(settings.database_url))
    return _sessions


@app.task(name=PLAN_TASK, bind=True)
def plan_job(self, job_id: int) -> str:
    """Plan the variant of job ``job_id`` with all its repetitions and store the samples."""
    worker = f"{self.request.hostname or socket.gethostname()}:{os.getpid()}"
    return execute_job(
        sessions(),
        job_id,
        worker=worker,
        max_attempts=settings.max_attempts,
        heartbeat=settings.heartbeat,
        stale_after=settings.stale_after,
    )
