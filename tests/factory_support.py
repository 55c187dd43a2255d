"""Real parts for the factory tests: a Redis of their own, fresh databases, worker processes."""

from __future__ import annotations

import functools
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
import uuid
from contextlib import contextmanager
from pathlib import Path
from urllib.parse import urlsplit, urlunsplit

import psycopg
from sqlalchemy import select

from mentalsim.factory.broker import RedisServer
from mentalsim.factory.storage import Job, make_engine, make_sessions, migrate

LOCAL_POSTGRES = "postgresql://postgres@127.0.0.1:5432/postgres"


@functools.cache
def postgres_admin() -> str:
    """An admin URL of a real PostgreSQL: the machine's at 127.0.0.1:5432 (as on CI), else one
    started for this test session from the ``pgserver`` wheel (a machine with nothing set up)."""
    try:
        psycopg.connect(LOCAL_POSTGRES, connect_timeout=3).close()
        return LOCAL_POSTGRES
    except psycopg.OperationalError:
        import pgserver

        server = pgserver.get_server(tempfile.mkdtemp(prefix="mentalsim-pg-"), cleanup_mode="stop")
        return server.get_uri()


def postgres_url(database: str, user: str = "postgres", password: str = "") -> str:
    """A URL of ``database`` on the server of :func:`postgres_admin`."""
    parts = urlsplit(postgres_admin())
    host = parts.netloc.rsplit("@", 1)[-1]
    credentials = f"{user}:{password}" if password else user
    return urlunsplit((parts.scheme, f"{credentials}@{host}", f"/{database}", parts.query, ""))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextmanager
def redis_server(data_dir: Path):
    server = RedisServer(f"redis://127.0.0.1:{free_port()}/0", data_dir)
    with server:
        yield server


@contextmanager
def fresh_database(kind: str, tmp_path: Path):
    """A migrated, empty database: SQLite in ``tmp_path`` or a new PostgreSQL database."""
    if kind == "sqlite":
        url = f"sqlite:///{tmp_path / 'factory.db'}"
        migrate(url, shipped_champions=False)
        yield url
        return
    name = f"mentalsim_test_{uuid.uuid4().hex[:10]}"
    with psycopg.connect(postgres_admin(), autocommit=True) as admin:
        admin.execute(f'CREATE DATABASE "{name}"')
    url = postgres_url(name).replace("postgresql://", "postgresql+psycopg://", 1)
    try:
        migrate(url, shipped_champions=False)
        yield url
    finally:
        with psycopg.connect(postgres_admin(), autocommit=True) as admin:
            admin.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


def factory_env(database_url: str, redis_url: str, var: Path, **extra: str) -> dict[str, str]:
    """Environment of a factory process: short heartbeats so failures show up in seconds."""
    env = dict(os.environ)
    env.update(
        DATABASE_URL=database_url,
        REDIS_URL=redis_url,
        MENTALSIM_VAR=str(var),
        MENTALSIM_HEARTBEAT="0.5",
        MENTALSIM_STALE_AFTER="4",
        MENTALSIM_LOAD_THRESHOLD="100",  # never pause for load unless a test asks for it
        MENTALSIM_MAX_ATTEMPTS="3",
        MENTALSIM_API_PORT=str(free_port()),  # `mentalsim up` serves the API on a free port
        MENTALSIM_DASHBOARD_PORT=str(free_port()),  # and the dashboard
    )
    env.update(extra)
    return env


def up_env(tmp_path: Path) -> dict[str, str]:
    """Environment of a `mentalsim up` on the embedded defaults, in ``tmp_path``: its own Redis
    port, SQLite under ``var/``, an API and a dashboard on free ports, short heartbeats, no load
    pauses."""
    env = {k: v for k, v in os.environ.items() if k not in ("DATABASE_URL", "REDIS_URL")}
    env.update(
        MENTALSIM_VAR=str(tmp_path / "var"),
        REDIS_URL=f"redis://127.0.0.1:{free_port()}/0",
        MENTALSIM_HEARTBEAT="0.5",
        MENTALSIM_LOAD_THRESHOLD="100",
        MENTALSIM_API_PORT=str(free_port()),
        MENTALSIM_DASHBOARD_PORT=str(free_port()),
    )
    return env


class WorkerProcess:
    """A ``mentalsim worker`` (a Celery worker) in its own process group."""

    def __init__(self, env: dict[str, str], log: Path, concurrency: int = 1):
        self.log = open(log, "ab")  # noqa: SIM115 - closed in stop()
        self.process = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "mentalsim.app.cli.main",
                "worker",
                "--concurrency",
                str(concurrency),
            ],
            env=env,
            stdout=self.log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )

    @property
    def pid(self) -> int:
        return self.process.pid

    def kill(self) -> None:
        """SIGKILL the whole worker: main process and pool processes."""
        os.killpg(self.process.pid, signal.SIGKILL)
        self.process.wait()

    def stop(self) -> None:
        if self.process.poll() is None:
            os.killpg(self.process.pid, signal.SIGTERM)
            try:
                self.process.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.kill()
        self.log.close()


def wait_for(condition, timeout: float, what: str, every: float = 0.2):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(every)
    raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")


def job_states(database_url: str) -> dict[int, tuple[str, int, str | None]]:
    """Job id -> (status, attempts, worker)."""
    engine = make_engine(database_url)
    try:
        with make_sessions(engine)() as session:
            rows = session.execute(select(Job.id, Job.status, Job.attempts, Job.worker)).all()
    finally:
        engine.dispose()
    return {r.id: (r.status, r.attempts, r.worker) for r in rows}


def all_finished(database_url: str) -> bool:
    states = job_states(database_url)
    return bool(states) and all(s in ("done", "failed") for s, _, _ in states.values())


def plan_here(sessions, spec, groups) -> None:
    """Store a campaign's base scenes (each a list of variants) and plan every job in this
    process, as a worker would (``factory.execute_job``)."""
    from mentalsim.factory.jobs import enqueue_scenes, execute_job, get_or_create_campaign

    with sessions.begin() as session:
        jobs = enqueue_scenes(session, get_or_create_campaign(session, spec), groups)
    for job in jobs:
        execute_job(sessions, job, worker="test", max_attempts=1, heartbeat=60, stale_after=60)


def run_campaign_here(sessions, spec) -> None:
    """Create a trained campaign and run it to its end in this process: every queued job
    planned as a worker would, and the trainer's loop ticked (``campaigns.tick``) as the
    trainer service does, so every batch is retrained and gated."""
    from mentalsim.factory.campaigns import create_campaign, pending_work, tick
    from mentalsim.factory.jobs import execute_job

    create_campaign(sessions, spec, send=None)
    while True:
        with sessions() as session:
            queued = session.scalars(select(Job.id).where(Job.status == "queued")).all()
        for job in queued:
            execute_job(sessions, job, worker="test", max_attempts=1, heartbeat=60, stale_after=60)
        tick(sessions, send=None)
        with sessions() as session:
            if not pending_work(session):
                return
