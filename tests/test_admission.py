"""Admission control of ``POST /v1/sequence`` (issue 16, S1) against a real uvicorn server."""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import subprocess
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from types import SimpleNamespace

import httpx
import psutil
import pytest

from factory_support import free_port, wait_for
from mentalsim.app.embedded import api_command

# serial: budgets and latencies in wall time: alone (scripts/test)
pytestmark = [pytest.mark.integration, pytest.mark.serial]

DATA = Path(__file__).parent / "data"
ROOT = Path(__file__).resolve().parents[1]
MAX_PLANS = 2


def _scene(path: Path) -> dict:
    return json.loads(path.read_text())


@contextlib.contextmanager
def _serve(tmp: Path):
    """A uvicorn process of the API on a fresh SQLite database, with no broker, its planning
    processes started and warmed up by one plan."""
    port = free_port()
    env = dict(
        os.environ, DATABASE_URL=f"sqlite:///{tmp / 'api.db'}", MENTALSIM_VAR=str(tmp / "var"),
        MENTALSIM_API_PORT=str(port), MENTALSIM_API_KEY="test-key-0123456789",
        MENTALSIM_API_MAX_PLANS=str(MAX_PLANS), REDIS_URL="redis://127.0.0.1:1/0",
    )  # fmt: skip
    log = open(tmp / "api.log", "w")  # noqa: SIM115 - closed below
    server = subprocess.Popen(api_command(), env=env, stdout=log, stderr=log)
    url = f"http://127.0.0.1:{port}"
    try:

        def answers() -> bool:
            assert server.poll() is None, "the API exited at start (see api.log)"
            try:
                return httpx.get(f"{url}/healthz", timeout=1).status_code == 200
            except httpx.HTTPError:
                return False

        wait_for(answers, 60, "the API to answer /healthz")
        warm = httpx.post(
            f"{url}/v1/sequence", params={"mode": "plan", "budget": 0.5}, timeout=30,
            json=_scene(ROOT / "examples" / "logistics_scene.json"),
        )  # fmt: skip
        assert warm.status_code == 200, warm.text
        yield SimpleNamespace(url=url, pid=server.pid)
    finally:
        server.terminate()
        server.wait(timeout=30)
        log.close()


@pytest.fixture(scope="module")
def api(tmp_path_factory):
    with _serve(tmp_path_factory.mktemp("admission")) as served:
        yield served


def test_the_whole_request_budget_is_honoured_on_a_12_object_scene(api):
    """budget=1 on 12 objects (3 clusters) answers a complete, usable order within 1.2 s, in
    the answer's ``seconds`` and on the wall clock; a cluster the budget cut short says so."""
    scene = _scene(DATA / "logistics_12_scene.json")
    start = time.perf_counter()
    response = httpx.post(
        f"{api.url}/v1/sequence", params={"mode": "plan", "budget": 1}, json=scene, timeout=30
    )
    wall = time.perf_counter() - start
    assert response.status_code == 200, response.text
    body = response.json()
    assert body["seconds"] <= 1.2 and wall <= 1.2, (body["seconds"], wall)
    assert sorted(body["sequence"]) == sorted(o["id"] for o in scene["objects"])
    assert len(body["clusters"]) == 3
    for cluster in body["clusters"]:
        assert isinstance(cluster["plan_complete"], bool) and cluster["plan_source"]
        unscored = cluster["runs"] < 3  # too few runs under noise to overrule the search
        if cluster["plan_source"] in ("nearest-first", "highest-first") and unscored:
            assert cluster["plan_complete"] is False  # no search found an order in time


def test_planning_stops_when_the_client_disconnects(api):
    """Clients that give up on ``budget=600`` plans of a 12-object scene free their planning
    slots within a second (new plans are admitted, not refused), and the planning processes go
    idle rather than plan on for nobody."""
    scene = _scene(DATA / "logistics_12_scene.json")
    server = psutil.Process(api.pid)

    def planning_cpu() -> float:  # the CPU seconds of the API's planning processes so far
        return sum(sum(p.cpu_times()[:2]) for p in server.children(recursive=True))

    def give_up(_):
        with pytest.raises(httpx.ReadTimeout):
            httpx.post(
                f"{api.url}/v1/sequence", params={"mode": "plan", "budget": 600}, json=scene,
                timeout=httpx.Timeout(30, read=2.0),
            )  # fmt: skip

    with ThreadPoolExecutor(MAX_PLANS) as pool:
        list(pool.map(give_up, range(MAX_PLANS)))
    time.sleep(1.0)
    before = planning_cpu()
    time.sleep(1.0)
    assert planning_cpu() - before < 0.3  # idle: nothing plans for the clients that left

    def plan(_):
        return httpx.post(
            f"{api.url}/v1/sequence", params={"mode": "plan", "budget": 0.5}, timeout=30,
            json=_scene(ROOT / "examples" / "logistics_scene.json"),
        ).status_code  # fmt: skip

    with ThreadPoolExecutor(MAX_PLANS) as pool:
        assert list(pool.map(plan, range(MAX_PLANS))) == [200] * MAX_PLANS  # the slots are free


