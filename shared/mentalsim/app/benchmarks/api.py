"""``mentalsim bench api``: latency of ``POST /v1/sequence`` with a trained model, over HTTP.

A private SQLite database gets a champion trained on really planned logistics scenes (3 base
scenes x 2 variants x 3 repetitions), the API runs as its own uvicorn process (as ``mentalsim
api`` runs it), and a real HTTP client (httpx) posts 4-object scenes of the trained object set,
features included, with 1 and then 16 concurrent clients. Each client posts scenes from a fixed
set of generated scenes in turn, with ``mode=model`` (the pure prediction) or ``mode=auto``
(the prediction verified by one nominal simulation, planned instead where it fails: Section 5,
anytime deployment); for ``auto`` the latencies of kept and of rejected predictions are given
apart.

``--fleet`` measures issue 16's fleet instead, on 2 uvicorn workers: one client in a loop;
Poisson arrivals at a fixed rate from a lean keep-alive HTTP/1.1 client (the open loop: latency
counts from each request's scheduled arrival, so a slow answer delays no later request's
clock); the highest rate whose p99 stays
under 250 ms with no error (saturation: rising rates, 15 s each, up to the first that fails);
and a burst of 64 concurrent ``mode=plan`` requests with ``budget=600`` on a 12-object scene
while a probe of its own process asks ``/healthz`` every 20 ms.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import re
import signal
import socket
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from importlib.resources import files
from pathlib import Path
from urllib.parse import urlsplit

import httpx
import numpy as np

from mentalsim.factory.jobs import (
    CampaignSpec,
    Outcome,
    enqueue_scenes,
    execute_job,
    get_or_create_campaign,
)
from mentalsim.factory.storage import make_engine, make_sessions, migrate
from mentalsim.factory.training import retrain, scene_split
from mentalsim.generation import generate_scenes
from mentalsim.scenarios import BUILTIN_SCENARIOS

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
        if status != Outcome.DONE:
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


@contextlib.contextmanager
def api_server(
    database: str, var: Path, *, workers: int = 1, cores: set[int] | None = None, **env_extra: str
):
    """The API as its own uvicorn process on ``database`` (``cores``: the CPUs it may use, by
    default all): its URL, once it answers ``/healthz``."""
    from mentalsim.app.embedded import api_command

    port = _free_port()
    env = dict(
        os.environ, DATABASE_URL=database, MENTALSIM_VAR=str(var), MENTALSIM_API_PORT=str(port),
        MENTALSIM_API_WORKERS=str(workers), MENTALSIM_API_KEY="bench-key-0123456789", **env_extra,
    )  # fmt: skip
    server = subprocess.Popen(
        api_command(), env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        start_new_session=True,  # its workers and planning processes: one group to end
        preexec_fn=None if cores is None else lambda: os.sched_setaffinity(0, cores),
    )  # fmt: skip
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
        yield url
    finally:
        server.terminate()
        try:
            server.wait(timeout=5)
        except subprocess.TimeoutExpired:  # a server that does not stop: end its group
            os.killpg(server.pid, signal.SIGKILL)
            server.wait(timeout=30)


@contextlib.contextmanager
def _served(workers: int, **env_extra: str):
    """The API as its own uvicorn process on a private database with the benchmark's champion:
    its URL, once it answers and has been warmed up by 20 requests."""
    bodies = _bodies()
    with tempfile.TemporaryDirectory(prefix="mentalsim-api-bench-") as tmp:
        database = f"sqlite:///{Path(tmp) / 'api.db'}"
        train_champion(database)
        with api_server(database, Path(tmp) / "var", workers=workers, **env_extra) as url:
            _measure(url, bodies, 2 * workers, 20 * workers)  # calibrations, model, clients
            yield url


def _bodies() -> list[dict]:
    return [
        group[0].to_dict()
        for group in generate_scenes(BUILTIN_SCENARIOS["logistics"], _SCENES, seed=7, variants=1)
    ]


def run_benchmark(*, requests: int = 400, workers: int = 1, mode: str = "model") -> dict:
    bodies = _bodies()
    with _served(workers) as url:
        single = _measure(url, bodies, 1, requests, mode)
        concurrent = _measure(url, bodies, 16, requests, mode)
    return {
        "mode": mode, "uvicorn_workers": workers,
        "one_client": single, "sixteen_clients": concurrent,
    }  # fmt: skip


_CONTENT_LENGTH = re.compile(rb"\r\ncontent-length:[ \t]*(\d+)", re.IGNORECASE)


class _Connections:
    """Keep-alive HTTP/1.1 connections to the API, opened as requests need them: the open
    loop's load generator. It shares the server's two cores, and httpx's asynchronous client
    took 2.6-3.1 ms of CPU a request there (a fifth of the server's), so it writes the request
    and reads the answer's length-delimited body itself. A reused connection that the server
    closed while idle is tried once more on a new one, as HTTP clients do."""

    def __init__(self, url: str):
        parts = urlsplit(url)
        self.host, self.port = parts.hostname, parts.port
        self._idle: list[tuple[asyncio.StreamReader, asyncio.StreamWriter]] = []
        self._all: list[asyncio.StreamWriter] = []

    async def post(self, target: str, body: bytes) -> int:
        """The status of one ``POST target`` with a JSON ``body``; 0 if it failed."""
        request = (
            b"POST %s HTTP/1.1\r\nhost: %s:%d\r\ncontent-type: application/json\r\n"
            b"content-length: %d\r\n\r\n%s"
            % (target.encode(), self.host.encode(), self.port, len(body), body)
        )
        for reused in (bool(self._idle), False):
            try:
                reader, writer = self._idle.pop() if reused else await self._connect()
            except OSError:
                return 0
            try:
                async with asyncio.timeout(60):
                    writer.write(request)
                    head = await reader.readuntil(b"\r\n\r\n")
                    length = _CONTENT_LENGTH.search(head)
                    await reader.readexactly(int(length[1]) if length else 0)
            except (OSError, TimeoutError, asyncio.IncompleteReadError, asyncio.LimitOverrunError):
                writer.close()
                if reused:
                    continue
                return 0
            self._idle.append((reader, writer))
            return int(head[9:12])
        return 0

    async def _connect(self):
        reader, writer = await asyncio.open_connection(self.host, self.port)
        self._all.append(writer)
        return reader, writer

    def close(self) -> None:
        for writer in self._all:
            writer.close()


async def _open_loop(url: str, bodies, rate: float, seconds: float, rng) -> dict:
    """Poisson arrivals at ``rate`` per second for ``seconds``, ``mode=model``: latency from
    each request's scheduled arrival to its answer."""
    gaps = rng.exponential(1.0 / rate, size=int(rate * seconds * 2) + 16)
    arrivals = np.cumsum(gaps)
    arrivals = arrivals[arrivals < seconds]
    loop = asyncio.get_running_loop()
    encoded = [json.dumps(body).encode() for body in bodies]
    connections = _Connections(url)
    start = loop.time() + 0.1

    async def one(k: int, at: float) -> tuple[float, int]:
        await asyncio.sleep(max(0.0, start + at - loop.time()))
        status = await connections.post("/v1/sequence?mode=model", encoded[k % len(encoded)])
        return loop.time() - (start + at), status

    try:
        results = await asyncio.gather(*(one(k, at) for k, at in enumerate(arrivals)))
    finally:
        connections.close()
    statuses = [s for _, s in results]
    return {
        "rate": rate, "seconds": seconds, **_percentiles([t for t, _ in results]),
        "errors": sum(s != 200 for s in statuses),
        "statuses": {str(s): statuses.count(s) for s in sorted(set(statuses))},
    }  # fmt: skip


#: The burst's ``/healthz`` probe, a process of its own with one keep-alive connection: in the
#: burst's client it timed that client's own work too (64 bodies to encode and 60 refusals to
#: read on its event loop), not the server's answer. Arguments: the URL, the seconds to probe;
#: it prints "ready", then one JSON list of [latency in s, answered 200, seconds since its
#: start] per probe.
_PROBE = """
import http.client, json, sys, time
from urllib.parse import urlsplit
url = urlsplit(sys.argv[1]); begin = time.perf_counter(); probes = []
connection = http.client.HTTPConnection(url.hostname, url.port, timeout=30)
print("ready", flush=True)
while time.perf_counter() - begin < float(sys.argv[2]):
    start = time.perf_counter()
    try:
        connection.request("GET", "/healthz"); response = connection.getresponse()
        response.read(); ok = response.status == 200
    except OSError:
        connection.close(); ok = False
    probes.append([time.perf_counter() - start, ok, start - begin]); time.sleep(0.02)
print(json.dumps(probes))
"""


async def _burst(url: str, scene: dict, requests: int, probe_seconds: float) -> dict:
    """``requests`` concurrent ``mode=plan`` posts with ``budget=600`` while a process of its
    own asks ``/healthz`` every 20 ms (:data:`_PROBE`); the admitted ones plan on after the
    probe (the benchmark then stops the server)."""
    probe = await asyncio.create_subprocess_exec(
        sys.executable, "-c", _PROBE, url, str(probe_seconds), stdout=asyncio.subprocess.PIPE
    )
    await probe.stdout.readline()  # "ready": its connection is made when the burst starts
    limits = httpx.Limits(max_connections=requests + 8)
    async with httpx.AsyncClient(base_url=url, timeout=probe_seconds + 30, limits=limits) as client:

        async def plan() -> int:
            try:
                response = await client.post("/v1/sequence?mode=plan&budget=600", json=scene)
            except httpx.HTTPError:
                return 0
            return response.status_code

        posts = [asyncio.ensure_future(plan()) for _ in range(requests)]
        health = json.loads((await probe.communicate())[0])
        done = [p.result() for p in posts if p.done()]
        for post in posts:
            post.cancel()
    return {
        "requests": requests,
        "answered": {str(s): done.count(s) for s in sorted(set(done))},
        "still_planning": requests - len(done),
        "server_errors": sum(s >= 500 or s == 0 for s in done),
        "healthz": {**_percentiles([t for t, _, _ in health]),
                    "max_ms": 1000 * max(t for t, _, _ in health),
                    "max_at_s": max(health)[2],  # when the slowest probe was sent
                    "failed": sum(not ok for _, ok, _ in health)},
    }  # fmt: skip


def run_fleet(
    *,
    rate: float = 60.0,
    seconds: float = 60.0,
    rates=(20, 30, 40, 50, 60, 80, 100, 120, 150, 180),
    step_seconds: float = 15.0,
    burst: int = 64,
    probe_seconds: float = 10.0,
    requests: int = 400,
    seed: int = 0,
) -> dict:
    """Issue 16's fleet benchmark on 2 uvicorn workers (see the module docstring).

    Targets: the open loop at 60 requests/s p99 <= 100 ms with no error; saturation >= 120
    requests/s at p99 <= 250 ms; one client p50 <= 12 ms, p99 <= 40 ms; in the burst
    ``/healthz`` under 100 ms, the excess 429 and no 5xx.
    """
    rng = np.random.default_rng(seed)
    bodies = _bodies()
    scene = json.loads(
        files("mentalsim").joinpath("data/bench/logistics_12_scene.json").read_text()
    )
    with _served(2) as url:
        one = _measure(url, bodies, 1, requests)
        open_loop = asyncio.run(_open_loop(url, bodies, rate, seconds, rng))
        steps = []
        for step in rates:
            steps.append(asyncio.run(_open_loop(url, bodies, float(step), step_seconds, rng)))
            if steps[-1]["p99_ms"] > 250 or steps[-1]["errors"]:
                break
        held = [s["rate"] for s in steps if s["p99_ms"] <= 250 and not s["errors"]]
        bursting = asyncio.run(_burst(url, scene, burst, probe_seconds))
    return {
        "uvicorn_workers": 2, "one_client": one, "open_loop": open_loop,
        "saturation": {"rate": max(held, default=None), "steps": steps},
        "burst": bursting,
    }  # fmt: skip
