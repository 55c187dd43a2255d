"""Injected dependencies as ``Annotated`` aliases (as in the API's ``deps.py``)."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass, field
from multiprocessing import get_context
from typing import Annotated

from fastapi import Depends, Request
from sqlalchemy.orm import Session, sessionmaker

from mentalsim.errors import BusyError
from mentalsim.factory.registry import RegistryChampions
from mentalsim.factory.settings import Settings
from mentalsim.repetitions import default_processes


class ReplayBusy(BusyError):
    """As many replays as cores are being simulated: the dashboard answers 429."""


@dataclass
class State:
    settings: Settings
    sessions: sessionmaker
    refresh: float  # seconds between the page's polls of the live panels
    champions: RegistryChampions  # for a replay of the model's order
    _replays: threading.BoundedSemaphore = field(
        default_factory=lambda: threading.BoundedSemaphore(default_processes())
    )
    _planning: ProcessPoolExecutor | None = None
    _lock: threading.Lock = field(default_factory=threading.Lock)

    @contextmanager
    def replay_slot(self) -> Iterator[None]:
        """One of the replays simulated at once (one per core); :class:`ReplayBusy` beyond."""
        if not self._replays.acquire(blocking=False):
            raise ReplayBusy(
                f"{default_processes()} replays are being simulated already; retry in a moment", 1
            )
        try:
            yield
        finally:
            self._replays.release()

    def planning_pool(self) -> ProcessPoolExecutor:
        """The processes a replay's robust plan runs in (one per core), started on first use,
        forked from a clean server process (``forkserver``), not from this threaded one."""
        with self._lock:
            if self._planning is None:
                context = get_context("forkserver")
                context.set_forkserver_preload(["mentalsim.robust"])
                self._planning = ProcessPoolExecutor(default_processes(), mp_context=context)
            return self._planning

    def close(self) -> None:
        """Stop the planning processes, abandoning a plan in progress."""
        with self._lock:
            if self._planning is not None:
                processes = list((self._planning._processes or {}).values())
                self._planning.shutdown(wait=False, cancel_futures=True)
                for process in processes:  # left to finish, they would outlive the dashboard
                    process.terminate()
                self._planning = None


def _state(request: Request) -> State:
    return request.app.state.mentalsim


def _session(state: Annotated[State, Depends(_state)]):
    with state.sessions() as session:
        yield session


StateDep = Annotated[State, Depends(_state)]
SessionDep = Annotated[Session, Depends(_session)]
