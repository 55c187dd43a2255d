"""docker-compose.yml on a real Docker engine: the whole stack in containers (issue 15).

One stack for the module, under a project name of its own, from the image that conftest.py
builds: Redis and PostgreSQL run from that image too (docker/), so no registry is needed.
It comes up with two workers, answers a scene through the API, and runs a small trained
campaign to its end while one worker container is killed mid-job; every sample is stored once.
``down -v`` removes it, volumes included, even when a test fails. Uses ``docker compose``
where Compose v2 is installed, else ``docker-compose``; without an engine the tests skip,
except on CI (``CI=true``) with docker on PATH, where they fail.
"""

from __future__ import annotations

import json
import os
import secrets
import subprocess
import time
import uuid

import httpx
import pytest

from docker_support import ROOT, compose_command
from factory_support import free_port, wait_for

SERVICES = ("redis", "postgres", "worker", "api", "dashboard", "trainer")
UP_TIMEOUT = 300  # seconds from `up` to every container healthy


class Stack:
    """One Compose project: its command line, environment and ports."""

    def __init__(self, image: str):
        self.project = f"mentalsim-test-{uuid.uuid4().hex[:8]}"
        self.compose = [*compose_command(), "-p", self.project, "-f", "docker-compose.yml"]
        self.key = secrets.token_hex(16)
        self.api_port, self.dashboard_port = free_port(), free_port()
        self.env = {
            **os.environ,
            "MENTALSIM_IMAGE": image,
            "MENTALSIM_API_KEY": self.key,
            "POSTGRES_PASSWORD": secrets.token_hex(8),
            "REDIS_PASSWORD": secrets.token_hex(8),
            "MENTALSIM_API_PORT": str(self.api_port),
            "MENTALSIM_DASHBOARD_PORT": str(self.dashboard_port),
            "MENTALSIM_HEALTH_INTERVAL": "2s",  # healthy within seconds, not 30 s
            "MENTALSIM_HEARTBEAT": "1",
            "MENTALSIM_STALE_AFTER": "8",  # a killed worker's job is requeued within seconds
            "MENTALSIM_LOAD_THRESHOLD": "100",  # the tests' own load must not pause the workers
            "TZ": "Europe/Berlin",
        }

    def run(self, *args: str, timeout: float = 120, check: bool = True):
        result = subprocess.run(
            [*self.compose, *args], cwd=ROOT, env=self.env, capture_output=True, text=True,
            timeout=timeout,
        )  # fmt: skip
        if check:
            assert result.returncode == 0, f"{' '.join(args)}: {result.stderr[-3000:]}"
        return result

    def containers(self, service: str) -> list[str]:
        return self.run("ps", "-q", service).stdout.split()

    def health(self) -> dict[str, str]:
        """Container id -> its state: the health status, or the run state without one."""
        ids = [c for s in SERVICES for c in self.containers(s)]
        out = subprocess.run(
            ["docker", "inspect", "-f", "{{.Id}} {{if .State.Health}}{{.State.Health.Status}}"
             "{{else}}{{.State.Status}}{{end}}", *ids],
            capture_output=True, text=True, timeout=60,
        ).stdout  # fmt: skip
        return dict(line.split() for line in out.splitlines())

    def sql(self, query: str) -> str:
        """One query's rows through psql in the postgres container (no port is published)."""
        return self.run(
            "exec", "-T", "-e", f"PGPASSWORD={self.env['POSTGRES_PASSWORD']}", "postgres",
            "psql", "-h", "127.0.0.1", "-U", "mentalsim", "-d", "mentalsim", "-tAc", query,
        ).stdout.strip()  # fmt: skip

    def logs(self) -> str:
        return self.run("logs", "--no-color", "--tail", "60", check=False).stdout[-8000:]


@pytest.fixture(scope="module")
def stack(image):
    """The stack up with two workers and every container healthy; ``down -v`` afterwards."""
    _, tag = image
    stack = Stack(tag)
    started = time.monotonic()
    try:
        stack.run("up", "-d", "--scale", "worker=2", timeout=UP_TIMEOUT)
        wait_for(
            lambda: len(h := stack.health()) == 7 and set(h.values()) == {"healthy"},
            UP_TIMEOUT, "every container of the stack to be healthy", every=1,
        )  # fmt: skip
        stack.up_seconds = time.monotonic() - started
        print(f"compose stack: up -> healthy in {stack.up_seconds:.0f} s")
        yield stack
    except BaseException:
        print(stack.logs())
        raise
    finally:
        stack.run("down", "-v", "-t", "5", timeout=300, check=False)


def test_the_stack_comes_up_healthy_with_two_workers_on_one_host(stack):
    assert len(stack.containers("worker")) == 2
    rows = stack.sql("SELECT host_id FROM workers WHERE state <> 'stopped'").split()
    assert len(rows) == 2 and len(set(rows)) == 1  # the kernel's boot id, shared by containers
    assert stack.sql("SHOW password_encryption") == "scram-sha-256"
    assert stack.sql("SELECT current_setting('TimeZone')") == "Europe/Berlin"  # TZ passed on


