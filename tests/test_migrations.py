"""Migrations on databases that hold data: an upgrade keeps every row and what refers to it."""

from __future__ import annotations

from pathlib import Path

import pytest
from alembic import command
from alembic.config import Config
from sqlalchemy import select, text

from factory_support import fresh_database
from mentalsim import storage
from mentalsim.storage import Model, make_engine, make_sessions, migrate


def _upgrade(url: str, revision: str) -> None:
    config = Config()
    config.set_main_option("script_location", str(Path(storage.__file__).parent / "migrations"))
    config.set_main_option("sqlalchemy.url", url.replace("%", "%%"))
    command.upgrade(config, revision)


@pytest.mark.parametrize("kind", ["sqlite", "postgresql"])
def test_a_registry_with_models_and_evaluations_upgrades_to_pins_and_history(kind, tmp_path):
    """0006 adds ``models.pinned``: on SQLite a batch copy of the table failed on every
    populated registry (its evaluations refer to the models and foreign keys are enforced)."""
    with fresh_database(kind, tmp_path) as fresh:  # an empty database of its own
        engine = make_engine(fresh)
        with engine.begin() as connection:  # back to the schema of the day before
            names = ["model_events", "scene_posts", "evaluations", "trainings", "models",
                     "samples", "features", "jobs", "workers", "variants", "scenes",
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
