"""Admission control of planning (S1): at most ``MENTALSIM_API_MAX_PLANS`` requests of a worker
plan at once; beyond that a request that would plan is refused at once (429), never queued.
A request whose client disconnects stops planning (:func:`until_disconnect`)."""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import math
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import TypeVar

from fastapi import Request, Response
from starlette.concurrency import run_in_threadpool

from mentalsim.errors import BusyError
from mentalsim.robust import Stop

DISCONNECT_POLL = 0.1  # seconds between looks at whether a planning request's client is there
CLIENT_CLOSED = 499  # the status of an answer nobody reads (nginx's "client closed request")
T = TypeVar("T")


class PlanningBusy(BusyError):
    """Every planning slot is taken; ``retry_after``: whole seconds until the first one frees."""

    def __init__(self, limit: int, retry_after: int):
        super().__init__(
            f"planning is at its limit of {limit} concurrent request(s) (MENTALSIM_API_MAX_PLANS);"
            f" retry after {retry_after} s, or use mode=model",
            retry_after,
        )


class Admission:
    """``limit`` planning slots, each held for one request with the end of its budget; slot
    ``k`` owns flag ``k`` of ``flags``, the stop flags shared with the planning processes."""

    def __init__(self, limit: int, flags=None):
        self.limit, self.flags = limit, flags
        self._ends: dict[int, float] = {}  # slot -> time.monotonic() at which its budget ends
        self._free = list(range(limit))
        self._generations = itertools.count(1)
        self._lock = threading.Lock()

    @contextmanager
    def slot(self, seconds: float, stop: Stop | None = None) -> Iterator[None]:
        """Hold a slot for a request with ``seconds`` of budget left, ``stop`` bound to its flag
        meanwhile; :class:`PlanningBusy` when none is free."""
        with self._lock:
            now = time.monotonic()
            if not self._free:
                raise PlanningBusy(self.limit, max(1, math.ceil(min(self._ends.values()) - now)))
            key = self._free.pop()
            self._ends[key] = now + seconds
            generation = next(self._generations)
        if stop is not None and self.flags is not None:
            stop.bind(self.flags, key, generation)
        try:
            yield
        finally:
            if stop is not None:
                stop.unbind()
            with self._lock:
                del self._ends[key]
                self._free.append(key)


async def until_disconnect(
    request: Request,
    work: Callable[[Stop], T],
    admission: Admission | None = None,
    seconds: float = 0.0,
) -> T | Response:
    """``work(stop)`` in the thread pool; if the client disconnects first, ``stop`` is set (its
    plans stop within 0.1 s, in the planning processes too) and, once ``work`` has returned,
    the answer is a 499 nobody reads. A server shutting down past its grace stops it too.

    ``admission``: one of its slots is taken for ``seconds`` first, on the event loop, and held
    until ``work`` returns; none free is :class:`PlanningBusy` (429). A burst's excess is so
    refused before it takes a thread: no request can slip in before the admitted ones hold
    their slots, to parse its scene in a thread of its own while ``/healthz`` waits.
    """
    stop = Stop()
    with admission.slot(seconds, stop) if admission is not None else contextlib.nullcontext():
        task = asyncio.ensure_future(run_in_threadpool(work, stop))
        try:
            while not (await asyncio.wait({task}, timeout=DISCONNECT_POLL))[0]:
                if await request.is_disconnected():
                    stop.set()
                    with contextlib.suppress(Exception):
                        await task  # the slot is free again once it returns
                    return Response(status_code=CLIENT_CLOSED)
        except asyncio.CancelledError:  # the server's shutdown grace is over
            stop.set()
            raise
        return task.result()