def test_compose_commands_work_without_the_secrets(stack):
    bare = {k: v for k, v in stack.env.items()
            if k not in ("MENTALSIM_API_KEY", "POSTGRES_PASSWORD", "REDIS_PASSWORD")}  # fmt: skip
    for command in (["ps"], ["logs", "--tail", "1"], ["config", "-q"]):
        result = subprocess.run([*stack.compose, *command], cwd=ROOT, env=bare,
                                capture_output=True, text=True, timeout=60)  # fmt: skip
        assert result.returncode == 0, result.stderr


def test_redis_and_postgres_refuse_clients_without_their_password(stack):
    redis = stack.run("exec", "-T", "redis", "sh", "-c", "unset REDISCLI_AUTH; redis-cli ping")
    assert "NOAUTH" in redis.stdout + redis.stderr, redis
    refused = stack.run(
        "exec", "-T", "-e", "PGPASSWORD=wrong", "postgres",
        "psql", "-h", "127.0.0.1", "-U", "mentalsim", "-d", "mentalsim", "-c", "SELECT 1",
        check=False,
    )  # fmt: skip
    assert refused.returncode != 0 and "password authentication failed" in refused.stderr


def test_the_api_answers_a_scene_and_the_dashboard_the_factory(stack):
    scene = json.loads((ROOT / "examples" / "logistics_scene.json").read_text())
    api = f"http://127.0.0.1:{stack.api_port}"
    answer = httpx.post(f"{api}/v1/sequence", json=scene, headers={"X-API-Key": stack.key},
                        timeout=120)  # fmt: skip
    assert answer.status_code == 200, answer.text
    assert sorted(answer.json()["sequence"]) == sorted(o["id"] for o in scene["objects"])
    assert httpx.post(f"{api}/v1/models/1/promote", timeout=10).status_code == 401  # no key
    factory = httpx.get(f"http://127.0.0.1:{stack.dashboard_port}/api/factory", timeout=30)
    assert factory.status_code == 200 and "jobs" in factory.json()


def test_the_flower_profile_monitors_the_broker(stack):
    port = free_port()
    stack.env["MENTALSIM_FLOWER_PORT"] = str(port)
    try:
        stack.run("--profile", "flower", "up", "-d", "flower", timeout=UP_TIMEOUT)  # as documented

        def answers() -> bool:
            try:
                return httpx.get(f"http://127.0.0.1:{port}/healthcheck", timeout=5).text == "OK"
            except httpx.TransportError:
                return False

        wait_for(answers, 120, "flower to answer", every=1)
    finally:
        stack.run("rm", "-f", "-s", "flower", check=False)


def test_a_trained_campaign_completes_while_a_worker_container_is_killed_mid_job(stack):
    api = f"http://127.0.0.1:{stack.api_port}"
    campaign = {"name": "killed", "scenario": "logistics", "initial": 3, "batch": 1,
                "max_scenes": 3, "variants": 2, "repetitions": 6}  # fmt: skip
    created = httpx.post(f"{api}/v1/campaigns", json=campaign, headers={"X-API-Key": stack.key},
                         timeout=60)  # fmt: skip
    assert created.status_code in (200, 201), created.text
    workers = {cid[:12]: cid for cid in stack.containers("worker")}  # hostname: container id

    def running_on_workers() -> list[str]:
        running = stack.sql("SELECT worker FROM jobs WHERE status = 'running'").split()
        hosts = {worker.split("@", 1)[-1].split(":", 1)[0] for worker in running}  # celery@host:pid
        return [workers[host] for host in sorted(hosts) if host in workers]

    def sibling_subtracted() -> float:
        """The most sibling CPU a working worker's gate left out of its other work (%)."""
        values = stack.sql(
            "SELECT host_cpu - own_cpu - other_cpu FROM workers WHERE state = 'working' "
            "AND own_cpu IS NOT NULL"
        ).split()
        return max(map(float, values), default=0.0)

    wait_for(lambda: len(running_on_workers()) == 2, 120, "both workers to run a job", every=0.5)
    # both containers busy: each gate counts the other's CPU as own work, not as other work
    wait_for(lambda: sibling_subtracted() > 10, 30, "a gate to leave its sibling out", every=0.5)
    victim = running_on_workers()[0]
    subprocess.run(["docker", "kill", victim], check=True, capture_output=True, timeout=60)

    def finished() -> bool:
        states = stack.sql("SELECT status FROM jobs").split()
        progress = httpx.get(f"{api}/v1/campaigns/killed", timeout=30).json()
        return bool(states) and set(states) == {"done"} and progress["state"]["finished"]

    wait_for(finished, 420, "the campaign to end after the kill", every=2)
    jobs = int(stack.sql("SELECT count(*) FROM jobs"))
    samples, unique = stack.sql(
        "SELECT count(*), count(DISTINCT (variant_id, repetition)) FROM samples"
    ).split("|")
    assert jobs >= 6 and int(samples) == int(unique) == jobs * 6  # each sample once
