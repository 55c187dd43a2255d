"""Migrations on databases that hold data: an upgrade keeps every row and what refers to it."""

from __future__ import annotations

from pathlib import Path

import pytest
from alembic import command
from alembic.config import Config
from sqlalchemy import inspect as sa_inspect
from sqlalchemy import select, text

from factory_support import fresh_database
from mentalsim.factory import storage
from mentalsim.factory.storage import Model, make_engine, make_sessions, migrate

pytestmark = pytest.mark.integration  # SQLite and PostgreSQL


def _config(url: str) -> Config:
    config = Config()
    config.set_main_option("script_location", str(Path(storage.__file__).parent / "migrations"))
    config.set_main_option("sqlalchemy.url", url.replace("%", "%%"))
    return config


def _upgrade(url: str, revision: str) -> None:
    command.upgrade(_config(url), revision)


@pytest.mark.parametrize("kind", ["sqlite", "postgresql"])
def test_a_registry_with_models_and_evaluations_upgrades_to_pins_and_history(kind, tmp_path):
    """0006 adds ``models.pinned``: on SQLite a batch copy of the table failed on every
    populated registry (its evaluations refer to the models and foreign keys are enforced)."""
    with fresh_database(kind, tmp_path) as fresh:  # an empty database of its own
        engine = make_engine(fresh)
        with engine.begin() as connection:  # back to the schema of the day before
            names = ["worker_states", "model_events", "scene_posts", "evaluations", "trainings",
                     "models", "samples", "features", "jobs", "workers", "variants", "scenes",
                     "campaigns", "alembic_version"]  # fmt: skip
            cascade = " CASCADE" if kind == "postgresql" else ""
            for name in names:
                connection.execute(text(f"DROP TABLE IF EXISTS {name}{cascade}"))
        engine.dispose()
        _upgrade(fresh, "0005")
        engine = make_engine(fresh)
        with engine.begin() as connection:
            connection.execute(
                text(
                    "INSERT INTO campaigns (id, name, scenario, object_set, params, created_at) "
                    "VALUES (1, 'night', 'logistics', '[]', '{}', '2026-12-17 10:00:00')"
                )
            )
            connection.execute(
                text(
                    "INSERT INTO models (version, object_set, campaign_id, status, reason, "
                    "training_scenes, metrics, model, created_at) VALUES (1, 'a,b', 1, 'champion', "
                    "'first model', 2, '{}', '{}', '2026-12-17 10:00:00')"
                )
            )
            connection.execute(text(
                "INSERT INTO evaluations (campaign_id, batch, model_version, training_scenes, "
                "test_scenes, per_scene, promoted, seconds, created_at) VALUES (1, 0, 1, 2, 1, "
                "'[]', true, 1.0, '2026-12-17 10:00:00')"
            ))  # fmt: skip
        engine.dispose()
        migrate(fresh)  # to the newest schema, as every service does at start
        engine = make_engine(fresh)
        with make_sessions(engine)() as session:
            model = session.scalar(select(Model))
            assert (model.version, model.status, model.pinned) == (1, "champion", False)
            assert session.execute(text("SELECT model_version FROM evaluations")).scalar() == 1
        engine.dispose()


@pytest.mark.parametrize("kind", ["sqlite", "postgresql"])
def test_workers_upgrade_to_a_host_and_own_cpu_and_back(kind, tmp_path):
    """0007 adds ``workers.host_id`` and ``workers.own_cpu`` (issue 15): a worker row of the
    day before survives the upgrade with both unknown, and the downgrade keeps it too."""
    with fresh_database(kind, tmp_path) as url:
        config = _config(url)
        command.downgrade(config, "0006")
        engine = make_engine(url)
        with engine.begin() as connection:
            connection.execute(text(
                "INSERT INTO workers (name, state, heartbeat_at, started_at, concurrency) "
                "VALUES ('celery@old', 'working', CURRENT_TIMESTAMP, CURRENT_TIMESTAMP, 1)"
            ))  # fmt: skip
        command.upgrade(config, "head")
        with engine.connect() as connection:
            row = connection.execute(text("SELECT name, host_id, own_cpu FROM workers")).one()
        assert tuple(row) == ("celery@old", None, None)
        command.downgrade(config, "0006")
        with engine.connect() as connection:
            assert connection.execute(text("SELECT name FROM workers")).scalar() == "celery@old"
        engine.dispose()


@pytest.mark.parametrize("kind", ["sqlite", "postgresql"])
def test_workers_upgrade_to_a_state_history_and_back(kind, tmp_path):
    """0008 adds ``worker_states`` (issue 17): a worker of the day before keeps its row and
    starts its history at its next change; the downgrade drops the history, not the worker."""
    from mentalsim.factory.jobs import record_worker
    from mentalsim.factory.storage import WorkerState

    with fresh_database(kind, tmp_path) as url:
        config = _config(url)
        command.downgrade(config, "0007")
        engine = make_engine(url)
        with engine.begin() as connection:
            tables = set(sa_inspect(connection).get_table_names())
            assert "worker_states" not in tables and "workers" in tables
            connection.execute(text(
                "INSERT INTO workers (name, state, heartbeat_at, started_at, concurrency) "
                "VALUES ('celery@old', 'working', CURRENT_TIMESTAMP, CURRENT_TIMESTAMP, 1)"
            ))  # fmt: skip
        command.upgrade(config, "head")
        sessions = make_sessions(engine)
        with sessions.begin() as session:
            assert not record_worker(session, "celery@old", "working")  # no change: no row
        with sessions.begin() as session:
            assert record_worker(session, "celery@old", "paused_load")
        with sessions() as session:
            rows = session.execute(select(WorkerState.worker, WorkerState.state)).all()
        assert [tuple(r) for r in rows] == [("celery@old", "paused_load")]
        command.downgrade(config, "0007")
        with engine.connect() as connection:
            assert "worker_states" not in sa_inspect(connection).get_table_names()
            row = connection.execute(text("SELECT name, state FROM workers")).one()
        assert tuple(row) == ("celery@old", "paused_load")
        engine.dispose()
