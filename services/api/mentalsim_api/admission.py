"""Admission control of planning (S1): at most ``MENTALSIM_API_MAX_PLANS`` requests of a worker
plan at once; beyond that a request that would plan is refused at once (429), never queued."""

from __future__ import annotations

import itertools
import math
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager


class PlanningBusy(Exception):
    """Every planning slot is taken; ``retry_after``: whole seconds until the first one frees."""

    def __init__(self, limit: int, retry_after: int):
        super().__init__(
            f"planning is at its limit of {limit} concurrent request(s) (MENTALSIM_API_MAX_PLANS);"
            f" retry after {retry_after} s, or use mode=model"
        )
        self.retry_after = retry_after


class Admission:
    """``limit`` planning slots, each held for one request with the end of its budget."""

    def __init__(self, limit: int):
        self.limit = limit
        self._ends: dict[int, float] = {}  # slot -> time.monotonic() at which its budget ends
        self._ids = itertools.count()
        self._lock = threading.Lock()

    def _refuse_if_full(self, now: float) -> None:
        if len(self._ends) >= self.limit:
            raise PlanningBusy(self.limit, max(1, math.ceil(min(self._ends.values()) - now)))

    def refuse_if_full(self) -> None:
        """:class:`PlanningBusy` now if no slot is free: a request that will plan is refused
        before any work (its slot is taken later, by :meth:`slot`)."""
        with self._lock:
            self._refuse_if_full(time.monotonic())

    @contextmanager
    def slot(self, seconds: float) -> Iterator[None]:
        """Hold a slot for a request with ``seconds`` of budget left; :class:`PlanningBusy` when
        none is free."""
        with self._lock:
            now = time.monotonic()
            self._refuse_if_full(now)
            key = next(self._ids)
            self._ends[key] = now + seconds
        try:
            yield
        finally:
            with self._lock:
                del self._ends[key]
