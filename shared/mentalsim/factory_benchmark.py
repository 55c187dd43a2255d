"""``mentalsim bench factory``: plans per hour through the factory with 1 and 2 workers.

In one run, on a private embedded Redis and SQLite database under a temporary directory:

1. every job's work (planning all repetitions and computing features) is called directly in
   this process, for the reference task time;
2. the same jobs go through the factory (enqueue -> Redis -> Celery worker -> database) with
   one worker process, then, freshly enqueued, with two.

``overhead_1_worker`` is the factory's wall time per job with one worker over the direct task
time, minus one: the cost of the queue and the database. ``speedup_2_workers`` is the ratio of
the two throughputs. Workers are started and report ``working`` before the clock starts.
"""

from __future__ import annotations

import os
import socket
import tempfile
import time
from functools import partial
from pathlib import Path

from tqdm import tqdm

from mentalsim.factory import (
    CampaignSpec,
    enqueue_scenes,
    get_or_create_campaign,
    plan_variant,
    send_queued,
)
from mentalsim.generation import generate_scenes
from mentalsim.queue import producer, send_jobs
from mentalsim.scenarios import BUILTIN_SCENARIOS
from mentalsim.settings import load_settings
from mentalsim.storage import Job, Worker, make_engine, make_sessions

_POLL = 0.05  # seconds


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait(condition, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise TimeoutError("the factory benchmark timed out")
        time.sleep(_POLL)


def run_benchmark(*, jobs: int = 8, repetitions: int = 10, seed: int = 0, progress=True) -> dict:
    from mentalsim.embedded import Factory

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
                engine = make_engine(settings.database_url)
                sessions = make_sessions(engine)

                def ready(sessions=sessions) -> bool:
                    with sessions() as session:
                        return session.query(Worker).filter(Worker.state == "working").count() > 0

                _wait(ready, 120)
                with sessions.begin() as session:
                    spec = CampaignSpec(
                        name=f"bench-{workers}", scenario="logistics", object_set=[],
                        variants=1, repetitions=repetitions, seed=seed,
                    )  # fmt: skip
                    campaign = get_or_create_campaign(session, spec)
                    ids = enqueue_scenes(session, campaign, [[s] for (s,) in scenes])
                start = time.perf_counter()
                send_queued(sessions, partial(send_jobs, producer(settings)), ids)

                def done(sessions=sessions, ids=ids) -> bool:
                    with sessions() as session:
                        finished = (
                            session.query(Job)
                            .filter(Job.id.in_(ids), Job.status.in_(("done", "failed")))
                            .count()
                        )
                    return finished == len(ids)

                _wait(done, 3600)
                wall = time.perf_counter() - start
                engine.dispose()
            results[workers] = wall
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
