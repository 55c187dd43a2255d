"""``mentalsim soak``: a seeded chaos soak of the real factory (issue 14).

:class:`SoakFactory` starts, under one directory, a fresh PostgreSQL (the ``pgserver`` wheel),
a Redis with its append-only file, two workers (the second reaches Redis through a
:class:`Proxy` the soak controls) and the trainer, and runs a trained logistics campaign
(discard policy) sized from the minutes (:func:`campaign_spec`). Meanwhile :func:`schedule`
draws faults and their times from the seed, one at a time: SIGKILL or SIGSTOP (longer than
``MENTALSIM_STALE_AFTER``) of a worker, SIGKILL of the trainer while a ``trainings`` row of it
is running, SIGKILL of Redis, a PostgreSQL stop, a worker's Redis connection cut. Every killed
process is started again after 1-5 s. Then the factory drains and :func:`check_invariants`
checks what the factory promises, on the database alone.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import warnings
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from sqlalchemy import func, select, update
from sqlalchemy.exc import SQLAlchemyError
from sqlalchemy.orm import Session, sessionmaker

from mentalsim import errors
from mentalsim.errors import MentalsimError
from mentalsim.factory import storage
from mentalsim.factory.jobs import CampaignSpec
from mentalsim.factory.storage import (
    Campaign,
    Evaluation,
    Job,
    JobStatus,
    Model,
    Sample,
    Scene,
    Training,
    TrainingStatus,
    campaign_variants,
)

KINDS = ("worker_kill", "worker_stop", "trainer_kill", "redis_kill", "postgres_restart",
         "redis_block")  # fmt: skip
#: How often each kind is drawn after the first round, which has every kind once.
WEIGHTS = (0.25, 0.15, 0.2, 0.15, 0.1, 0.15)
LABELS = {
    "worker_kill": "worker SIGKILL (process group)",
    "worker_stop": "worker SIGSTOP beyond stale, SIGCONT",
    "trainer_kill_training": "trainer SIGKILL mid-training",
    "trainer_kill_idle": "trainer SIGKILL idle",
    "redis_kill": "Redis SIGKILL, restarted",
    "postgres_restart": "PostgreSQL stopped, started",
    "redis_block": "worker's Redis connection blocked",
}
FAULTS_PER_MINUTE = 1.1
CAMPAIGN = "soak"
VARIANTS = 2
REPETITIONS = 6
#: Jobs (one variant, REPETITIONS plans) two workers finish per minute under the faults,
#: about what 4-minute soaks on 2 shared cores measured (37; docs/benchmarks.md, "Chaos soak"):
#: sizes the campaign so that the workers plan through most of the fault phase.
JOBS_PER_MINUTE = 30.0
PLANNING_SHARE = 0.8  # of the fault phase; the rest leaves time to train the last batches
PROXIED = 1  # the worker that reaches Redis through the proxy
_STOP_GRACE = 30.0  # seconds the processes get to stop at the end before they are killed
_RESTART_AFTER = 2.0  # seconds before a process that exited on its own is started again
_STALL = 120.0  # seconds without a job or an evaluation changing that end the drain early


class SoakError(MentalsimError):
    """The soak cannot run as asked."""


@dataclass(frozen=True)
class Timing:
    """The factory's heartbeat and staleness limit, and the trainer's pause before storing."""

    heartbeat: float
    stale_after: float
    train_pause: float

    @classmethod
    def of(cls, minutes: float) -> Timing:
        """Short soaks detect faults in seconds; long ones use the manual fault run's values."""
        return cls(1.0, 6.0, 3.0) if minutes < 10 else cls(2.0, 20.0, 5.0)


@dataclass(frozen=True)
class Fault:
    """One fault: when (seconds after the start), which kind, on which worker (worker faults),
    and how long (a pause, a block, or the time a killed process stays down)."""

    at: float
    kind: str
    target: int
    seconds: float


def parse_minutes(text: str) -> float:
    try:
        minutes = float(text)
    except ValueError:
        raise SoakError(f"--minutes must be a number of minutes, got {text!r}") from None
    if not 0 < minutes < math.inf:
        raise SoakError(f"--minutes must be positive, got {text!r}")
    return minutes


