"""Load-free times (Algorithm 4, "while CPU load low"): when a worker may take new work.

A worker pauses consuming while the host is busy with *other* work and, if a daily window is
configured, outside that window. Hysteresis keeps it from flapping: it pauses once other work
used more than the threshold for two samples in a row, and resumes once it used less than the
threshold minus ``HYSTERESIS`` for two samples in a row.
A task already running is not interrupted; the worker's processes run at low priority
(``os.nice``), so the kernel prefers everything else even mid-task.

Own work is the worker's process tree and every other live factory worker on the same host
(:func:`host_id`; issue 15): containers see only their own processes, so each worker stores
its own CPU and the gate subtracts its siblings' from the host's (:func:`other_work`).
"""

from __future__ import annotations

import socket
from dataclasses import dataclass, field
from datetime import datetime, time
from pathlib import Path

import psutil

from mentalsim.factory.storage import WorkerStatus

HYSTERESIS = 15.0  # percentage points between the pause and the resume threshold
CONSECUTIVE = 2  # samples in a row needed to change state
BOOT_ID = Path("/proc/sys/kernel/random/boot_id")  # one per kernel: every container shares it


def host_id(configured: str | None = None) -> str:
    """The machine this worker runs on: ``configured`` (``MENTALSIM_HOST_ID``), else the
    kernel's boot id (the same in every container of one host), else the host name."""
    if configured:
        return configured[:64]
    try:
        return BOOT_ID.read_text().strip()
    except OSError:
        return socket.gethostname()[:64]


def other_work(host_cpu: float, own_cpu: float, sibling_cpu: float) -> float:
    """Host CPU % used by neither this worker nor the other factory workers of its host."""
    return max(0.0, host_cpu - own_cpu - sibling_cpu)


def in_window(now: time, window: tuple[time, time] | None) -> bool:
    """Whether ``now`` lies in a daily window such as 22:00-06:00 (wrapping past midnight)."""
    if window is None:
        return True
    start, end = window
    return start <= now < end if start <= end else now >= start or now < end


@dataclass
class LoadGate:
    """Decides the worker state from samples of the host CPU used by other work."""

    threshold: float  # percent of the whole host
    window: tuple[time, time] | None = None
    paused_for_load: bool = False
    _streak: int = field(default=0, repr=False)

    def update(self, other_cpu: float, now: datetime) -> WorkerStatus:
        """Feed one sample; returns ``working``, ``paused_load`` or ``outside_window``."""
        crossing = (
            other_cpu < self.threshold - HYSTERESIS
            if self.paused_for_load
            else other_cpu > self.threshold
        )
        self._streak = self._streak + 1 if crossing else 0
        if self._streak >= CONSECUTIVE:
            self.paused_for_load = not self.paused_for_load
            self._streak = 0
        if not in_window(now.time(), self.window):
            return WorkerStatus.OUTSIDE_WINDOW
        return WorkerStatus.PAUSED_LOAD if self.paused_for_load else WorkerStatus.WORKING


class CpuMeter:
    """Host CPU use in percent, in all and by the processes of one process tree."""

    def __init__(self, root_pid: int):
        self.root = psutil.Process(root_pid)
        self._known: dict[int, psutil.Process] = {}
        psutil.cpu_percent(interval=None)
        self._own()

    def _own(self) -> float:
        total = 0.0
        current = {}
        for process in [self.root, *self.root.children(recursive=True)]:
            process = self._known.get(process.pid, process)
            try:
                total += process.cpu_percent(interval=None)
            except psutil.Error:
                continue
            current[process.pid] = process
        self._known = current
        return total / psutil.cpu_count()

    def sample(self) -> tuple[float, float]:
        """(host CPU %, host CPU % of the process tree) since the previous sample."""
        host = psutil.cpu_percent(interval=None)
        return host, min(host, self._own())
