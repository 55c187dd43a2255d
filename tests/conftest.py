"""Shared test data: small scenes built in one place."""

from __future__ import annotations

import pytest

from mentalsim.scene import parse_scene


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