def schedule(minutes: float, rng: np.random.Generator, timing: Timing) -> list[Fault]:
    """The faults of a soak: about :data:`FAULTS_PER_MINUTE` a minute, at least one of each
    kind (the first round is every kind in a random order); each at a random time in the first
    half of its slot, after a warm-up in which the workers take their first jobs."""
    total = minutes * 60
    count = max(len(KINDS), math.ceil(minutes * FAULTS_PER_MINUTE))
    kinds = [str(k) for k in rng.permutation(KINDS)]
    kinds += [str(k) for k in rng.choice(KINDS, size=count - len(KINDS), p=WEIGHTS)]
    warmup = min(30.0, max(8.0, 0.1 * total))
    slot = (total - warmup) / count
    faults = []
    for number, kind in enumerate(kinds):
        at = warmup + slot * (number + rng.uniform(0, 0.5))
        if kind == "worker_stop":  # long enough for the other worker's reaper to requeue
            seconds = timing.stale_after + 2 * timing.heartbeat + rng.uniform(1, 3)
        elif kind == "redis_block":
            seconds = rng.uniform(3, 6)
        else:
            seconds = rng.uniform(1, 5)  # down before the restart
        target = PROXIED if kind == "redis_block" else int(rng.integers(2))
        faults.append(Fault(round(at, 1), kind, target, round(float(seconds), 1)))
    return faults


def campaign_spec(minutes: float, seed: int) -> CampaignSpec:
    """A trained logistics campaign (discard policy) that two workers plan within about
    :data:`PLANNING_SHARE` of the minutes, faults included, in batches of 3 scenes (6 in
    long soaks, so the trainer keeps up)."""
    batch = 3 if minutes < 10 else 6
    scenes = JOBS_PER_MINUTE * minutes * PLANNING_SHARE / VARIANTS
    batches = max(3, 1 + round((scenes - 3) / batch))
    return CampaignSpec(
        name=CAMPAIGN, scenario="logistics", object_set=[], variants=VARIANTS,
        repetitions=REPETITIONS, seed=seed, initial=3, batch=batch,
        max_scenes=3 + (batches - 1) * batch, rejected_samples="discard", pair_weights="none",
    )  # fmt: skip


class Service:
    """A ``mentalsim worker`` or ``trainer`` process in its own process group."""

    def __init__(self, name: str, command: list[str], env: dict[str, str], log: Path):
        self.name, self.command, self.env, self.log = name, command, env, log
        self.process: subprocess.Popen | None = None

    def start(self) -> None:
        with open(self.log, "ab") as log:
            self.process = subprocess.Popen(
                self.command, env=self.env, stdout=log, stderr=subprocess.STDOUT,
                start_new_session=True,
            )  # fmt: skip

    @property
    def pid(self) -> int:
        return self.process.pid

    def signal(self, number: int) -> None:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(self.process.pid, number)

    def kill(self) -> None:
        """SIGKILL the whole group: the main process and a worker's pool processes."""
        self.signal(signal.SIGKILL)
        self.process.wait()

    def exited(self) -> bool:
        return self.process.poll() is not None

    def terminate(self) -> None:
        """SIGTERM, after a SIGCONT in case it is stopped: a worker finishes its job first."""
        if self.process is not None and not self.exited():
            self.signal(signal.SIGCONT)
            self.signal(signal.SIGTERM)

    def finish(self, grace: float) -> None:
        """Wait up to ``grace`` seconds for a terminated process, then SIGKILL what is left
        of its group."""
        if self.process is None:
            return
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.process.wait(timeout=grace)
        self.kill()


class Proxy:
    """A TCP proxy from a local port to Redis. :meth:`block` cuts its connections and, until
    :meth:`unblock`, accepts new ones only to close them: a broker that is unreachable."""

    def __init__(self, upstream_port: int):
        self.upstream = upstream_port
        self.server = socket.create_server(("127.0.0.1", 0))
        self.server.settimeout(0.2)
        self.port = self.server.getsockname()[1]
        self.blocked, self.closed = threading.Event(), threading.Event()
        self.lock, self.open, self.cut = threading.Lock(), set(), 0
        self.thread = threading.Thread(target=self._accept, daemon=True, name="soak-proxy")
        self.thread.start()

    def _accept(self) -> None:
        while not self.closed.is_set():
            try:
                client, _ = self.server.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            if self.blocked.is_set():
                client.close()
                continue
            try:
                upstream = socket.create_connection(("127.0.0.1", self.upstream), timeout=2)
            except OSError:  # Redis is down: as a refused connection
                client.close()
                continue
            client.settimeout(None)
            upstream.settimeout(None)
            with self.lock:
                self.open |= {client, upstream}
            for source, sink in ((client, upstream), (upstream, client)):
                threading.Thread(target=self._pump, args=(source, sink), daemon=True).start()

    def _pump(self, source: socket.socket, sink: socket.socket) -> None:
        try:
            while data := source.recv(65536):
                sink.sendall(data)
        except OSError:
            pass
        self._close(source, sink)

    def _close(self, *sockets: socket.socket) -> None:
        with self.lock:
            self.open -= set(sockets)
        for s in sockets:
            with contextlib.suppress(OSError):
                s.shutdown(socket.SHUT_RDWR)  # wakes the pump reading it
            s.close()

    def block(self) -> int:
        """Cut every connection and refuse new ones; returns how many connections were cut."""
        self.blocked.set()
        with self.lock:
            sockets = list(self.open)
        self._close(*sockets)
        self.cut += len(sockets) // 2
        return len(sockets) // 2

    def unblock(self) -> None:
        self.blocked.clear()

    def close(self) -> None:
        self.closed.set()
        self.thread.join()
        self.server.close()
        self.block()


