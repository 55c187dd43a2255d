"""docker-compose.yml, run without Docker: every service's command as a local process.

tests/test_compose_stack.py runs the stack in containers on a real engine; here the compose
file is read, hosts are mapped to 127.0.0.1, and each of our services runs with its own
command and environment against the machine's real Redis (127.0.0.1:6379) and PostgreSQL
(127.0.0.1:5432): those stand in for the redis and postgres services. On a machine without
them the test starts a real Redis and PostgreSQL of its own and maps the service hosts to
those instead.
"""

from __future__ import annotations

import os
import re
import shlex
import socket
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path
from urllib.parse import parse_qs, urlsplit, urlunsplit

import httpx
import psycopg
import pytest
import yaml

from factory_support import (
    all_finished,
    free_port,
    fresh_database,
    postgres_admin,
    postgres_url,
    redis_server,
    wait_for,
)

pytestmark = pytest.mark.integration  # the compose services as local processes

ROOT = Path(__file__).resolve().parents[1]


def _compose() -> dict:
    return yaml.safe_load((ROOT / "docker-compose.yml").read_text())


def _resolve(value: str, redis_address: str, database: str) -> str:
    """Compose's ${VAR:-default} and ${VAR} substitution, then the service hosts mapped to this
    test's own servers: its Redis and its PostgreSQL database (never the machine's)."""
    value = re.sub(
        r"\$\{(\w+)(?::-([^}]*))?\}",
        lambda m: os.environ.get(m.group(1), m.group(2) or ""),
        str(value),
    )
    value = re.sub(r"//[^@/]*@redis:6379", f"//{redis_address}", value)
    if re.match(r"postgresql://mentalsim:[^@]*@postgres:5432/mentalsim$", value):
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
    env = dict(os.environ, MENTALSIM_VAR=str(tmp_path / "var"))
    env.update({
        k: _resolve(v, redis_address, database).replace("/home/mentalsim/var", env["MENTALSIM_VAR"])
        for k, v in service["environment"].items()
    })  # fmt: skip
    env["MENTALSIM_HEARTBEAT"] = "0.5"
    env["MENTALSIM_API_KEY"] = env.get("MENTALSIM_API_KEY") or "compose-test-key-0123456789"  # .env
    command = shlex.split(service["command"])
    assert command[0] == "mentalsim"
    return [sys.executable, "-m", "mentalsim.app.cli.main", *command[1:]], env


def _status(url: str) -> int | None:
    try:
        return httpx.get(url, timeout=2).status_code
    except httpx.HTTPError:
        return None


def test_compose_file_defines_the_factory_services_with_health_checks_and_grace():
    services = _compose()["services"]
    factory = {"redis", "postgres", "migrate", "worker", "trainer", "api", "dashboard"}
    assert factory <= set(services)
    assert services["redis"]["command"] == "mentalsim-redis"  # append-only, requirepass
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
        enqueue = [
            sys.executable,
            "-m",
            "mentalsim.app.cli.main",
            "enqueue",
            "--campaign",
            "compose",
        ]
        subprocess.run(
            [*enqueue, "--scene", scene, "--repetitions", "2"],
            env=env, check=True, capture_output=True, timeout=120,
        )  # fmt: skip
        database = env["DATABASE_URL"].replace("postgresql://", "postgresql+psycopg://")
        wait_for(lambda: all_finished(database), 180, "the compose worker to plan the scene")
        status = subprocess.run(
            [sys.executable, "-m", "mentalsim.app.cli.main", "status", "--json"],
            env=env, check=True, capture_output=True, text=True, timeout=60,
        )  # fmt: skip
        assert '"done": 1' in status.stdout
        alive = Path(worker_env["MENTALSIM_ALIVE_FILE"])  # the container's healthcheck reads it
        assert time.time() - alive.stat().st_mtime < 5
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


def _cli(*args: str, env: dict[str, str], timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "mentalsim.app.cli.main", *args],
        env=env, capture_output=True, text=True, timeout=timeout,
    )  # fmt: skip


