"""The load gate counts every factory worker on its host as own work (issue 15, item 1).

Workers in containers see only their own processes, so each stores its host's identity and its
own CPU in the workers table, and the gate subtracts what the other live workers of its host
reported. The computation is checked on real databases and real worker processes; whether two
busy workers stay unpaused is asserted only when the measured background is quiet.
"""

from __future__ import annotations

import time
from datetime import timedelta
from pathlib import Path

import psutil
import pytest
from sqlalchemy import select

from factory_support import (
    WorkerProcess,
    all_finished,
    factory_env,
    fresh_database,
    redis_server,
    wait_for,
)
from mentalsim.factory.jobs import sibling_cpu
from mentalsim.factory.load_gate import CpuMeter, host_id, other_work
from mentalsim.factory.settings import load_settings
from mentalsim.factory.storage import Worker, database_now, make_engine, make_sessions
from test_factory import _enqueue

# serial: the gate reads the host's CPU load: alone (scripts/test)
pytestmark = [pytest.mark.integration, pytest.mark.serial]

THRESHOLD = 30.0  # below what one busy worker of two uses on a 2-core host (50 %)
QUIET = 15.0  # background CPU % under which two workers must not pause each other


@pytest.mark.parametrize("kind", ["sqlite", "postgresql"])
def test_the_gate_subtracts_the_fresh_own_cpu_of_the_other_live_workers_of_its_host(kind, tmp_path):
    with fresh_database(kind, tmp_path) as database:
        engine = make_engine(database)
        sessions = make_sessions(engine)
        try:
            with sessions.begin() as session:
                now = database_now(session)
                rows = [  # name, host, state, own CPU, heartbeat age (s)
                    ("me", "h1", "working", 40.0, 0),
                    ("sibling", "h1", "working", 30.0, 1),
                    ("paused-sibling", "h1", "paused_load", 5.0, 1),
                    ("stopped", "h1", "stopped", 50.0, 0),
                    ("lost", "h1", "working", 50.0, 60),
                    ("elsewhere", "h2", "working", 25.0, 0),
                    ("old-version", None, "working", None, 0),
                ]
                for name, host, state, own, age in rows:
                    session.add(Worker(
                        name=name, host_id=host, state=state, own_cpu=own,
                        heartbeat_at=now - timedelta(seconds=age),
                    ))  # fmt: skip
            with sessions() as session:
                assert sibling_cpu(session, "me", "h1", fresh_after=10) == 35.0
                assert sibling_cpu(session, "elsewhere", "h2", fresh_after=10) == 0.0
                assert sibling_cpu(session, "me", "h3", fresh_after=10) == 0.0
        finally:
            engine.dispose()
    assert other_work(host_cpu=90.0, own_cpu=40.0, sibling_cpu=35.0) == 15.0
    assert other_work(host_cpu=50.0, own_cpu=40.0, sibling_cpu=35.0) == 0.0


def _workers(sessions) -> dict[str, Worker]:
    with sessions() as session:
        return {w.name: w for w in session.scalars(select(Worker))}


def test_the_host_id_is_mentalsim_host_id_else_the_kernels_boot_id():
    unset = load_settings({}).host_id
    assert host_id(unset) == Path("/proc/sys/kernel/random/boot_id").read_text().strip()
    assert host_id(load_settings({"MENTALSIM_HOST_ID": " rack-7 "}).host_id) == "rack-7"


def test_two_busy_workers_on_one_host_count_each_other_as_own_work(tmp_path, monkeypatch):
    with fresh_database("sqlite", tmp_path) as database, redis_server(tmp_path / "r") as broker:
        env = factory_env(database, broker.url, tmp_path, MENTALSIM_LOAD_THRESHOLD=str(THRESHOLD))
        env.pop("MENTALSIM_HOST_ID", None)
        workers = [WorkerProcess(env, tmp_path / f"w{i}.log") for i in range(2)]
        meters = [CpuMeter(w.pid) for w in workers]  # the test's own measure of the background
        engine = make_engine(database)
        sessions = make_sessions(engine)
        try:
            wait_for(lambda: len(_workers(sessions)) == 2, 60, "both workers to report")
            _enqueue(database, broker.url, monkeypatch, scenes=8, repetitions=12)
            background, states, checked = [], set(), 0
            deadline = time.monotonic() + 120
            while checked < 6 and time.monotonic() < deadline and not all_finished(database):
                time.sleep(0.5)
                host = psutil.cpu_percent(interval=None)
                background.append(other_work(host, 0.0, sum(m.sample()[1] for m in meters)))
                rows = _workers(sessions)
                states |= {w.state for w in rows.values()}
                busy = [w for w in rows.values() if (w.own_cpu or 0) > 10]
                if len(busy) < 2:
                    continue
                (a, b) = busy
                with sessions() as session:  # what each gate subtracts: the other's own CPU
                    for_a = sibling_cpu(session, a.name, a.host_id, 60)
                    for_b = sibling_cpu(session, b.name, b.host_id, 60)
                after = _workers(sessions)
                if any(after[w.name].heartbeat_at != w.heartbeat_at for w in busy):
                    continue  # a heartbeat in between: not one snapshot
                assert (for_a, for_b) == (pytest.approx(b.own_cpu), pytest.approx(a.own_cpu))
                checked += 1
            assert checked >= 3, "the two workers were seldom busy at the same time"
            assert {w.host_id for w in _workers(sessions).values()} == {host_id()}
            quiet = max(background[1:]) < QUIET
            if quiet:  # a busy machine may rightly pause them: only a quiet one decides
                assert "paused_load" not in states, f"paused though the background was {background}"
        finally:
            for worker in workers:
                worker.stop()
            engine.dispose()


def test_workers_with_distinct_host_ids_do_not_count_each_other(tmp_path):
    with fresh_database("sqlite", tmp_path) as database, redis_server(tmp_path / "r") as broker:
        workers = [
            WorkerProcess(
                factory_env(database, broker.url, tmp_path, MENTALSIM_HOST_ID=name),
                tmp_path / f"{name}.log",
            )
            for name in ("host-a", "host-b")
        ]
        engine = make_engine(database)
        sessions = make_sessions(engine)
        try:
            reported = lambda: [  # noqa: E731
                w for w in _workers(sessions).values() if w.own_cpu is not None
            ]
            wait_for(lambda: len(reported()) == 2, 60, "both workers to report their CPU")
            assert sorted(w.host_id for w in reported()) == ["host-a", "host-b"]
            with sessions() as session:
                for w in reported():
                    assert sibling_cpu(session, w.name, w.host_id, 60) == 0.0
        finally:
            for worker in workers:
                worker.stop()
            engine.dispose()