class Postgres:
    """A fresh PostgreSQL of the ``pgserver`` wheel in ``data_dir``, on a Unix socket."""

    def __init__(self, data_dir: Path):
        try:
            with warnings.catch_warnings():  # platformdirs warns of a missing XDG_RUNTIME_DIR
                warnings.simplefilter("ignore")
                import pgserver
                from pgserver._commands import pg_ctl
        except ImportError:
            raise SoakError("the soak needs the pgserver wheel: pip install pgserver") from None
        self.pg_ctl = pg_ctl
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            self.server = pgserver.get_server(data_dir, cleanup_mode="stop")
        self.socket_dir = self.server.get_postmaster_info().socket_dir
        self.url = self.server.get_uri().replace("postgresql://", "postgresql+psycopg://", 1)

    def _ctl(self, *args: str) -> None:
        self.pg_ctl(["-w", *args], pgdata=self.server.pgdata, user=self.server.system_user,
                    timeout=120)  # fmt: skip

    def stop(self) -> None:
        """A fast shutdown: open transactions are rolled back, clients disconnected."""
        self._ctl("-m", "fast", "stop")

    def start(self) -> None:
        self._ctl("-o", '-h ""', "-o", f"-k {self.socket_dir}", "-l", str(self.server.log),
                  "start")  # fmt: skip

    def close(self) -> None:
        """Stop the server here: pgserver's own clean-up stops only the postmaster it started,
        not one started again after a restart; it only drops its handle."""
        with contextlib.suppress(subprocess.CalledProcessError):  # stopped already
            self.stop()
        self.server.cleanup_mode = None
        self.server.cleanup()


def _env(database_url: str, redis_url: str, var: Path, timing: Timing) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k != "MENTALSIM_WINDOW"}  # never paused
    env.update(
        DATABASE_URL=database_url,
        REDIS_URL=redis_url,
        MENTALSIM_VAR=str(var),
        MENTALSIM_HEARTBEAT=str(timing.heartbeat),
        MENTALSIM_STALE_AFTER=str(timing.stale_after),
        MENTALSIM_TRAIN_PAUSE=str(timing.train_pause),
        MENTALSIM_MAX_ATTEMPTS="3",
        # two single-process workers on one machine count each other as outside load
        MENTALSIM_LOAD_THRESHOLD="100",
    )
    return env


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class SoakFactory:
    """PostgreSQL, Redis, the proxy, two workers and the trainer, everything under ``out``."""

    def __init__(self, out: Path, timing: Timing):
        self.out, self.timing = out, timing
        self.logs = out / "logs"
        self.postgres: Postgres | None = None
        self.redis = None
        self.proxy: Proxy | None = None
        self.services: list[Service] = []
        self.engine = None
        self.sessions: sessionmaker | None = None

    def start(self) -> SoakFactory:
        from mentalsim.factory.broker import RedisServer
        from mentalsim.factory.storage import make_engine, make_sessions, migrate

        self.logs.mkdir(parents=True)
        self.postgres = Postgres(self.out / "postgres")
        # no shipped champions: the campaign's own models are promoted and rejected
        migrate(self.postgres.url, shipped_champions=False)
        port = _free_port()
        self.redis = RedisServer(f"redis://127.0.0.1:{port}/0", self.out / "redis").start()
        self.proxy = Proxy(port)
        self.env = _env(self.postgres.url, self.redis.url, self.out / "var", self.timing)
        proxied = dict(self.env, REDIS_URL=f"redis://127.0.0.1:{self.proxy.port}/0")
        cli = [sys.executable, "-m", "mentalsim.app.cli.main"]
        for number in range(2):
            env = proxied if number == PROXIED else self.env
            command = [*cli, "worker", "--concurrency", "1"]
            log = self.logs / f"worker-{number}.log"
            self.services.append(Service(f"worker-{number}", command, env, log))
        self.services.append(
            Service("trainer", [*cli, "trainer"], self.env, self.logs / "trainer.log")
        )
        self.engine = make_engine(self.postgres.url)
        self.sessions = make_sessions(self.engine)
        return self

    @property
    def workers(self) -> list[Service]:
        return self.services[:2]

    @property
    def trainer(self) -> Service:
        return self.services[2]

    def create_campaign(self, spec: CampaignSpec) -> None:

        from mentalsim.factory.campaigns import create_campaign
        from mentalsim.factory.queue import sender
        from mentalsim.factory.settings import load_settings

        create_campaign(self.sessions, spec, send=sender(load_settings(
            self.env)))  # fmt: skip

    def stop_services(self) -> None:
        for service in self.services:
            service.terminate()
        deadline = time.monotonic() + _STOP_GRACE
        for service in self.services:
            service.finish(max(0.1, deadline - time.monotonic()))
        if self.proxy is not None:
            self.proxy.close()
            self.proxy = None

    def stop(self) -> None:
        self.stop_services()
        if self.engine is not None:
            self.engine.dispose()
        if self.redis is not None:
            self.redis.stop()
        if self.postgres is not None:
            self.postgres.close()

    def __enter__(self) -> SoakFactory:
        try:
            return self.start()
        except BaseException:
            self.stop()
            raise

    def __exit__(self, *exc) -> None:
        self.stop()


