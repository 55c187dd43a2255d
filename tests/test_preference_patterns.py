"""Preference patterns of a scene (Figs. 11-12): first-ranked histogram, τ, τ_w and w_ij."""

from __future__ import annotations

import numpy as np
import pytest

from factory_support import fresh_database, plan_here
from mentalsim.factory.campaigns import CampaignError
from mentalsim.factory.jobs import CampaignSpec
from mentalsim.factory.preference_patterns import campaign_patterns, preference_pattern, scene_views
from mentalsim.factory.storage import make_engine, make_sessions

LABELS = ["a", "b", "c", "d"]


def test_the_most_frequent_sequence_comes_first_with_tau_and_tau_w_one():
    sequences = [list("abcd")] * 3 + [list("bacd")] * 2 + [list("dcba")]
    histogram = preference_pattern(LABELS, sequences)["histogram"]
    assert [(h["sequence"], h["count"]) for h in histogram] == [
        (list("abcd"), 3),
        (list("bacd"), 2),
        (list("dcba"), 1),
    ]
    assert histogram[0]["tau"] == histogram[0]["tau_w"] == 1.0
    assert histogram[1]["tau"] == pytest.approx(1 - 4 * 1 / 12)  # one discordant pair of six
    assert histogram[2]["tau"] == -1.0  # the reversed order


def test_tau_w_forgives_swapping_a_pair_the_repetitions_disagree_on():
    # a before b in half of the repetitions, c before d in all of them
    sequences = [list("abcd"), list("bacd")]
    pattern = preference_pattern(LABELS, sequences)
    w = np.array(pattern["weights"])
    assert w[0, 1] == w[1, 0] == 0.5
    assert w[2, 3] == 1.0 and w[3, 2] == 0.0
    swapped_ab = pattern["histogram"][1]
    assert swapped_ab["tau"] < 1.0
    assert swapped_ab["tau_w"] == 1.0  # d_ab = 2 (max(w_ab, w_ba) - 0.5) = 0


def test_a_tie_goes_to_the_lexicographically_smallest_order_as_in_the_trainer():
    histogram = preference_pattern(LABELS, [list("bacd"), list("abcd")])["histogram"]
    assert histogram[0]["sequence"] == list("abcd")


def test_the_top_view_of_an_upright_box_is_its_footprint(stacked_boxes):
    outline = np.array(scene_views(stacked_boxes)["bottom"]["top"])
    size = stacked_boxes.object("bottom").type.shape.size
    assert outline.max(axis=0) - outline.min(axis=0) == pytest.approx(size[:2], abs=1e-3)
    front = np.array(scene_views(stacked_boxes)["top"]["front"])
    assert front[:, 1].min() == pytest.approx(0.608 - size[2] / 2, abs=1e-3)


def test_campaign_patterns_pool_the_repetitions_of_every_variant(tmp_path, stacked_boxes):
    with fresh_database("sqlite", tmp_path) as url:
        engine = make_engine(url)
        sessions = make_sessions(engine)
        spec = CampaignSpec("prefs", "logistics", stacked_boxes.ids, variants=2, repetitions=3)
        plan_here(sessions, spec, [[stacked_boxes, stacked_boxes]])
        with sessions() as session:
            pattern = campaign_patterns(session, "prefs", 0)
            with pytest.raises(CampaignError, match="has no scene 5"):
                campaign_patterns(session, "prefs", 5)
        engine.dispose()
    assert pattern["repetitions"] == 6
    assert sum(h["count"] for h in pattern["histogram"]) == 6
    assert pattern["names"] == [stacked_boxes.object(i).type.name for i in pattern["labels"]]
    first = pattern["histogram"][0]["sequence"]
    assert first.index("top") < first.index("bottom")
    assert set(pattern["views"]) == set(stacked_boxes.ids)
