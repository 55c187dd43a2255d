"""Shared test data: small scenes built in one place, and a fresh registry database.

Tiers (markers): ``integration`` (starts servers or processes: Redis, PostgreSQL, workers, the
API, the CLI), ``browser`` (Chromium), ``compose`` (a Docker engine); every other test is
``unit`` (in one process, physics and SQLite at most; ``scripts/test --fast``).

``scripts/test`` runs the tests in two passes: every module not marked ``serial`` on one
process per core (pytest-xdist, whole modules to a process, so that module fixtures are made
once), then the ``serial`` ones alone, because they measure wall time or the host's load."""

from __future__ import annotations

import subprocess

import pytest

from docker_support import build_image
from factory_support import fresh_database
from mentalsim.factory.storage import make_engine, make_sessions
from mentalsim.scene import parse_scene

TIERS = ("integration", "browser", "compose")  # every other test is a unit test


def pytest_collection_modifyitems(items):
    """Unit tests marked as such; the soak first: its minutes of wall time are filled by the
    other processes' modules."""
    for item in items:
        if not any(item.get_closest_marker(tier) for tier in TIERS):
            item.add_marker(pytest.mark.unit)
    items.sort(key=lambda item: item.path.name != "test_soak.py")


def make_scene(scenario: str, *objects: tuple[str, str, list[float]]):
    """A scene from (id, type, position) triples, upright."""
    return parse_scene(
        {
            "scenario": scenario,
            "objects": [
                {"id": i, "type": t, "position": p, "orientation": [0, 0, 0, 1]}
                for i, t, p in objects
            ],
        }
    )


@pytest.fixture
def stacked_boxes():
    """Two DHL boxes, one lying on the other, and two cylinders standing apart."""
    return make_scene(
        "logistics",
        ("bottom", "dhl_box", [2.8, 0.0, 0.309]),
        ("top", "dhl_box", [2.8, 0.0, 0.608]),
        ("barrel", "barrel", [3.3, 0.4, 0.281]),
        ("bottle", "detergent_bottle", [3.3, -0.4, 0.26]),
    )


@pytest.fixture
def sessions(tmp_path):
    """Sessions of a fresh, migrated SQLite database of this test's own (no shipped champions)."""
    with fresh_database("sqlite", tmp_path) as url:
        engine = make_engine(url)
        yield make_sessions(engine)
        engine.dispose()


@pytest.fixture(scope="session")
def image(tmp_path_factory):
    """(docker client, tag) of the image built by scripts/docker-build once per test session;
    untagged afterwards, its layers kept as the next build's cache (issue 15)."""
    docker, tag = build_image(tmp_path_factory.mktemp("docker") / "build.log")
    yield docker, tag
    subprocess.run([docker, "image", "rm", "--no-prune", tag], capture_output=True)