@dataclass
class Event:
    """A fault as it was injected: ``label`` is a key of :data:`LABELS`."""

    at: float
    label: str
    target: str
    seconds: float
    note: str = ""


@dataclass
class Injector:
    """Injects the faults one after the other, restarts what exits on its own, reports."""

    factory: SoakFactory
    say: Any  # one line of progress
    start: float = field(default_factory=time.monotonic)
    events: list[Event] = field(default_factory=list)
    exits: list[dict[str, Any]] = field(default_factory=list)
    down: set[str] = field(default_factory=set)
    crashed: dict[str, float] = field(default_factory=dict)

    def elapsed(self) -> float:
        return time.monotonic() - self.start

    def watch(self) -> None:
        """Start again, after :data:`_RESTART_AFTER`, a process that exited although no fault
        killed it (a worker that starts while PostgreSQL is down); each exit is reported."""
        for service in self.factory.services:
            if service.name in self.down or not service.exited():
                continue
            exited = self.crashed.get(service.name)
            if exited is None:
                code = service.process.returncode
                self.crashed[service.name] = self.elapsed()
                self.exits.append({"at": round(self.elapsed(), 1), "process": service.name,
                                   "returncode": code})  # fmt: skip
                self.say(f"{service.name} exited on its own ({code}); starting it again")
            elif self.elapsed() - exited >= _RESTART_AFTER:
                del self.crashed[service.name]
                service.start()

    def wait_until(self, moment: float, tick=None) -> None:
        while self.elapsed() < moment:
            self.watch()
            if tick is not None:
                tick()
            time.sleep(min(0.2, max(0.0, moment - self.elapsed())))

    def pause(self, seconds: float, tick=None) -> None:
        self.wait_until(self.elapsed() + seconds, tick)

    def inject(self, fault: Fault, until: float, tick=None) -> Event:
        """Run one fault to its end (the process back up); a trainer kill waits up to
        ``until`` for a training of the running trainer."""
        at = round(self.elapsed(), 1)
        method = getattr(self, f"_{fault.kind}")
        event = method(fault, until, tick)
        event.at = at
        self.events.append(event)
        self.say(f"+{at:.0f} s {LABELS[event.label]}: {event.target}"
                 f"{' (' + event.note + ')' if event.note else ''}")  # fmt: skip
        return event

    def _restart(self, service: Service, seconds: float, tick) -> None:
        self.down.add(service.name)
        service.kill()
        self.pause(seconds, tick)
        service.start()
        self.down.discard(service.name)

    def _worker_kill(self, fault: Fault, until: float, tick) -> Event:
        worker = self.factory.workers[fault.target]
        busy = self._running_jobs(worker.pid)
        self._restart(worker, fault.seconds, tick)
        note = f"{busy} running job(s)" if busy is not None else "jobs unknown"
        return Event(0, "worker_kill", worker.name, fault.seconds, note)

    def _worker_stop(self, fault: Fault, until: float, tick) -> Event:
        worker = self.factory.workers[fault.target]
        busy = self._running_jobs(worker.pid)
        worker.signal(signal.SIGSTOP)
        self.pause(fault.seconds, tick)
        worker.signal(signal.SIGCONT)
        note = f"{busy} running job(s)" if busy is not None else "jobs unknown"
        return Event(0, "worker_stop", worker.name, fault.seconds, note)

    def _trainer_kill(self, fault: Fault, until: float, tick) -> Event:
        trainer = self.factory.trainer
        training = None
        while training is None and self.elapsed() < until:
            training = self._training(trainer.pid)
            if training is None:
                self.pause(0.2, tick)
        self._restart(trainer, fault.seconds, tick)
        if training is None:
            return Event(0, "trainer_kill_idle", trainer.name, fault.seconds)
        return Event(0, "trainer_kill_training", trainer.name, fault.seconds,
                     f"training batch {training}")  # fmt: skip

    def _redis_kill(self, fault: Fault, until: float, tick) -> Event:
        self.factory.redis.kill()
        self.pause(fault.seconds, tick)
        self.factory.redis.start()
        return Event(0, "redis_kill", "redis", fault.seconds)

    def _postgres_restart(self, fault: Fault, until: float, tick) -> Event:
        self.factory.postgres.stop()
        self.pause(fault.seconds, tick)
        self.factory.postgres.start()
        return Event(0, "postgres_restart", "postgres", fault.seconds)

    def _redis_block(self, fault: Fault, until: float, tick) -> Event:
        cut = self.factory.proxy.block()
        self.pause(fault.seconds, tick)
        self.factory.proxy.unblock()
        worker = self.factory.workers[fault.target].name
        return Event(0, "redis_block", worker, fault.seconds, f"{cut} connection(s) cut")

    def _query(self, statement):
        try:
            with self.factory.sessions() as session:
                return session.scalar(statement)
        except SQLAlchemyError:  # PostgreSQL restarting: not known now
            return None

    def _running_jobs(self, pid: int) -> int | None:
        return self._query(select(func.count()).where(
            Job.status == JobStatus.RUNNING, Job.worker.like(f"worker-{pid}@%")))  # fmt: skip

    def _training(self, pid: int) -> int | None:
        """The batch the trainer process ``pid`` is training now, if any: a ``running`` row of
        it whose batch has no evaluation yet (a row a database outage left ``running`` is not
        a training going on)."""
        evaluated = select(Evaluation.id).where(
            Evaluation.campaign_id == Training.campaign_id, Evaluation.batch == Training.batch
        )
        return self._query(select(Training.batch).where(
            Training.status == TrainingStatus.RUNNING, Training.trainer.like(f"%:{pid}"),
            ~evaluated.exists()
        ).limit(1))  # fmt: skip


