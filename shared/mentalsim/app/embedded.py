"""``mentalsim up``: the whole factory on one machine, nothing to install but the README's set-up.

Starts a real Redis locally (unless ``REDIS_URL`` points elsewhere or one already answers),
brings the database (SQLite in ``var/`` by default) to the newest schema, starts one worker
process per core, prints where to look and a live progress line, and stops everything cleanly
on Ctrl-C. Queued work survives a restart: it lives in the jobs table and in Redis's
append-only file.
"""

from __future__ import annotations

import ctypes
import os
import signal
import subprocess
import sys
import time
from functools import partial
from urllib.parse import urlparse

from mentalsim.factory.broker import RedisServer
from mentalsim.factory.settings import Settings, redacted
from mentalsim.factory.storage import JobStatus, WorkerStatus, make_engine, make_sessions, migrate

_STOP_GRACE = 15.0  # seconds a worker gets to finish its shutdown before it is killed
_LINE_EVERY = 10.0  # seconds between progress lines when stderr is not a terminal
_PR_SET_PDEATHSIG = 1  # prctl(2)
_STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)  # Ctrl-C, kill, closed terminal


def worker_command(concurrency: int, name: str = "worker") -> list[str]:
    """The command of one worker service process (what ``mentalsim worker`` runs)."""
    return [
        sys.executable, "-m", "celery", "-A", "mentalsim_worker.app", "worker",
        "--concurrency", str(concurrency), "--pool", "prefork",
        "--hostname", f"{name}-{os.getpid()}@%h", "--loglevel", "INFO",
    ]  # fmt: skip


def trainer_command() -> list[str]:
    """The command of the trainer service process (what ``mentalsim trainer`` runs)."""
    return [sys.executable, "-m", "mentalsim_trainer"]


def api_command() -> list[str]:
    """The command of the API service process (what ``mentalsim api`` runs)."""
    return [sys.executable, "-m", "mentalsim_api"]


def dashboard_command() -> list[str]:
    """The command of the dashboard service process (what ``mentalsim dashboard`` runs)."""
    return [sys.executable, "-m", "mentalsim_dashboard"]


def dashboard_url(settings: Settings) -> str:
    """Where the dashboard answers (``MENTALSIM_DASHBOARD_HOST`` / ``_PORT``)."""
    host = settings.dashboard_host
    return f"http://{'127.0.0.1' if host == '0.0.0.0' else host}:{settings.dashboard_port}"


def open_browser(url: str) -> bool:
    """Open ``url`` in a browser, only for a person at a terminal with a display: never in a
    headless run (no TTY, or no DISPLAY / WAYLAND_DISPLAY on Linux) or a test."""
    import webbrowser

    if not sys.stdout.isatty():
        return False
    if sys.platform.startswith("linux") and not (
        os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
    ):
        return False
    try:
        webbrowser.get()
    except webbrowser.Error:
        return False
    return webbrowser.open(url)


def die_with_parent(death_signal: int = signal.SIGTERM) -> None:
    """``preexec_fn`` of the factory's processes: on Linux the child gets ``death_signal`` when
    the thread that started it ends, however its process dies (SIGKILL, a crash), so nothing
    is left running without its ``mentalsim up``. Elsewhere it does nothing."""
    if not sys.platform.startswith("linux"):
        return
    parent = os.getppid()
    ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, death_signal)
    if os.getppid() != parent:  # the parent died before the call: it will never be signalled
        os._exit(1)


def _local(url: str) -> bool:
    return urlparse(url).hostname in ("127.0.0.1", "localhost")


