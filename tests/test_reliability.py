"""Reliability findings (issue 14, ``review-reliability.md``): each test reproduces a fault
the factory must survive, on the real databases."""

from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor

import pytest
from sqlalchemy import func, select

from factory_support import fresh_database
from mentalsim import campaigns
from mentalsim.campaigns import CampaignExistsError, create_campaign
from mentalsim.factory import CampaignSpec
from mentalsim.generation import generate_scenes
from mentalsim.scenarios import load_scenario
from mentalsim.storage import Campaign, Job, Scene, make_engine, make_sessions

SPEC = CampaignSpec(
    name="twice", scenario="logistics", object_set=[], variants=1, repetitions=1,
    initial=3, batch=1, max_scenes=4,
)  # fmt: skip


@pytest.mark.parametrize("kind", ["sqlite", "postgresql"])
def test_two_concurrent_creates_of_one_campaign_store_one_initial_batch(
    kind, tmp_path, monkeypatch
):
    """R1: both requests generate their scenes at once; one stores batch 0, the other is told
    the name is taken (409 in the API), never a second batch 0."""
    groups = generate_scenes(load_scenario("logistics"), 3, seed=0, variants=1)
    object_set = sorted(o.type.name for o in groups[0][0].objects)
    both_generated = threading.Barrier(2, timeout=30)

    def generate(*args, **kwargs):
        both_generated.wait()  # each has passed the first name check
        return groups, object_set

    monkeypatch.setattr(campaigns, "_generate", generate)
    with fresh_database(kind, tmp_path) as url:
        engine = make_engine(url)
        sessions = make_sessions(engine)

        def create():
            try:
                return create_campaign(sessions, SPEC, send=None).name
            except CampaignExistsError as error:
                return str(error)

        with ThreadPoolExecutor(2) as pool:
            answers = sorted(pool.map(lambda _: create(), range(2)))
        assert answers == ["campaign 'twice' exists already", "twice"]
        with sessions() as session:
            assert session.scalar(select(func.count()).select_from(Campaign)) == 1
            assert session.scalar(select(func.count()).select_from(Scene)) == 3
            assert session.scalar(select(func.count()).select_from(Job)) == 3
        engine.dispose()