def _progress(sessions: sessionmaker) -> tuple[bool, tuple[int, ...]] | None:
    """Whether every job is terminal and every batch evaluated, and what changes while the
    factory makes progress (jobs by state, evaluations); None: the database does not answer."""
    from mentalsim.factory.campaigns import pending_work

    try:
        with sessions() as session:
            states = dict(
                session.execute(select(Job.status, func.count()).group_by(Job.status)).all()
            )
            evaluations = session.scalar(select(func.count()).select_from(Evaluation))
            unfinished = states.get(JobStatus.QUEUED, 0) + states.get(JobStatus.RUNNING, 0)
            finished = unfinished == 0 and not pending_work(session)
    except SQLAlchemyError:
        return None
    counted = (JobStatus.QUEUED, JobStatus.RUNNING, JobStatus.DONE)
    return finished, (*(states.get(k, 0) for k in counted), evaluations)


def _drain(injector: Injector, sessions: sessionmaker, bound: float, stall: float) -> str:
    """Wait until the campaign is finished (``finished``), nothing changed for ``stall``
    seconds (``stalled``) or ``bound`` seconds passed (``timed out``)."""
    start = last_change = time.monotonic()
    seen = None
    while time.monotonic() - start < bound:
        state = _progress(sessions)
        if state is not None:
            finished, signature = state
            if finished:
                return "finished"
            if signature != seen:
                seen, last_change = signature, time.monotonic()
            elif time.monotonic() - last_change >= stall:
                return "stalled"
        injector.watch()
        time.sleep(1.0)
    return "timed out"


def _job_counts(sessions: sessionmaker) -> dict[str, int]:
    try:
        with sessions() as session:
            return dict(
                session.execute(select(Job.status, func.count()).group_by(Job.status)).all()
            )
    except SQLAlchemyError:
        return {}


@dataclass(frozen=True)
class Invariant:
    name: str
    held: bool
    detail: str


def check_invariants(sessions: sessionmaker, campaign_name: str) -> list[Invariant]:
    """The factory's promises after a soak, read from the database."""
    from mentalsim.factory.campaigns import find_campaign

    with sessions() as session:
        campaign = find_campaign(session, campaign_name)
        return [
            _stored_once(session, campaign),
            _jobs_terminal(session, campaign),
            _one_champion(session, campaign),
            _rejected_left_out(session, campaign),
            _curve_complete(session, campaign),
        ]


def exit_status(invariants: list[Invariant]) -> int:
    """0 if every invariant held, 1 on any violation."""
    return 0 if all(i.held for i in invariants) else 1


def _variants_of(campaign: Campaign):
    return campaign_variants(campaign.id, storage.Variant.id)