def test_the_api_refuses_to_start_without_a_key_when_compose_requires_one(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "MENTALSIM_API_KEY"}
    env.update(MENTALSIM_API_KEY_REQUIRED="1", MENTALSIM_VAR=str(tmp_path / "var"))
    result = _cli("api", env=env, timeout=60)
    assert result.returncode == 2
    assert result.stderr.count("\n") == 1 and "Traceback" not in result.stderr
    assert "MENTALSIM_API_KEY is not set" in result.stderr
    assert not (tmp_path / "var" / "api-key").exists()  # no key nobody knows


def _connector(url: str):
    """A function that opens a new connection to the PostgreSQL server of ``url``: over TCP,
    or over its Unix socket (``?host=/dir``, as the pgserver wheel's server listens)."""
    parts = urlsplit(url)
    if parts.hostname:
        return lambda: socket.create_connection((parts.hostname, parts.port or 5432))
    directory = Path(parse_qs(parts.query)["host"][0])
    (path,) = [p for p in directory.glob(".s.PGSQL.*") if p.suffix != ".lock"]

    def connect() -> socket.socket:
        unix = socket.socket(socket.AF_UNIX)
        unix.connect(str(path))
        return unix

    return connect


def _forward(listener: socket.socket, connect) -> None:
    """Accept connections on ``listener`` and pipe each to a new ``connect()``, both ways."""

    def pipe(source: socket.socket, sink: socket.socket) -> None:
        with source, sink:
            while data := source.recv(65536):
                sink.sendall(data)

    while True:
        try:
            client, _ = listener.accept()
        except OSError:  # the listener was closed
            return
        server = connect()
        for a, b in ((client, server), (server, client)):
            threading.Thread(target=pipe, args=(a, b.dup()), daemon=True).start()


def test_migrate_wait_retries_until_the_database_answers(tmp_path):
    """The compose file's ``mentalsim migrate --wait``: a database that answers only after a
    few seconds (a proxy to the real PostgreSQL that opens late) is migrated, not refused."""
    with fresh_database("postgresql", tmp_path) as url:
        real = urlsplit(url)
        port = free_port()
        late = urlunsplit((real.scheme, f"{real.username}@127.0.0.1:{port}", real.path, "", ""))
        migrate = subprocess.Popen(
            [sys.executable, "-m", "mentalsim.app.cli.main", "migrate", "--wait", "60"],
            env=dict(os.environ, DATABASE_URL=late), stdout=subprocess.PIPE,
            stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        time.sleep(3)  # it finds nothing on the port meanwhile
        assert migrate.poll() is None
        with socket.create_server(("127.0.0.1", port)) as listener:
            threading.Thread(target=_forward, args=(listener, _connector(url)), daemon=True).start()
            out, err = migrate.communicate(timeout=120)
        assert migrate.returncode == 0, err
        assert "is at the newest schema" in out


def test_migrate_wait_gives_up_with_one_line_naming_the_database(tmp_path):
    env = dict(os.environ, DATABASE_URL=f"postgresql://u:secret@127.0.0.1:{free_port()}/x")
    started = time.monotonic()
    result = _cli("migrate", "--wait", "2", env=env)
    assert result.returncode == 2 and time.monotonic() - started >= 2
    assert result.stderr.count("\n") == 1 and "Traceback" not in result.stderr
    assert "did not answer within 2 s" in result.stderr and "secret" not in result.stderr


def test_compose_env_writes_random_secrets_once(tmp_path):
    script = ROOT / "scripts" / "compose-env"
    first, second = tmp_path / "a.env", tmp_path / "b.env"
    for path in (first, second):
        subprocess.run([str(script), str(path)], check=True, capture_output=True, timeout=60)
    one, two = (dict(line.split("=", 1) for line in p.read_text().splitlines()
                     if line and not line.startswith("#")) for p in (first, second))  # fmt: skip
    for name in ("MENTALSIM_API_KEY", "POSTGRES_PASSWORD", "REDIS_PASSWORD"):
        assert one[name] != two[name] and re.fullmatch(r"[0-9a-f]{32,}", one[name])
    assert one["TZ"]
    assert first.stat().st_mode & 0o777 == 0o600
    before = first.read_text()
    subprocess.run([str(script), str(first)], check=True, capture_output=True, timeout=60)
    assert first.read_text() == before  # an existing .env is left alone
