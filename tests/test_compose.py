"""docker-compose.yml, run without Docker: every service's command as a local process.

The stack has not yet run in containers (issue 15), so the compose file is read, hosts are
mapped to 127.0.0.1, and each of our services runs with its own command and environment
against the machine's real Redis (127.0.0.1:6379) and PostgreSQL (127.0.0.1:5432): those
stand in for the redis and postgres services. On a machine without them the test starts a
real Redis and PostgreSQL of its own and maps the service hosts to those instead.
"""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
import uuid
from pathlib import Path

import httpx
import psycopg
import pytest
import yaml

from factory_support import (
    all_finished,
    free_port,
    postgres_admin,
    postgres_url,
    redis_server,
    wait_for,
)

ROOT = Path(__file__).resolve().parents[1]


def _compose() -> dict:
    return yaml.safe_load((ROOT / "docker-compose.yml").read_text())


def _resolve(value: str, redis_address: str, database: str) -> str:
    """Compose's ${VAR:-default} substitution, then the service hosts mapped to this test's own
    servers: its Redis and its PostgreSQL database (never the machine's)."""
    value = re.sub(
        r"\$\{(\w+):-([^}]*)\}", lambda m: os.environ.get(m.group(1), m.group(2)), str(value)
    )
    value = re.sub(  # ${VAR:?message}: required; the test sets one
        r"\$\{(\w+):\?[^}]*\}", lambda m: os.environ.get(m.group(1), "compose-test-key"), value
    )
    value = value.replace("//redis:6379", f"//{redis_address}")
    if value.startswith("postgresql://mentalsim:mentalsim@postgres:5432/mentalsim"):
        return postgres_url(database, "mentalsim", "mentalsim")
    return value


@pytest.fixture
def redis_address(tmp_path):
    """host:port of this test's own Redis, standing in for the compose file's ``redis``."""
    with redis_server(tmp_path / "redis") as server:
        yield f"127.0.0.1:{server.port}"


def _service(
    name: str, tmp_path: Path, redis_address: str, database: str
) -> tuple[list[str], dict[str, str]]:
    service = _compose()["services"][name]
    env = dict(os.environ, MENTALSIM_VAR=str(tmp_path / "var"), MENTALSIM_HEARTBEAT="0.5")
    env.update({k: _resolve(v, redis_address, database) for k, v in service["environment"].items()})
    env["MENTALSIM_LOAD_THRESHOLD"] = "100"  # the test machine is busy with the test itself
    command = shlex.split(service["command"])
    assert command[0] == "mentalsim"
    return [sys.executable, "-m", "mentalsim.cli", *command[1:]], env


def _status(url: str) -> int | None:
    try:
        return httpx.get(url, timeout=2).status_code
    except httpx.HTTPError:
        return None


def test_compose_file_defines_the_factory_services_with_health_checks_and_grace():
    services = _compose()["services"]
    factory = {"redis", "postgres", "migrate", "worker", "trainer", "api", "dashboard"}
    assert factory <= set(services)
    assert "--appendonly yes" in services["redis"]["command"]
    for name in ("redis", "postgres", "worker", "api", "dashboard"):
        assert "healthcheck" in services[name]
    grace = services["worker"]["stop_grace_period"]
    hard_limit = int(services["worker"]["environment"]["MENTALSIM_TASK_HARD_LIMIT"])
    assert int(grace.rstrip("m")) * 60 > hard_limit
    assert services["migrate"]["restart"] == "no"


@pytest.fixture
def compose_database():
    """A new PostgreSQL database owned by the compose file's role (created if missing), in
    place of the compose file's ``mentalsim`` database; dropped afterwards."""
    name = f"mentalsim_compose_{uuid.uuid4().hex[:10]}"
    with psycopg.connect(postgres_admin(), autocommit=True) as admin:
        if not admin.execute("SELECT 1 FROM pg_roles WHERE rolname = 'mentalsim'").fetchone():
            admin.execute("CREATE ROLE mentalsim LOGIN PASSWORD 'mentalsim'")
        admin.execute(f'CREATE DATABASE "{name}" OWNER mentalsim')
    yield name
    with psycopg.connect(postgres_admin(), autocommit=True) as admin:
        admin.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


def test_compose_services_run_as_local_processes_and_plan_a_queued_scene(
    tmp_path, compose_database, redis_address
):
    migrate, env = _service("migrate", tmp_path, redis_address, compose_database)
    subprocess.run(migrate, env=env, check=True, capture_output=True, timeout=120)
    worker_command, worker_env = _service("worker", tmp_path, redis_address, compose_database)
    log = open(tmp_path / "worker.log", "wb")  # noqa: SIM115
    worker = subprocess.Popen(worker_command, env=worker_env, stdout=log, stderr=log)
    try:
        scene = str(ROOT / "examples" / "supermarket_scene.json")
        enqueue = [sys.executable, "-m", "mentalsim.cli", "enqueue", "--campaign", "compose"]
        subprocess.run(
            [*enqueue, "--scene", scene, "--repetitions", "2"],
            env=env, check=True, capture_output=True, timeout=120,
        )  # fmt: skip
        database = env["DATABASE_URL"].replace("postgresql://", "postgresql+psycopg://")
        wait_for(lambda: all_finished(database), 180, "the compose worker to plan the scene")
        status = subprocess.run(
            [sys.executable, "-m", "mentalsim.cli", "status", "--json"],
            env=env, check=True, capture_output=True, text=True, timeout=60,
        )  # fmt: skip
        assert '"done": 1' in status.stdout
        api_command, api_env = _service("api", tmp_path, redis_address, compose_database)
        api_env["MENTALSIM_API_PORT"] = str(port := free_port())  # the host side of 8000:8000
        api = subprocess.Popen(api_command, env=api_env, stdout=log, stderr=log)
        try:
            url = f"http://127.0.0.1:{port}"
            wait_for(lambda: _status(f"{url}/readyz") == 200, 60, "the compose API to be ready")
            with_key = {"X-API-Key": api_env["MENTALSIM_API_KEY"]}
            assert httpx.get(f"{url}/v1/campaigns/compose", timeout=10).status_code == 200
            assert httpx.post(f"{url}/v1/models/1/promote", timeout=10).status_code == 401
            assert httpx.post(f"{url}/v1/models/9/promote", headers=with_key).status_code == 404
        finally:
            api.terminate()
            api.wait(timeout=30)
        dashboard_command, dashboard_env = _service(
            "dashboard", tmp_path, redis_address, compose_database
        )
        dashboard_env["MENTALSIM_DASHBOARD_PORT"] = str(port := free_port())  # of 8001:8001
        dashboard = subprocess.Popen(dashboard_command, env=dashboard_env, stdout=log, stderr=log)
        try:
            url = f"http://127.0.0.1:{port}"
            wait_for(lambda: _status(f"{url}/api/healthz") == 200, 60, "the compose dashboard")
            factory = httpx.get(f"{url}/api/factory", timeout=10).json()
            assert factory["jobs"]["done"] == 1 and factory["queue_depth"] == 0
            table = httpx.get(f"{url}/api/campaigns/compose/table2", timeout=10).json()
            assert table["total"]["repetitions"] == 2
        finally:
            dashboard.terminate()
            dashboard.wait(timeout=30)
    finally:
        worker.terminate()
        worker.wait(timeout=60)
        log.close()
    assert worker.returncode == 0  # a warm shutdown on SIGTERM, as docker compose stop sends
