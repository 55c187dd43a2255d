"""Settings of the data factory and its services, one instance read from the environment.

Every variable is read here, once, and the services get the :class:`Settings`
(``create_app(settings)``); every service reads the same variables, so a worker on another
machine joins the pool by pointing ``DATABASE_URL`` and ``REDIS_URL`` at the shared database
and broker.

| variable | default | meaning |
|---|---|---|
| ``MENTALSIM_VAR`` | ``./var`` | runtime data of the embedded mode (database, Redis, logs) |
| ``DATABASE_URL`` | ``sqlite:///$MENTALSIM_VAR/mentalsim.db`` | SQLite or ``postgresql://...`` |
| ``REDIS_URL`` | ``redis://127.0.0.1:6390/0`` | the broker; the embedded Redis listens on 6390 |
| ``MENTALSIM_TASK_SOFT_LIMIT``, ``..._HARD_LIMIT`` | 3000, 3600 s | limits of one task |
| ``MENTALSIM_MAX_ATTEMPTS`` | 3 | attempts before a job is failed |
| ``MENTALSIM_HEARTBEAT`` | 10 s | how often a running job and a worker report |
| ``MENTALSIM_STALE_AFTER`` | 120 s | a running job silent this long is requeued by the reaper |
| ``MENTALSIM_LOAD_THRESHOLD`` | 50 % | host CPU used by *other* work above which workers pause |
| ``MENTALSIM_WINDOW`` | (always) | daily window such as ``22:00-06:00``; outside it workers pause |
| ``MENTALSIM_API_ALLOWED_HOSTS`` | ``127.0.0.1,localhost`` | Host names the API answers; else 400 |
| ``MENTALSIM_API_MAX_PLANS`` | 1 per core | requests an API worker plans at once; more: 429 |
| ``MENTALSIM_API_KEY`` | (the key file) | the API key; else ``$MENTALSIM_VAR/api-key``, made once |
| ``MENTALSIM_API_KEY_REQUIRED`` | (no) | ``1``: the API refuses to start without a key |
| ``MENTALSIM_API_HOST``, ``..._PORT`` | ``127.0.0.1``, 8000 | where the API listens |
| ``MENTALSIM_API_WORKERS`` | 1 | uvicorn worker processes of the API |
| ``MENTALSIM_DASHBOARD_HOST``, ``..._PORT`` | ``127.0.0.1``, 8001 | where the dashboard listens |
| ``MENTALSIM_DASHBOARD_REFRESH`` | 3 s | how often the dashboard's page polls its live panels |
| ``MENTALSIM_HOST_ID`` | kernel's boot id | the machine a worker counts as its host (load gate) |
| ``MENTALSIM_ALIVE_FILE`` | (none) | a file the trainer and workers touch (their healthcheck) |
| ``MENTALSIM_TRAIN_PAUSE`` | 0 s | the trainer's pause between training steps (tests, demos) |
| ``MENTALSIM_CACHE`` | ``$MENTALSIM_VAR`` | computed data; its ``visibility/`` holds calibrations |
| ``MENTALSIM_LABEL_RANKING_DATA`` | (none) | the KEBI data of ``mentalsim bench ranking`` |
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass
from datetime import time
from pathlib import Path

from mentalsim.errors import MentalsimError


class SettingsError(MentalsimError):
    """A setting from the environment is malformed."""


def _number(environ, name: str, default: float, *, zero: bool = False) -> float:
    text = environ.get(name)
    if text is None or text == "":
        return default
    try:
        value = float(text)
    except ValueError:
        raise SettingsError(f"{name} must be a number, got {text!r}") from None
    if value < 0 or (value == 0 and not zero):
        raise SettingsError(f"{name} must be {'at least 0' if zero else 'positive'}, got {text!r}")
    return value


def parse_window(text: str | None) -> tuple[time, time] | None:
    """``"22:00-06:00"`` -> (22:00, 06:00); empty -> None (always inside)."""
    if not text:
        return None
    try:
        start, end = (time.fromisoformat(part.strip()) for part in text.split("-"))
    except ValueError:
        raise SettingsError(f"MENTALSIM_WINDOW must look like 22:00-06:00, got {text!r}") from None
    return start, end


def missing_api_key(settings: Settings) -> str | None:
    """Why the API must not start, or None: ``MENTALSIM_API_KEY_REQUIRED=1`` (as in
    docker-compose.yml) forbids generating a key nobody knows (issue 15)."""
    if not settings.api_key_required or settings.api_key:
        return None
    return (
        "MENTALSIM_API_KEY is not set and MENTALSIM_API_KEY_REQUIRED=1: set it (in .env for "
        "Docker Compose; scripts/compose-env writes one with a random key)"
    )


def redacted(url: str) -> str:
    """``url`` with its password replaced by ``***``: the form of a URL for logs and output."""
    from urllib.parse import urlsplit, urlunsplit

    try:
        parts = urlsplit(url)
        if parts.password is None:
            return url
        user = parts.username or ""
        host = parts.hostname or ""
        port = f":{parts.port}" if parts.port else ""
        return urlunsplit(parts._replace(netloc=f"{user}:***@{host}{port}"))
    except ValueError:
        return "(an unparsable URL)"


def _database_url(url: str) -> str:
    if url.startswith("postgresql://") or url.startswith("postgres://"):
        return "postgresql+psycopg://" + url.split("://", 1)[1]
    return url


@dataclass(frozen=True)
class Settings:
    var_dir: Path
    database_url: str
    redis_url: str
    soft_time_limit: float
    hard_time_limit: float
    max_attempts: int
    heartbeat: float
    stale_after: float
    load_threshold: float
    window: tuple[time, time] | None
    api_allowed_hosts: tuple[str, ...] = ("127.0.0.1", "localhost")
    api_max_plans: int | None = None  # None: one per planning process
    api_key: str | None = None  # None: the key file's
    api_key_required: bool = False
    api_host: str = "127.0.0.1"  # only this machine unless set
    api_port: int = 8000
    api_workers: int = 1
    dashboard_host: str = "127.0.0.1"
    dashboard_port: int = 8001
    dashboard_refresh: float = 3.0
    host_id: str | None = None  # None: the kernel's boot id (mentalsim.factory.load_gate)
    alive_file: Path | None = None
    train_pause: float = 0.0

    @property
    def visibility_timeout(self) -> float:
        """Redis redelivers unacknowledged tasks after this: kept above the hard time limit."""
        return self.hard_time_limit * 2


def load_settings(environ: Mapping[str, str] | None = None) -> Settings:
    """Read the settings from ``environ`` (default: the process environment)."""
    environ = os.environ if environ is None else environ
    var_dir = Path(environ.get("MENTALSIM_VAR", "var")).absolute()
    soft = _number(environ, "MENTALSIM_TASK_SOFT_LIMIT", 3000)
    hard = _number(environ, "MENTALSIM_TASK_HARD_LIMIT", 3600)
    if soft >= hard:
        raise SettingsError("MENTALSIM_TASK_SOFT_LIMIT must be below MENTALSIM_TASK_HARD_LIMIT")
    return Settings(
        var_dir=var_dir,
        database_url=_database_url(
            environ.get("DATABASE_URL") or f"sqlite:///{var_dir / 'mentalsim.db'}"
        ),
        redis_url=environ.get("REDIS_URL") or "redis://127.0.0.1:6390/0",
        soft_time_limit=soft,
        hard_time_limit=hard,
        max_attempts=int(_number(environ, "MENTALSIM_MAX_ATTEMPTS", 3)),
        heartbeat=_number(environ, "MENTALSIM_HEARTBEAT", 10),
        stale_after=_number(environ, "MENTALSIM_STALE_AFTER", 120),
        load_threshold=_number(environ, "MENTALSIM_LOAD_THRESHOLD", 50),
        window=parse_window(environ.get("MENTALSIM_WINDOW")),
        api_allowed_hosts=_hosts(environ.get("MENTALSIM_API_ALLOWED_HOSTS")),
        api_max_plans=_count(environ, "MENTALSIM_API_MAX_PLANS"),
        api_key=environ.get("MENTALSIM_API_KEY", "").strip() or None,
        api_key_required=environ.get("MENTALSIM_API_KEY_REQUIRED", "").strip() == "1",
        api_host=environ.get("MENTALSIM_API_HOST") or "127.0.0.1",
        api_port=_count(environ, "MENTALSIM_API_PORT") or 8000,
        api_workers=_count(environ, "MENTALSIM_API_WORKERS") or 1,
        dashboard_host=environ.get("MENTALSIM_DASHBOARD_HOST") or "127.0.0.1",
        dashboard_port=_count(environ, "MENTALSIM_DASHBOARD_PORT") or 8001,
        dashboard_refresh=_number(environ, "MENTALSIM_DASHBOARD_REFRESH", 3),
        host_id=environ.get("MENTALSIM_HOST_ID", "").strip()[:64] or None,
        alive_file=Path(alive) if (alive := environ.get("MENTALSIM_ALIVE_FILE")) else None,
        train_pause=_number(environ, "MENTALSIM_TRAIN_PAUSE", 0, zero=True),
    )


def _count(environ, name: str) -> int | None:
    """A positive whole number, or None when unset."""
    text = environ.get(name)
    if text is None or text == "":
        return None
    if not text.strip().isdigit() or int(text) < 1:
        raise SettingsError(f"{name} must be a whole number of at least 1, got {text!r}")
    return int(text)


def _hosts(text: str | None) -> tuple[str, ...]:
    """``"api, 10.0.0.5"`` -> ("api", "10.0.0.5"); empty -> the default (this machine only)."""
    hosts = tuple(h.strip() for h in (text or "").split(",") if h.strip())
    return hosts or Settings.api_allowed_hosts
