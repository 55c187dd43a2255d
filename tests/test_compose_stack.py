"""docker-compose.yml on a real Docker engine: the whole stack in containers (issue 15).

One stack for the module, under a project name of its own, from the image that conftest.py
builds: Redis and PostgreSQL run from that image too (docker/), so no registry is needed. It
comes up with three workers and docker-compose.remote.yml's published ports, answers a scene
through the API, and then survives the faults of issue 15, each checked on a small campaign
whose every sample must be stored exactly once: PostgreSQL restarted (the API answers 503
meanwhile), Redis SIGKILLed and started again, a worker cut off the network for longer than
``MENTALSIM_STALE_AFTER``, a worker container killed mid-job. A second Compose project, standing
for another machine, runs a worker that joins through the published ports and plans a campaign
with a user object type (its calibration cached in its volume). ``down -v`` removes both
projects, volumes included, even when a test fails. Uses ``docker compose``
where Compose v2 is installed, else ``docker-compose``; without an engine the tests skip,
except on CI (``CI=true``) with docker on PATH, where they fail.
"""

from __future__ import annotations

import json
import os
import secrets
import socket
import statistics
import subprocess
import threading
import time
import uuid

import httpx
import pytest

from docker_support import ROOT, compose_command
from factory_support import free_port, wait_for

# serial: its load gates read the host's CPU: alone (scripts/test)
pytestmark = [pytest.mark.compose, pytest.mark.serial]

SERVICES = ("redis", "postgres", "worker", "api", "dashboard", "trainer")
FILES = ("docker-compose.yml", "docker-compose.remote.yml")  # the ports remote workers use
UP_TIMEOUT = 300  # seconds from `up` to every container healthy
DEFAULT_LOAD_THRESHOLD = 50  # % (MENTALSIM_LOAD_THRESHOLD); the stack runs with 100