def test_a_burst_gets_429_while_healthz_answers(api):
    """More concurrent ``mode=plan`` requests than MENTALSIM_API_MAX_PLANS: the excess gets 429
    at once with Retry-After and a detail naming the setting, none gets 5xx; /healthz and
    /readyz answer within 1 s throughout, and ``mode=model`` is not limited."""
    scene = _scene(DATA / "logistics_12_scene.json")
    burst = 3 * MAX_PLANS + 2

    def plan(_):
        start = time.perf_counter()
        response = httpx.post(
            f"{api.url}/v1/sequence", params={"mode": "plan", "budget": 4}, json=scene, timeout=30
        )
        return response, time.perf_counter() - start

    with ThreadPoolExecutor(burst) as pool:
        answers = pool.map(plan, range(burst))
        time.sleep(0.5)  # the burst has arrived: the admitted requests are planning
        health, ready, model = [], [], None
        while len(health) < 10:
            start = time.perf_counter()
            assert httpx.get(f"{api.url}/healthz", timeout=5).status_code == 200
            health.append(time.perf_counter() - start)
            start = time.perf_counter()
            assert httpx.get(f"{api.url}/readyz", timeout=5).status_code == 503  # no broker
            ready.append(time.perf_counter() - start)
            if model is None:
                model = httpx.post(
                    f"{api.url}/v1/sequence", params={"mode": "model"}, timeout=5,
                    json=_scene(ROOT / "examples" / "logistics_scene.json"),
                )  # fmt: skip
            time.sleep(0.1)
        answers = list(answers)
    statuses = sorted(r.status_code for r, _ in answers)
    assert statuses == [200] * MAX_PLANS + [429] * (burst - MAX_PLANS), statuses
    for response, seconds in answers:
        if response.status_code == 429:
            assert seconds < 1.0
            assert 1 <= int(response.headers["Retry-After"]) <= 4
            assert "MENTALSIM_API_MAX_PLANS" in response.json()["detail"]
    assert max(health) < 1.0 and max(ready) < 1.0, (health, ready)
    assert model.status_code in (200, 404), model.text  # answered or no model: never 429


def test_a_bursts_excess_is_refused_before_it_takes_a_thread(tmp_path):
    """32 ``mode=plan`` requests at once on a fresh server: MAX_PLANS plan and the rest get 429
    while the server starts no more than a thread per slot for them. The excess is refused on
    the event loop, so none of it parses its scene in a thread while ``/healthz`` waits."""
    scene = _scene(DATA / "logistics_12_scene.json")
    burst = 32
    with _serve(tmp_path) as api:
        server = psutil.Process(api.pid)
        before = server.num_threads()

        async def arrive() -> tuple[list[int], int]:  # all at once, as a fleet's burst does
            limits = httpx.Limits(max_connections=burst)
            async with httpx.AsyncClient(base_url=api.url, timeout=30, limits=limits) as client:
                posts = [
                    asyncio.ensure_future(
                        client.post(
                            "/v1/sequence", params={"mode": "plan", "budget": 2}, json=scene
                        )
                    )  # fmt: skip
                    for _ in range(burst)
                ]
                peak = before
                while not all(p.done() for p in posts):
                    peak = max(peak, server.num_threads())
                    await asyncio.sleep(0.005)
                return sorted(p.result().status_code for p in posts), peak

        statuses, peak = asyncio.run(arrive())
    assert statuses == [200] * MAX_PLANS + [429] * (burst - MAX_PLANS), statuses
    assert peak - before <= MAX_PLANS, (before, peak)


def test_the_fleet_benchmark_measures_an_open_loop_and_a_burst_that_gets_429_not_5xx():
    """``mentalsim bench api --fleet`` at a small size: every Poisson arrival is answered, the
    saturation search stops at the first rate whose p99 exceeds 250 ms or errs, and a burst
    beyond the planning slots of 2 uvicorn workers gets 429s while /healthz answers."""
    from mentalsim.app.benchmarks.api import run_fleet

    report = run_fleet(
        rate=10, seconds=2, rates=(10, 30), step_seconds=1, burst=8, probe_seconds=2,
        requests=10,
    )  # fmt: skip
    assert report["one_client"]["errors"] == 0 and report["one_client"]["requests"] == 10
    assert report["open_loop"]["errors"] == 0 and report["open_loop"]["requests"] > 5
    steps = report["saturation"]["steps"]
    assert steps[-1]["rate"] == 30 or steps[-1]["p99_ms"] > 250 or steps[-1]["errors"]
    burst = report["burst"]
    assert burst["answered"].get("429", 0) >= 1 and burst["server_errors"] == 0
    assert burst["healthz"]["failed"] == 0 and burst["healthz"]["requests"] > 10