def _stored_once(session: Session, campaign: Campaign) -> Invariant:
    repetitions = int(campaign.params["repetitions"])
    mine = Sample.variant_id.in_(_variants_of(campaign))
    total = session.scalar(select(func.count()).where(mine))
    twice = session.scalar(select(func.count()).select_from(
        select(Sample.variant_id).where(mine).group_by(Sample.variant_id, Sample.repetition)
        .having(func.count() > 1).subquery()))  # fmt: skip
    outside = session.scalar(select(func.count()).where(
        mine, (Sample.repetition < 0) | (Sample.repetition >= repetitions)))  # fmt: skip
    stray = session.scalar(select(func.count()).select_from(Sample).join(
        Job, Job.variant_id == Sample.variant_id).where(
        mine, (Job.status != JobStatus.DONE) | (Job.id != Sample.job_id)))  # fmt: skip
    done = [Job.campaign_id == campaign.id, Job.status == JobStatus.DONE]
    jobs = session.scalar(select(func.count()).where(*done))
    no_samples = session.scalar(select(func.count()).where(
        *done, ~select(Sample.id).where(Sample.variant_id == Job.variant_id).exists()))  # fmt: skip
    features = storage.Features.variant_id
    no_features = session.scalar(select(func.count()).where(
        *done, ~select(features).where(features == Job.variant_id).exists()))  # fmt: skip
    problems = {
        "stored twice": twice,
        f"outside repetitions 0-{repetitions - 1}": outside,
        "not of their variant's done job": stray,
        "done jobs without samples": no_samples,
        "done jobs without features": no_features,
    }
    found = [f"{n} {what}" for what, n in problems.items() if n]
    detail = f"{total} samples of {jobs} done jobs"
    detail += ": " + "; ".join(found) if found else ", none twice, each with its features"
    return Invariant("every (variant, repetition) stored exactly once", not found, detail)


def _scene_errors() -> tuple[str, ...]:
    """Prefixes of a failed job's error that blame the scene (a MentalsimError raised while
    planning it, stored as ``Name: message``)."""
    names, todo = [], [errors.MentalsimError]
    while todo:
        kind = todo.pop()
        names.append(f"{kind.__name__}:")
        todo.extend(kind.__subclasses__())
    return tuple(names)


def _jobs_terminal(session: Session, campaign: Campaign) -> Invariant:
    rows = session.execute(select(Job.id, Job.status, Job.error).where(
        Job.campaign_id == campaign.id).order_by(Job.id)).all()  # fmt: skip
    states = Counter(r.status for r in rows)
    open_ = sum(n for s, n in states.items() if s not in (JobStatus.DONE, JobStatus.FAILED))
    scene = _scene_errors()
    lost = [
        r for r in rows if r.status == JobStatus.FAILED and not (r.error or "").startswith(scene)
    ]
    detail = f"{len(rows) - open_} of {len(rows)} jobs terminal: " + ", ".join(
        f"{n} {s}" for s, n in sorted(states.items())
    )
    for r in lost[:3]:
        detail += f"; job {r.id} of a valid scene failed: {r.error}"
    if len(lost) > 3:
        detail += f"; and {len(lost) - 3} more"
    return Invariant("every job terminal, none of a valid scene failed",
                     bool(rows) and not open_ and not lost, detail)  # fmt: skip


def _one_champion(session: Session, campaign: Campaign) -> Invariant:
    from mentalsim.scene import object_set_key

    keys = set(session.scalars(select(Model.object_set).distinct()))
    keys.add(object_set_key(campaign.object_set))
    found = {
        key: list(
            session.scalars(
                select(Model.version).where(
                    Model.object_set == key, Model.status == storage.ModelStatus.CHAMPION
                )
            )
        )  # fmt: skip
        for key in sorted(keys)
    }
    detail = "; ".join(
        f"{key}: " + (", ".join(f"v{v}" for v in versions) if versions else "none")
        for key, versions in found.items()
    )
    held = all(len(v) == 1 for v in found.values())
    return Invariant("exactly one champion per object set", held, detail)


def _rejected_left_out(session: Session, campaign: Campaign) -> Invariant:
    """Every sample of a batch whose model the gate rejected is marked rejected, and the
    training set of every later model (its ``training_set`` digest) is reproduced without
    them: the loader is run again, in a transaction rolled back, with exactly the batches
    rejected before that model's batch marked."""
    from mentalsim.factory.training import Policy

    name = "no sample of a rejected batch in a later training set"
    policy = Policy.of(campaign.params)
    if policy.rejected_samples != "discard":
        return Invariant(name, True, f"not applicable: the campaign's policy is "
                         f"{policy.rejected_samples}")  # fmt: skip
    evaluations = session.scalars(select(Evaluation).where(Evaluation.campaign_id == campaign.id))
    rejected = sorted(e.batch for e in evaluations if not e.promoted and e.model_version)
    of_batch = _variants_of(campaign)
    unmarked = session.scalar(select(func.count()).where(
        Sample.variant_id.in_(of_batch.where(Scene.batch.in_(rejected))),
        Sample.rejected.is_(False)))  # fmt: skip
    overmarked = session.scalar(select(func.count()).where(
        Sample.variant_id.in_(of_batch.where(Scene.batch.not_in(rejected))),
        Sample.rejected.is_(True)))  # fmt: skip
    models = session.scalars(select(Model).where(Model.campaign_id == campaign.id)
                             .order_by(Model.version)).all()  # fmt: skip
    later = [m for m in models if rejected and m.metrics.get("batch", -1) > rejected[0]]
    leaked, unknown = [], []
    for model in later:
        batch = model.metrics["batch"]
        used = _rejected_trained_on(session, campaign, model, [b for b in rejected if b < batch])
        if used is None:
            unknown.append(f"v{model.version} (batch {batch})")
        elif used:
            leaked.append(f"v{model.version} (batch {batch}) trained on batch(es) {used}")
    found = []
    if unmarked:
        found.append(f"{unmarked} samples of rejected batches not marked rejected")
    if overmarked:
        found.append(f"{overmarked} samples of other batches marked rejected")
    found += leaked
    if unknown:
        found.append(f"training sets of {', '.join(unknown)} not reproducible")
    if not rejected:
        detail = "no batch was rejected (nothing to leave out)"
    else:
        detail = (f"rejected batches {_ranges(rejected)}; {len(later)} later model(s) checked"
                  + (": " + "; ".join(found) if found else ", none trained on them"))  # fmt: skip
    return Invariant(name, not found, detail)