class Stack:
    """One Compose project: its command line, environment and ports."""

    def __init__(self, image: str, project: str | None = None, files=FILES):
        self.project = project or f"mentalsim-test-{uuid.uuid4().hex[:8]}"
        self.compose = [*compose_command(), "-p", self.project]
        self.compose += [a for f in files for a in ("-f", f)]
        self.key = secrets.token_hex(16)
        self.api_port, self.dashboard_port = free_port(), free_port()
        self.db_port, self.redis_port = free_port(), free_port()
        self.env = {
            **os.environ,
            "MENTALSIM_IMAGE": image,
            "MENTALSIM_API_KEY": self.key,
            "POSTGRES_PASSWORD": secrets.token_hex(8),
            "REDIS_PASSWORD": secrets.token_hex(8),
            "MENTALSIM_API_PORT": str(self.api_port),
            "MENTALSIM_DASHBOARD_PORT": str(self.dashboard_port),
            "MENTALSIM_PUBLISH_DB_PORT": str(self.db_port),  # docker-compose.remote.yml
            "MENTALSIM_PUBLISH_REDIS_PORT": str(self.redis_port),
            "MENTALSIM_HEALTH_INTERVAL": "2s",  # healthy within seconds, not 30 s
            "MENTALSIM_HEARTBEAT": "1",
            "MENTALSIM_STALE_AFTER": "8",  # a killed worker's job is requeued within seconds
            "MENTALSIM_LOAD_THRESHOLD": "100",  # the tests' own load must not pause the workers
            "TZ": "Europe/Berlin",
        }

    def run(self, *args: str, timeout: float = 120, check: bool = True, stdin: str | None = None):
        result = subprocess.run(
            [*self.compose, *args], cwd=ROOT, env=self.env, capture_output=True, text=True,
            timeout=timeout, input=stdin,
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
        """One query's rows through psql in the postgres container."""
        return self.run(
            "exec", "-T", "-e", f"PGPASSWORD={self.env['POSTGRES_PASSWORD']}", "postgres",
            "psql", "-h", "127.0.0.1", "-U", "mentalsim", "-d", "mentalsim", "-tAc", query,
        ).stdout.strip()  # fmt: skip

    def enqueue(self, campaign: str, *options: str, scene: dict | None = None) -> None:
        """Queue a planning campaign's scenes from the api container (``mentalsim enqueue``):
        generated ones (``options``), or ``scene``."""
        command = f"mentalsim enqueue --campaign {campaign} {' '.join(options)}"
        if scene is not None:
            command = f"cat > /tmp/{campaign}.json && {command} --scene /tmp/{campaign}.json"
        self.run("exec", "-T", "api", "sh", "-c", command, stdin=scene and json.dumps(scene))

    def wait_until_planned(self, campaign: str, repetitions: int, timeout: float) -> int:
        """Wait until every job of ``campaign`` is done; assert each of its samples is stored
        exactly once. Returns the number of jobs."""
        of = f"JOIN campaigns c ON c.id = j.campaign_id WHERE c.name = '{campaign}'"

        def done() -> bool:
            failed = self.sql(f"SELECT j.error FROM jobs j {of} AND j.status = 'failed'")
            assert not failed, f"a job of campaign {campaign} failed: {failed}"
            jobs, finished = self.sql(
                f"SELECT count(*), count(*) FILTER (WHERE j.status = 'done') FROM jobs j {of}"
            ).split("|")
            return int(jobs) > 0 and jobs == finished

        wait_for(done, timeout, f"every job of campaign {campaign} to be done", every=1)
        jobs = int(self.sql(f"SELECT count(*) FROM jobs j {of}"))
        samples, unique = self.sql(
            "SELECT count(*), count(DISTINCT (s.variant_id, s.repetition)) "
            f"FROM samples s JOIN jobs j ON j.id = s.job_id {of}"
        ).split("|")
        assert int(samples) == int(unique) == jobs * repetitions  # each sample once
        return jobs

    def running_jobs(self, campaign: str) -> dict[int, str]:
        """Job id -> the container id of the worker running it, for ``campaign``'s jobs."""
        workers = {cid[:12]: cid for cid in self.containers("worker")}  # hostname: container
        rows = self.sql(
            "SELECT j.id, j.worker FROM jobs j JOIN campaigns c ON c.id = j.campaign_id "
            f"WHERE c.name = '{campaign}' AND j.status = 'running'"
        ).splitlines()
        running = {}
        for row in rows:
            job, worker = row.split("|")
            host = worker.split("@", 1)[-1].split(":", 1)[0]  # celery@host:pid
            if host in workers:
                running[int(job)] = workers[host]
        return running

    def logs(self) -> str:
        return self.run("logs", "--no-color", "--tail", "60", check=False).stdout[-8000:]


@pytest.fixture(scope="module")
def stack(image):
    """The stack up with three workers and every container healthy; ``down -v`` afterwards."""
    _, tag = image
    stack = Stack(tag)
    started = time.monotonic()
    try:
        stack.run("up", "-d", "--scale", "worker=3", timeout=UP_TIMEOUT)
        wait_for(
            lambda: len(h := stack.health()) == 8 and set(h.values()) == {"healthy"},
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


def test_the_stack_comes_up_healthy_with_three_workers_on_one_host(stack):
    assert len(stack.containers("worker")) == 3
    rows = stack.sql("SELECT host_id FROM workers WHERE state <> 'stopped'").split()
    assert len(rows) == 3 and len(set(rows)) == 1  # the kernel's boot id, shared by containers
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


def _host_address() -> str:
    """This machine's address on its default route: where other machines (here: another
    Compose project's network) reach the published ports."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.connect(("10.255.255.255", 1))  # no packet is sent
        return s.getsockname()[0]


def _crate_scene() -> dict:
    """The README's logistics scene with its barrel replaced by a user type, a crate."""
    scene = json.loads((ROOT / "examples" / "logistics_scene.json").read_text())
    scene["objects"] = [o for o in scene["objects"] if o["id"] != "barrel"] + [{
        "id": "crate", "type": "crate", "shape": "box", "size": [0.4, 0.3, 0.3], "mass": 4.0,
        "position": [3.4, 0.35, 0.31], "orientation": [0, 0, 0, 1]}]  # fmt: skip
    return scene


def test_the_api_answers_503_not_500_while_postgres_restarts(stack):
    api = f"http://127.0.0.1:{stack.api_port}"
    answers: list[int] = []
    done = threading.Event()

    def poll() -> None:
        while not done.is_set():
            try:
                answers.append(httpx.get(f"{api}/v1/campaigns", timeout=30).status_code)
            except httpx.TransportError:  # no answer at all: a failure, as a 500 is
                answers.append(0)
            time.sleep(0.05)

    poller = threading.Thread(target=poll)
    poller.start()
    try:
        stack.run("restart", "-t", "5", "postgres")
        wait_for(lambda: answers and answers[-1] == 200 and 503 in answers, 120,
                 "the API to answer 200 again after 503s", every=0.5)  # fmt: skip
    finally:
        done.set()
        poller.join()
    assert set(answers) == {200, 503}, answers  # the next test's campaign: the workers too
    dashboard = f"http://127.0.0.1:{stack.dashboard_port}/api/factory"
    wait_for(lambda: httpx.get(dashboard, timeout=30).status_code == 200, 60,
             "the dashboard to answer again", every=0.5)  # fmt: skip


def test_a_sigkilled_redis_started_again_loses_no_job(stack):
    stack.enqueue("redis-kill", "--scenes", "3", "--variants", "1", "--repetitions", "3")
    (redis,) = stack.containers("redis")
    subprocess.run(["docker", "kill", "-s", "KILL", redis], check=True, capture_output=True,
                   timeout=60)  # fmt: skip
    subprocess.run(["docker", "start", redis], check=True, capture_output=True, timeout=60)
    assert stack.wait_until_planned("redis-kill", 3, 300) == 3


def test_a_worker_cut_off_longer_than_stale_after_stores_no_duplicate(stack):
    stack.enqueue("cut-off", "--scenes", "2", "--variants", "1", "--repetitions", "8")
    running = wait_for(lambda: len(r := stack.running_jobs("cut-off")) == 2 and r, 120,
                       "two workers to run a job of the campaign", every=0.5)  # fmt: skip
    job, victim = next(iter(running.items()))
    network = f"{stack.project}_default"
    subprocess.run(["docker", "network", "disconnect", network, victim], check=True,
                   capture_output=True, timeout=60)  # fmt: skip
    taken_over = f"SELECT count(*) FROM jobs WHERE id = {job} AND attempts > 1"
    try:  # the other worker finds the job stale (8 s without a heartbeat) and plans it again
        wait_for(lambda: stack.sql(taken_over) != "0", 120,
                 "the cut-off worker's job to run elsewhere", every=0.5)  # fmt: skip
    finally:
        subprocess.run(["docker", "network", "connect", network, victim], check=True,
                       capture_output=True, timeout=60)  # fmt: skip
    assert stack.wait_until_planned("cut-off", 8, 300) == 2
    working = (
        f"SELECT count(*) FROM workers WHERE name LIKE '%{victim[:12]}%' AND state = 'working'"
    )
    wait_for(lambda: stack.sql(working) != "0", 120, "the cut-off worker to work again", every=1)


def test_a_worker_of_another_machine_plans_a_user_object_type(stack):
    """The other machine: a second Compose project on a network of its own that reaches the
    factory only through the published, password-protected ports."""
    remote = Stack(stack.env["MENTALSIM_IMAGE"], project=f"{stack.project}-remote",
                   files=("docker-compose.yml",))  # fmt: skip
    host = _host_address()
    remote.env.update({
        key: stack.env[key] for key in ("POSTGRES_PASSWORD", "REDIS_PASSWORD", "MENTALSIM_API_KEY")
    } | {
        "MENTALSIM_DB_HOST": host, "MENTALSIM_DB_PORT": str(stack.db_port),
        "MENTALSIM_REDIS_HOST": host, "MENTALSIM_REDIS_PORT": str(stack.redis_port),
    })  # fmt: skip
    stack.run("stop", "-t", "30", "worker")  # only the other machine's worker plans
    try:
        remote.run("up", "-d", "--no-deps", "worker", timeout=UP_TIMEOUT)
        (worker,) = remote.containers("worker")
        joined = (
            f"SELECT count(*) FROM workers WHERE name LIKE '%{worker[:12]}%' AND state = 'working'"
        )
        wait_for(lambda: stack.sql(joined) != "0", 120, "the remote worker to join", every=1)
        stack.enqueue("crate", "--repetitions", "4", scene=_crate_scene())
        assert stack.wait_until_planned("crate", 4, 300) == 1
        planned_by = stack.sql("SELECT j.worker FROM jobs j JOIN campaigns c ON c.id = "
                               "j.campaign_id WHERE c.name = 'crate'")  # fmt: skip
        assert worker[:12] in planned_by
        cached = remote.run(
            "exec", "-T", "worker", "grep", "-rl", '"crate"', "/home/mentalsim/cache"
        )
        assert cached.stdout.strip(), "no calibration of the user type in the cache volume"
    finally:
        remote.run("down", "-v", "-t", "5", timeout=300, check=False)
        stack.run("start", "worker")


def test_a_trained_campaign_completes_while_a_worker_container_is_killed_mid_job(stack):
    api = f"http://127.0.0.1:{stack.api_port}"
    campaign = {"name": "killed", "scenario": "logistics", "initial": 3, "batch": 1,
                "max_scenes": 3, "variants": 2, "repetitions": 6}  # fmt: skip
    created = httpx.post(f"{api}/v1/campaigns", json=campaign, headers={"X-API-Key": stack.key},
                         timeout=60)  # fmt: skip
    assert created.status_code in (200, 201), created.text

    def running_on_workers() -> list[str]:
        return sorted(set(stack.running_jobs("killed").values()))

    def sibling_subtracted() -> float:
        """The most sibling CPU a working worker's gate left out of its other work (%)."""
        values = stack.sql(
            "SELECT host_cpu - own_cpu - other_cpu FROM workers WHERE state = 'working' "
            "AND own_cpu IS NOT NULL"
        ).split()
        return max(map(float, values), default=0.0)

    wait_for(lambda: len(running_on_workers()) >= 2, 120, "two workers to run a job", every=0.5)
    # two containers busy: each gate counts the other's CPU as own work, not as other work
    wait_for(lambda: sibling_subtracted() > 10, 30, "a gate to leave its sibling out", every=0.5)
    busy = "SELECT other_cpu FROM workers WHERE state = 'working' AND own_cpu > 20"
    seen = []  # what the busy workers' gates took for other work (%)
    deadline = time.monotonic() + 30  # a slow machine's workers may be between heartbeats
    while len(seen) < 4 and time.monotonic() < deadline:
        seen += map(float, stack.sql(busy).split())
        time.sleep(0.5)
    assert seen and statistics.median(seen) < DEFAULT_LOAD_THRESHOLD, seen  # would not pause
    victim = running_on_workers()[0]
    subprocess.run(["docker", "kill", victim], check=True, capture_output=True, timeout=60)

    def finished() -> bool:
        return httpx.get(f"{api}/v1/campaigns/killed", timeout=30).json()["state"]["finished"]

    wait_for(finished, 420, "the campaign to end after the kill", every=2)
    assert stack.wait_until_planned("killed", 6, 60) >= 6  # each sample once
