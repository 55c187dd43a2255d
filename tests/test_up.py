"""`mentalsim up`: the whole factory on one machine, started and stopped like a user would."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from factory_support import all_finished, up_env, wait_for
from mentalsim.factory.broker import RedisServer

pytestmark = pytest.mark.integration  # mentalsim up

ROOT = Path(__file__).resolve().parents[1]
CLI = [sys.executable, "-m", "mentalsim.app.cli.main"]


def _get(url: str) -> int | None:
    import httpx

    try:
        return httpx.get(url, timeout=2).status_code
    except httpx.HTTPError:
        return None


def _enqueue(env, campaign: str) -> subprocess.CompletedProcess:
    scene = str(ROOT / "examples" / "logistics_scene.json")
    return subprocess.run(
        [*CLI, "enqueue", "--campaign", campaign, "--scene", scene, scene, "--repetitions", "2"],
        env=env, capture_output=True, text=True, timeout=120, check=True,
    )  # fmt: skip


def test_up_serves_queued_work_the_api_and_the_dashboard_and_stops_everything_on_ctrl_c(
    tmp_path,
):
    env = up_env(tmp_path)
    database = f"sqlite:///{tmp_path / 'var' / 'mentalsim.db'}"
    log = open(tmp_path / "up.log", "wb")  # noqa: SIM115
    up = subprocess.Popen([*CLI, "up", "--workers", "1"], env=env, stdout=log, stderr=log)
    try:
        redis = RedisServer(env["REDIS_URL"], tmp_path / "unused")
        wait_for(redis.ping, 60, "the embedded Redis to answer")
        assert "stay queued" not in _enqueue(env, "first").stdout  # sent to the broker at once
        wait_for(lambda: all_finished(database), 180, "the factory to plan both scenes")
        api = f"http://127.0.0.1:{env['MENTALSIM_API_PORT']}"
        wait_for(lambda: _get(f"{api}/healthz") == 200, 60, "the API to answer")
        assert _get(f"{api}/readyz") == 200
        dashboard = f"http://127.0.0.1:{env['MENTALSIM_DASHBOARD_PORT']}"
        wait_for(lambda: _get(f"{dashboard}/api/healthz") == 200, 60, "the dashboard to answer")
        assert _get(f"{dashboard}/api/factory") == 200
    finally:
        up.send_signal(signal.SIGINT)
        up.wait(timeout=60)
        log.close()
    assert up.returncode == 0
    assert not redis.ping()  # the embedded Redis was stopped too
    output = (tmp_path / "up.log").read_text()
    assert "mentalsim factory: database" in output and "stopping the factory" in output
    assert f"dashboard http://127.0.0.1:{env['MENTALSIM_DASHBOARD_PORT']}" in output
    assert (tmp_path / "var" / "redis" / "appendonly.aof").exists() or any(
        (tmp_path / "var" / "redis").glob("appendonlydir*")
    )


def test_work_queued_while_the_factory_is_down_is_done_when_it_starts(tmp_path):
    env = up_env(tmp_path)
    database = f"sqlite:///{tmp_path / 'var' / 'mentalsim.db'}"
    queued = _enqueue(env, "offline")
    assert "stay queued" in queued.stdout
    run = subprocess.run(
        [*CLI, "up", "--workers", "1", "--until-done"],
        env=env, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert run.returncode == 0, run.stderr[-2000:]
    assert all_finished(database)
    assert "done 2/2" in run.stdout


def test_up_with_demo_runs_a_small_trained_campaign_to_its_learning_curve(tmp_path):
    """`mentalsim up --demo --until-done`: workers plan, the trainer retrains after each batch
    and its tau_w curve (growing training sets) is in the database; the trainer logs."""
    env = up_env(tmp_path)
    run = subprocess.run(
        [*CLI, "up", "--demo", "--until-done"], env=env, capture_output=True, text=True, timeout=900
    )
    assert run.returncode == 0, run.stderr[-2000:]
    assert "campaign demo: 9 logistics scenes" in run.stdout
    assert "done 18/18" in run.stdout
    show = subprocess.run(
        [*CLI, "campaign", "show", "demo", "--json"], env=env, capture_output=True, text=True,
        timeout=120, check=True,
    )  # fmt: skip
    curve = json.loads(show.stdout)["evaluations"]
    assert [e["batch"] for e in curve] == [0, 1, 2]  # one point per batch, in the database
    assert [e["training_scenes"] for e in curve] == sorted({e["training_scenes"] for e in curve})
    assert all(e["tau_w_median"] is not None and -1 <= e["tau_w_median"] <= 1 for e in curve)
    assert (tmp_path / "var" / "logs" / "trainer.log").exists()


def test_a_killed_up_leaves_no_process_of_its_factory_running(tmp_path):
    import psutil

    env = up_env(tmp_path)
    log = open(tmp_path / "up.log", "wb")  # noqa: SIM115
    up = subprocess.Popen([*CLI, "up", "--workers", "1"], env=env, stdout=log, stderr=log)
    try:
        api = f"http://127.0.0.1:{env['MENTALSIM_API_PORT']}"
        wait_for(lambda: _get(f"{api}/healthz") == 200, 90, "the API to answer")
        factory = psutil.Process(up.pid).children(recursive=True)  # redis, services, pools
        assert len(factory) >= 5
        up.kill()  # SIGKILL: no chance to stop anything itself
        up.wait(timeout=10)
        _, alive = psutil.wait_procs(factory, timeout=45)
    finally:
        log.close()
    assert [p.pid for p in alive] == [], [" ".join(p.cmdline()[:4]) for p in alive]