def _rejected_trained_on(session: Session, campaign: Campaign, model: Model,
                         before: list[int]) -> list[int] | None:  # fmt: skip
    """Which of the batches rejected ``before`` the model's batch its training set holds:
    none (it is reproduced without them), one of them, or all; None if it is not reproduced
    by any of these."""
    from mentalsim.factory.training import Policy

    batch, recorded = model.metrics["batch"], model.metrics.get("training_set")
    policy = Policy.of(campaign.params)
    guesses = [before] + [[b for b in before if b != r] for r in before] + [[]]
    for marked in guesses:
        if _training_set(session, campaign, batch, marked, policy) == recorded:
            return [b for b in before if b not in marked]
    return None


def _training_set(session: Session, campaign: Campaign, batch: int, rejected: list[int],
                  policy) -> str:  # fmt: skip
    """The digest of the training set of ``batch`` with exactly ``rejected``'s samples
    marked; the marks are rolled back."""
    from mentalsim.factory.training import load_campaign_data, training_set_key

    upto = _variants_of(campaign).where(Scene.batch <= batch)
    try:
        session.execute(update(Sample).where(Sample.variant_id.in_(upto)).values(rejected=False))
        session.execute(update(Sample).where(Sample.variant_id.in_(
            upto.where(Scene.batch.in_(rejected)))).values(rejected=True))  # fmt: skip
        data = load_campaign_data(session, campaign.id, up_to_batch=batch)
        return training_set_key(data, policy.pair_weights)
    finally:
        session.rollback()


def _curve_complete(session: Session, campaign: Campaign) -> Invariant:
    from mentalsim.factory.campaigns import batch_count, learning_curve

    total = batch_count(campaign.params)
    batches = [e["batch"] for e in learning_curve(session, campaign.name)["evaluations"]]
    missing = sorted(set(range(total)) - set(batches))
    detail = f"{len(batches)} evaluation(s) for {total} batches"
    if missing:
        detail += f"; batch(es) {_ranges(missing)} not evaluated"
    if len(set(batches)) != len(batches):
        detail += "; a batch evaluated twice"
    return Invariant("the learning curve has one evaluation per batch",
                     batches == list(range(total)), detail)  # fmt: skip


def _ranges(numbers: list[int]) -> str:
    """[1, 2, 3, 7] -> "1-3, 7"."""
    runs: list[list[int]] = []
    for n in numbers:
        if runs and n == runs[-1][-1] + 1:
            runs[-1].append(n)
        else:
            runs.append([n])
    return ", ".join(f"{r[0]}-{r[-1]}" if len(r) > 1 else f"{r[0]}" for r in runs)


def _out_dir(out: str | None) -> Path:
    if out is None:
        return Path(tempfile.mkdtemp(prefix="mentalsim-soak-"))
    path = Path(out).absolute()
    if path.exists() and (not path.is_dir() or any(path.iterdir())):
        raise SoakError(f"--out {out}: must be a new or an empty directory")
    path.mkdir(parents=True, exist_ok=True)
    return path