class Factory:
    """The processes of the embedded factory (use as a context manager)."""

    def __init__(
        self,
        settings: Settings,
        *,
        workers: int,
        env: dict[str, str] | None = None,
        trainer: bool = True,
        api: bool = False,
        dashboard: bool = False,
    ):
        self.settings = settings
        self.workers = workers
        self.trainer = trainer  # also run the trainer service (trained campaigns, Algorithm 4)
        self.api = api  # also serve the API
        self.dashboard = dashboard  # also serve the dashboard
        self.env = dict(os.environ) if env is None else env  # of the service processes
        self.redis: RedisServer | None = None
        self.processes: list[subprocess.Popen] = []
        self._logs: list = []
        self.logs = settings.var_dir / "logs"

    def _spawn(self, name: str, command: list[str], death_signal=signal.SIGTERM) -> None:
        log = open(self.logs / f"{name}.log", "ab")  # noqa: SIM115 - closed in stop()
        self._logs.append(log)
        self.processes.append(
            subprocess.Popen(
                command,
                stdout=log,
                stderr=subprocess.STDOUT,
                start_new_session=True,  # its own process group: stopped as a whole
                preexec_fn=partial(die_with_parent, death_signal),
                env=self.env,
            )
        )

    def start(self) -> Factory:
        self.logs.mkdir(parents=True, exist_ok=True)
        redis = RedisServer(self.settings.redis_url, self.settings.var_dir / "redis")
        if _local(self.settings.redis_url) and not redis.ping():
            self.redis = redis.start(preexec_fn=die_with_parent)
        migrate(self.settings.database_url)
        # SIGKILL: a worker's warm shutdown would retry its broker forever once the Redis
        # beside it is gone too; its running jobs are requeued (acks late, the reaper)
        self._spawn("worker", worker_command(self.workers), death_signal=signal.SIGKILL)
        if self.trainer:
            self._spawn("trainer", trainer_command())
        if self.api:
            self._spawn("api", api_command())
        if self.dashboard:
            self._spawn("dashboard", dashboard_command())
        return self

    def stop(self) -> None:
        for process in self.processes:
            if process.poll() is None:
                os.killpg(process.pid, signal.SIGTERM)
        deadline = time.monotonic() + _STOP_GRACE
        for process in self.processes:
            try:
                process.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                os.killpg(process.pid, signal.SIGKILL)  # running jobs are requeued (acks late)
                process.wait()
        self.processes.clear()
        if self.redis is not None:
            self.redis.stop()
            self.redis = None
        for log in self._logs:
            log.close()
        self._logs.clear()

    def alive(self) -> bool:
        return all(p.poll() is None for p in self.processes)

    def __enter__(self) -> Factory:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


def run_up(settings: Settings, *, workers: int, until_done: bool = False, on_start=None) -> int:
    """Run the factory in the foreground until Ctrl-C (or, with ``until_done``, no work left).

    ``on_start`` is called once the broker and database are up (e.g. to enqueue a demo).
    """
    from tqdm import tqdm

    from mentalsim.factory.campaigns import pending_work
    from mentalsim.factory.jobs import status_summary

    print(f"mentalsim factory: database {redacted(settings.database_url)}")
    print(f"                   broker   {redacted(settings.redis_url)}")
    print(f"                   logs     {settings.var_dir / 'logs'}")
    api = f"http://{settings.api_host}:{settings.api_port}"
    print(f"                   API      {api} (docs /docs, key in var/api-key)")
    dashboard = dashboard_url(settings)
    print(f"                   dashboard {dashboard}  <- open this in a browser")
    print(
        f"                   {workers} worker process(es) and the trainer; Ctrl-C stops everything"
    )
    sessions = make_sessions(make_engine(settings.database_url))
    stop = {"now": False}

    def _stop(*_):
        stop["now"] = True

    # Ctrl-C and SIGTERM only set the flag: no KeyboardInterrupt that a library on the loop's
    # path could swallow, and the loop ends within a second, wherever it was
    previous = {number: signal.signal(number, _stop) for number in _STOP_SIGNALS}
    with Factory(settings, workers=workers, api=True, dashboard=True) as factory:
        if on_start is not None:
            on_start()
        open_browser(dashboard)
        bar = tqdm(desc="jobs", unit="job", dynamic_ncols=True, disable=not sys.stderr.isatty())
        last_line = 0.0
        try:
            while not stop["now"]:
                with sessions() as session:
                    summary = status_summary(session, stale_after=settings.stale_after)
                    training = until_done and pending_work(session)
                jobs = summary["jobs"]
                total = sum(jobs.values())
                states = ",".join(
                    w["state"] for w in summary["workers"] if w["state"] != WorkerStatus.STOPPED
                )
                done, failed = jobs[JobStatus.DONE], jobs[JobStatus.FAILED]
                line = (
                    f"done {done}/{total} running {jobs[JobStatus.RUNNING]} failed {failed}"
                    f" {summary['jobs_per_hour']:.0f}/h workers [{states}]"
                )
                if bar.disable and time.monotonic() - last_line >= _LINE_EVERY:
                    print(line, flush=True)
                    last_line = time.monotonic()
                bar.total, bar.n = total, done + failed
                bar.set_postfix_str(line.split(" ", 2)[2])
                if not factory.alive():
                    print(
                        "\nmentalsim: the worker, trainer, API or dashboard stopped; see var/logs",
                        file=sys.stderr,
                    )
                    return 1
                idle = jobs[JobStatus.QUEUED] == jobs[JobStatus.RUNNING] == 0
                if until_done and total and idle and not training:
                    print(line, flush=True)
                    break
                time.sleep(1.0)
        finally:
            bar.close()
            print("mentalsim: stopping the factory ...", file=sys.stderr)
            for number, handler in previous.items():
                signal.signal(number, handler)
    return 0
