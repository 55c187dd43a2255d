"""Injected dependencies as ``Annotated`` aliases (the FastAPI template's ``deps.py``)."""

from __future__ import annotations

import threading
import time
from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor
from dataclasses import dataclass, field
from multiprocessing import get_context
from typing import Annotated

from fastapi import Depends, HTTPException, Request, Security
from fastapi.security import APIKeyHeader
from sqlalchemy.orm import Session, sessionmaker

from mentalsim.factory.registry import RegistryChampions
from mentalsim.factory.settings import Settings
from mentalsim.factory.storage import migrate
from mentalsim.repetitions import default_processes
from mentalsim.robust import install_stop_flags
from mentalsim.visibility import VisibilityCalibration, load_calibration, scenario_key, type_key
from mentalsim_api.admission import Admission
from mentalsim_api.security import key_matches

PLANNING_NICENESS = 5
"""Added to the planning processes' niceness: a burst of plans leaves the server's own
process (``/healthz``, the model path) the CPU it needs to answer at once (S1); the factory's
workers run at 19 and yield to both."""


@dataclass
class State:
    settings: Settings
    sessions: sessionmaker
    champions: RegistryChampions
    api_key: str
    migrated: bool = True  # False: the database was down at start; /readyz migrates it
    admission: Admission = field(init=False)
    # /readyz's blocking checks, off the event loop and out of the pool that requests share
    readiness: ThreadPoolExecutor = field(
        default_factory=lambda: ThreadPoolExecutor(2, thread_name_prefix="mentalsim-readyz")
    )
    _visibility: dict[tuple, VisibilityCalibration] = field(default_factory=dict)
    _planning: ProcessPoolExecutor | None = None
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def __post_init__(self) -> None:
        limit = self.settings.api_max_plans or default_processes()
        # a stop flag per planning slot, in shared memory the planning processes inherit
        self.admission = Admission(limit, get_context("forkserver").Array("q", limit, lock=False))

    def ensure_migrated(self) -> None:
        """Migrate the database if that failed at start (it was down); raises while it is."""
        if not self.migrated:
            migrate(self.settings.database_url)
            self.migrated = True

    def planning_pool(self) -> ProcessPoolExecutor:
        """The processes robust plans run in, one per core (started by :meth:`start_planning`).

        They are forked from a clean server process that has the planner imported, not from
        this threaded one (``forkserver``), share the admission's stop flags and run at a
        lower priority than the server (:data:`PLANNING_NICENESS`).
        """
        with self._lock:
            if self._planning is None:
                context = get_context("forkserver")
                context.set_forkserver_preload(["mentalsim.robust"])
                self._planning = ProcessPoolExecutor(
                    default_processes(), mp_context=context,
                    initializer=install_stop_flags,
                    initargs=(self.admission.flags, PLANNING_NICENESS),
                )  # fmt: skip
            return self._planning

    def start_planning(self) -> None:
        """Start the planning processes now, so that the first request does not wait for them."""
        pool = self.planning_pool()
        for _ in range(pool._max_workers):
            pool.submit(time.sleep, 0.05)

    def close(self) -> None:
        """Stop the planning processes now, abandoning plans in progress: left to finish,
        they (and the forkserver that waits for them) would outlive the API."""
        self.readiness.shutdown(wait=False, cancel_futures=True)
        with self._lock:
            if self._planning is not None:
                processes = list((self._planning._processes or {}).values())
                self._planning.shutdown(wait=False, cancel_futures=True)
                for process in processes:
                    process.terminate()
                self._planning = None

    def visibility(self, scene) -> VisibilityCalibration:
        """The shipped or cached visibility calibration of a scene's types, kept by scenario and
        type geometry, never by name (S3). Never computed in a request: a type without one is a
        :class:`CalibrationError` (422) naming the command that calibrates it."""
        types = [o.type for o in scene.objects]
        key = (scenario_key(scene.scenario), frozenset((t.name, type_key(t)) for t in types))
        calibration = self._visibility.get(key)
        if calibration is None:
            calibration = load_calibration(scene.scenario, types, compute=False)
            self._visibility[key] = calibration
        return calibration


async def _state(request: Request) -> State:  # async: no thread hop for what does no I/O
    return request.app.state.mentalsim


def _session(state: Annotated[State, Depends(_state)]):
    with state.sessions() as session:
        yield session


#: The API key's security scheme in the OpenAPI document: declared by the keyed routes only
API_KEY = APIKeyHeader(
    name="X-API-Key",
    scheme_name="ApiKey",
    description="MENTALSIM_API_KEY, or the key generated into var/api-key",
    auto_error=False,  # a missing key is our 401 with its message, not FastAPI's 403
)


async def _require_key(
    state: Annotated[State, Depends(_state)],
    x_api_key: Annotated[str | None, Security(API_KEY)],
) -> None:
    if not key_matches(x_api_key, state.api_key):
        raise HTTPException(401, "missing or wrong X-API-Key: this route changes state")


StateDep = Annotated[State, Depends(_state)]
SessionDep = Annotated[Session, Depends(_session)]
KeyDep = Depends(_require_key)