def run_soak(minutes: float, seed: int, out: str | None, *, progress: bool) -> dict[str, Any]:
    """Start the factory under ``out``, run the campaign with the seed's faults, drain, stop
    everything, check the invariants; returns the report (also written to ``out/soak.json``)."""
    from tqdm import tqdm

    directory = _out_dir(out)
    rng = np.random.default_rng(seed)
    timing = Timing.of(minutes)
    faults = schedule(minutes, rng, timing)
    spec = campaign_spec(minutes, seed)
    bar = tqdm(total=round(minutes, 2), unit="min", desc="soak", disable=not progress,
               bar_format="{desc}: {n:.1f}/{total:.1f} min |{bar}| {postfix}")  # fmt: skip

    def say(line: str) -> None:
        (bar.write if progress else print)(f"soak: {line}", file=sys.stderr)

    say(f"{len(faults)} faults from seed {seed}; factory under {directory}")
    started = time.monotonic()
    with SoakFactory(directory, timing) as factory:
        factory.create_campaign(spec)
        for service in factory.services:
            service.start()
        injector = Injector(factory, say)
        counts: Counter = Counter()
        jobs = {"polled": -math.inf, "text": ""}

        def tick() -> None:
            if not progress:
                return
            if time.monotonic() - jobs["polled"] >= 5:  # the database, every 5 s
                states = _job_counts(factory.sessions)
                jobs["polled"] = time.monotonic()
                done = states.get(JobStatus.DONE, 0)
                jobs["text"] = f", jobs done {done}/{sum(states.values())}"
            bar.n = round(min(injector.elapsed() / 60, minutes), 2)
            bar.set_postfix_str(f"faults {sum(counts.values())}/{len(faults)}{jobs['text']}")

        for number, fault in enumerate(faults):
            injector.wait_until(fault.at, tick)
            until = faults[number + 1].at if number + 1 < len(faults) else minutes * 60
            counts[injector.inject(fault, until, tick).label] += 1
        injector.wait_until(minutes * 60, tick)
        bar.close()
        fault_seconds = injector.elapsed()
        bound, stall = max(300.0, minutes * 60), max(_STALL, 10 * timing.stale_after)
        say(f"faults done after {fault_seconds:.0f} s; draining (at most {bound:.0f} s, "
            f"or {stall:.0f} s without progress)")  # fmt: skip
        drained = _drain(injector, factory.sessions, bound, stall)
        drain_seconds = injector.elapsed() - fault_seconds
        say(f"drain {drained} after {drain_seconds:.0f} s")
        factory.stop_services()
        invariants = check_invariants(factory.sessions, CAMPAIGN)
        with factory.sessions() as session:  # every process is stopped: none is training
            left = session.scalars(
                select(Training.batch).where(Training.status == TrainingStatus.RUNNING)
            )
            left_running = sorted(left)
    report = {
        "minutes": minutes,
        "seed": seed,
        "out": str(directory),
        "settings": asdict(timing),
        "campaign": asdict(spec),
        "faults": [{"kind": LABELS[k], "count": counts[k]} for k in LABELS],
        "fault_count": sum(counts.values()),
        "fault_log": [asdict(e) for e in injector.events],
        "exited_on_their_own": injector.exits,
        "trainings_left_running": left_running,
        "drain": drained,
        "seconds": {
            "faults": round(fault_seconds, 1),
            "drain": round(drain_seconds, 1),
            "total": round(time.monotonic() - started, 1),
        },  # fmt: skip
        "invariants": [asdict(i) for i in invariants],
        "ok": exit_status(invariants) == 0,
    }
    (directory / "soak.json").write_text(json.dumps(report, indent=2) + "\n")
    return report


def format_report(report: dict[str, Any]) -> str:
    """The faults (kind, count) and the invariants (name, held/broken, detail) as tables."""
    lines = [f"chaos soak: {report['minutes']:g} min, seed {report['seed']}, "
             f"{report['seconds']['total']:.0f} s in all (drain {report['drain']} after "
             f"{report['seconds']['drain']:.0f} s); logs in {report['out']}", "",
             f"{'fault':<40} {'count':>5}"]  # fmt: skip
    lines += [f"{f['kind']:<40} {f['count']:>5}" for f in report["faults"]]
    lines += [f"{'total':<40} {report['fault_count']:>5}"]
    for e in report["exited_on_their_own"]:
        lines.append(f"(+{e['at']:.0f} s {e['process']} exited on its own: {e['returncode']})")
    if report["trainings_left_running"]:
        lines.append(
            f"(trainings rows left 'running', of batches {report['trainings_left_running']})"
        )
    lines += ["", f"{'invariant':<55} {'result':<7} detail"]
    for i in report["invariants"]:
        result = "held" if i["held"] else "BROKEN"
        lines.append(f"{i['name']:<55} {result:<7} {i['detail']}")
    return "\n".join(lines)


def run_command(minutes: str, seed: int, out: str | None, *, as_json: bool) -> int:
    """``mentalsim soak``: 0 if every invariant held, 1 on a violation. SIGTERM stops the
    soak as Ctrl-C does: everything it started is stopped."""
    minutes = parse_minutes(minutes)

    def interrupt(*_):
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, interrupt)
    try:
        report = run_soak(minutes, seed, out, progress=sys.stderr.isatty())
    finally:
        signal.signal(signal.SIGTERM, previous)
    print(json.dumps(report, indent=2) if as_json else format_report(report))
    return 0 if report["ok"] else 1
