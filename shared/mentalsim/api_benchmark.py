"""``mentalsim bench api``: latency of ``POST /v1/sequence`` with a trained model, over HTTP.

A private SQLite database gets a champion trained on really planned logistics scenes (3 base
scenes x 2 variants x 3 repetitions), the API runs as its own uvicorn process (as ``mentalsim
api`` runs it), and a real HTTP client (httpx) posts 4-object scenes of the trained object set,
features included, with 1 and then 16 concurrent clients. Each client posts scenes from a fixed
set of generated scenes in turn, with ``mode=model`` (the pure prediction) or ``mode=auto``
(the prediction verified by one nominal simulation, planned instead where it fails: Section 5,
anytime deployment); for ``auto`` the latencies of kept and of rejected predictions are given
apart.
"""

from __future__ import annotations

import os
import socket
import subprocess
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import numpy as np

from mentalsim.factory import CampaignSpec, enqueue_scenes, execute_job, get_or_create_campaign
from mentalsim.generation import generate_scenes
from mentalsim.scenarios import BUILTIN_SCENARIOS
from mentalsim.storage import make_engine, make_sessions, migrate
from mentalsim.training import retrain, scene_split

_SCENES = 8  # distinct request bodies


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def train_champion(database_url: str, name: str = "bench"):
    """A champion trained on really planned logistics scenes (3 base scenes x 2 variants x 3
    repetitions, planned in this process, every pair weighed alike): the model the API
    benchmark and tests serve.
    Returns the trainer's outcome."""
    migrate(database_url, shipped_champions=False)
    engine = make_engine(database_url)
    sessions = make_sessions(engine)
    scenes = generate_scenes(BUILTIN_SCENARIOS["logistics"], 3, seed=4, variants=2)
    spec = CampaignSpec(
        name=name, scenario="logistics",
        object_set=sorted(o.type.name for o in scenes[0][0].objects),
        variants=2, repetitions=3, initial=3, batch=3, max_scenes=3,
        pair_weights="none",  # a fixed policy: the served model does not move with the defaults
    )  # fmt: skip
    with sessions.begin() as session:
        campaign = get_or_create_campaign(session, spec)
        ids = enqueue_scenes(
            session, campaign, scenes, splits=[scene_split(0, i) for i in range(3)]
        )
    for job_id in ids:
        status = execute_job(
            sessions, job_id, worker="bench", max_attempts=1, heartbeat=60, stale_after=60
        )
        if status != "done":
            raise RuntimeError(f"job {job_id} of the training campaign ended {status}")
    outcome = retrain(sessions, campaign.id, 0)
    engine.dispose()
    return outcome


def _run(client: httpx.Client, bodies, count: int, offset: int, mode: str) -> list[tuple]:
    """``count`` requests in turn: (seconds, ok, verified) each."""
    out = []
    for k in range(count):
        start = time.perf_counter()
        response = client.post(f"/v1/sequence?mode={mode}", json=bodies[(offset + k) % len(bodies)])
        seconds = time.perf_counter() - start
        ok = response.status_code == 200
        out.append((seconds, ok, response.json()["verified"] if ok else None))
    return out


def _percentiles(seconds: list[float]) -> dict:
    if not seconds:
        return {"requests": 0}
    ms = np.array(seconds) * 1000
    return {
        "requests": len(seconds),
        "p50_ms": float(np.percentile(ms, 50)),
        "p99_ms": float(np.percentile(ms, 99)),
    }


def _measure(url: str, bodies, clients: int, requests: int, mode: str = "model") -> dict:
    per_client = max(1, requests // clients)
    with ThreadPoolExecutor(clients) as pool:
        sessions = [httpx.Client(base_url=url, timeout=60) for _ in range(clients)]
        start = time.perf_counter()
        results = [
            row
            for rows in pool.map(
                lambda k: _run(sessions[k], bodies, per_client, k, mode), range(clients)
            )
            for row in rows
        ]
        wall = time.perf_counter() - start
        for session in sessions:
            session.close()
    out = {"clients": clients, **_percentiles([t for t, _, _ in results])}
    out["errors"] = sum(not ok for _, ok, _ in results)
    out["requests_per_second"] = len(results) / wall
    if mode == "auto":  # verified and kept, or rejected and planned
        out["kept"] = _percentiles([t for t, _, v in results if v is True])
        out["rejected"] = _percentiles([t for t, _, v in results if v is False])
    return out


def run_benchmark(*, requests: int = 400, workers: int = 1, mode: str = "model") -> dict:
    bodies = [
        group[0].to_dict()
        for group in generate_scenes(BUILTIN_SCENARIOS["logistics"], _SCENES, seed=7, variants=1)
    ]
    with tempfile.TemporaryDirectory(prefix="mentalsim-api-bench-") as tmp:
        database = f"sqlite:///{Path(tmp) / 'api.db'}"
        train_champion(database)
        port = _free_port()
        env = dict(
            os.environ, DATABASE_URL=database, MENTALSIM_VAR=str(Path(tmp) / "var"),
            MENTALSIM_API_PORT=str(port), MENTALSIM_API_WORKERS=str(workers),
            MENTALSIM_API_KEY="bench-key-0123456789",
        )  # fmt: skip
        from mentalsim.embedded import api_command

        server = subprocess.Popen(
            api_command(), env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
        )
        url = f"http://127.0.0.1:{port}"
        try:
            deadline = time.monotonic() + 60
            while True:
                try:
                    if httpx.get(f"{url}/healthz", timeout=1).status_code == 200:
                        break
                except httpx.HTTPError:
                    pass
                if time.monotonic() > deadline or server.poll() is not None:
                    raise RuntimeError("the API did not start")
                time.sleep(0.2)
            _measure(url, bodies, 1, 20)  # warm-up: calibrations, model, pybullet clients
            single = _measure(url, bodies, 1, requests, mode)
            concurrent = _measure(url, bodies, 16, requests, mode)
        finally:
            server.terminate()
            server.wait(timeout=30)
    return {
        "mode": mode, "uvicorn_workers": workers,
        "one_client": single, "sixteen_clients": concurrent,
    }  # fmt: skip
