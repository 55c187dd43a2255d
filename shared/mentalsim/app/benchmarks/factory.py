"""``mentalsim bench factory``: plans per hour through the factory with 1 and 2 workers.

In one run, on a private embedded Redis and SQLite database under a temporary directory:

1. every job's work (planning all repetitions and computing features) is called directly in
   this process, for the reference task time;
2. the same jobs go through the factory (enqueue -> Redis -> Celery worker -> database) with
   one worker process, then, freshly enqueued, with two.

``overhead_1_worker`` is the factory's wall time per job with one worker over the direct task
time, minus one: the cost of the queue and the database. ``speedup_2_workers`` is the ratio of
the two throughputs. Workers are started and report ``working`` before the clock starts.

``--external`` (:func:`run_external`) sends the same jobs to the factory the settings point at
instead, planned by the workers that serve it: ``scripts/bench-compose`` measures worker
containers this way (issue 15).
"""

from __future__ import annotations

import os
import socket
import tempfile
import time
from datetime import timedelta
from pathlib import Path

from sqlalchemy.exc import SQLAlchemyError
from tqdm import tqdm

from mentalsim.errors import MentalsimError
from mentalsim.factory.jobs import (
    CampaignSpec,
    enqueue_scenes,
    get_or_create_campaign,
    plan_variant,
    send_queued,
)
from mentalsim.factory.queue import sender
from mentalsim.factory.settings import load_settings, redacted
from mentalsim.factory.storage import (
    Job,
    JobStatus,
    Worker,
    WorkerStatus,
    database_now,
    make_engine,
    make_sessions,
)
from mentalsim.generation import generate_scenes
from mentalsim.scenarios import BUILTIN_SCENARIOS

_POLL = 0.05  # seconds


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait(condition, timeout: float, what: str = "the factory benchmark") -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise MentalsimError(f"{what} timed out after {timeout:.0f} s")
        time.sleep(_POLL)


def _through(
    settings, name: str, scenes, repetitions: int, seed: int, workers: int = 1
) -> tuple[float, int]:
    """Seconds from sending ``scenes``' jobs (campaign ``name``) until the factory of
    ``settings`` has finished them all, once at least ``workers`` workers are working; and how
    many were working then."""
    engine = make_engine(settings.database_url)
    sessions = make_sessions(engine)
    try:

        def working() -> int:  # and alive: a killed worker's row may still say working
            with sessions() as session:
                since = database_now(session) - timedelta(seconds=settings.stale_after)
                return (
                    session.query(Worker)
                    .filter(Worker.state == WorkerStatus.WORKING, Worker.heartbeat_at >= since)
                    .count()
                )

        _wait(lambda: working() >= workers, 120, f"waiting for {workers} working worker(s)")
        workers = working()
        with sessions.begin() as session:
            spec = CampaignSpec(
                name=name, scenario="logistics", object_set=[], variants=1,
                repetitions=repetitions, seed=seed,
            )  # fmt: skip
            campaign = get_or_create_campaign(session, spec)
            ids = enqueue_scenes(session, campaign, [[s] for (s,) in scenes])
        start = time.perf_counter()
        send_queued(sessions, sender(settings), ids)

        def done() -> bool:
            with sessions() as session:
                finished = (
                    session.query(Job)
                    .filter(Job.id.in_(ids), Job.status.in_((JobStatus.DONE, JobStatus.FAILED)))
                    .count()
                )
            return finished == len(ids)

        _wait(done, 3600)
        return time.perf_counter() - start, workers
    finally:
        engine.dispose()


def run_external(*, jobs: int = 8, repetitions: int = 10, seed: int = 0, workers: int = 1) -> dict:
    """The jobs of :func:`run_benchmark` through the factory the settings point at
    (``DATABASE_URL``, ``REDIS_URL``) once ``workers`` of its workers are working (e.g.
    containers), under a new campaign ``bench-external-<time>``."""
    settings = load_settings()
    scenes = generate_scenes(BUILTIN_SCENARIOS["logistics"], jobs, seed=seed, variants=1)
    try:
        wall, workers = _through(
            settings, f"bench-external-{time.time_ns()}", scenes, repetitions, seed, workers
        )
    except SQLAlchemyError as error:
        raise MentalsimError(
            f"the factory's database ({redacted(settings.database_url)}) cannot be used: "
            f"{str(getattr(error, 'orig', None) or error).splitlines()[0]}"
        ) from None
    return {
        "jobs": jobs,
        "repetitions": repetitions,
        "workers": workers,
        "seconds_per_job": wall / jobs,
        "plans_per_hour": jobs * repetitions * 3600 / wall,
    }


def run_benchmark(*, jobs: int = 8, repetitions: int = 10, seed: int = 0, progress=True) -> dict:
    from mentalsim.app.embedded import Factory

    scenes = generate_scenes(BUILTIN_SCENARIOS["logistics"], jobs, seed=seed, variants=1)
    params = {"repetitions": repetitions, "noise": 1.0, "seed": seed}
    plan_variant(scenes[0][0].to_dict(), params, (seed, jobs, 0))  # warm-up: imports, calibrations
    direct = []
    for index, (scene,) in enumerate(tqdm(scenes, desc="direct", disable=not progress)):
        start = time.perf_counter()
        plan_variant(scene.to_dict(), params, (seed, index, 0))
        direct.append(time.perf_counter() - start)
    direct_per_job = sum(direct) / len(direct)

    results = {}
    with tempfile.TemporaryDirectory(prefix="mentalsim-bench-") as tmp:
        env = dict(
            os.environ,
            MENTALSIM_VAR=str(Path(tmp) / "var"),
            REDIS_URL=f"redis://127.0.0.1:{_free_port()}/0",
            DATABASE_URL=f"sqlite:///{Path(tmp) / 'bench.db'}",
            MENTALSIM_LOAD_THRESHOLD="100",
            MENTALSIM_HEARTBEAT="1",
        )
        settings = load_settings(env)
        for workers in (1, 2):
            with Factory(settings, workers=workers, env=env):
                results[workers], _ = _through(
                    settings, f"bench-{workers}", scenes, repetitions, seed
                )
    per_job_1 = results[1] / jobs
    return {
        "jobs": jobs,
        "repetitions": repetitions,
        "direct_seconds_per_job": direct_per_job,
        "factory_seconds_per_job_1_worker": per_job_1,
        "factory_seconds_per_job_2_workers": results[2] / jobs,
        "plans_per_hour_1_worker": jobs * repetitions * 3600 / results[1],
        "plans_per_hour_2_workers": jobs * repetitions * 3600 / results[2],
        "speedup_2_workers": results[1] / results[2],
        "overhead_1_worker": per_job_1 / direct_per_job - 1,
    }
