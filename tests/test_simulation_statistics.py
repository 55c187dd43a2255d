"""Table 2's mental simulation statistics, from plans and from a campaign's stored samples."""

from __future__ import annotations

import pytest

from factory_support import fresh_database, plan_here
from mentalsim.factory.campaigns import CampaignError
from mentalsim.factory.jobs import CampaignSpec
from mentalsim.factory.simulation_statistics import PAPER_TABLE2, campaign_table2, table2
from mentalsim.factory.storage import make_engine, make_sessions
from mentalsim.planner import PRUNE_CATEGORIES, plan


def _plan(node_costs, second, pruned, significant, total=40):
    return {
        "node_costs": node_costs,
        "second_node_costs": second,
        "pruned": dict.fromkeys(PRUNE_CATEGORIES, 0) | pruned,
        "total_nodes": total,
        "significant_nodes": significant,
    }


def test_costs_per_node_are_means_over_repetitions_of_each_sequences_mean_node_cost():
    row = table2(
        [
            _plan([1, 1, 1], [1, 2, 3], {"cost_exceeded": 20}, 4),
            _plan([1, 2, 3], [], {"cost_exceeded": 10, "active_moved": 10}, 0),
        ]
    )
    assert row["repetitions"] == 2
    assert row["first_cost_per_node"] == {"mean": 1.5, "std": 0.5}
    assert row["second_cost_per_node"] == {"mean": 2.0, "std": 0.0}  # only one had a second
    assert row["pruned"]["total"] == pytest.approx(0.5)
    assert row["pruned"]["cost_exceeded"] == pytest.approx(0.375)
    assert row["pruned"]["active_moved"] == pytest.approx(0.125)
    assert row["significant"] == pytest.approx(0.05)


def test_the_pruning_categories_add_up_to_the_pruned_share(stacked_boxes):
    row = table2([plan(stacked_boxes).to_dict()])
    parts = sum(row["pruned"][key] for key in PRUNE_CATEGORIES)
    assert parts == pytest.approx(row["pruned"]["total"])
    assert 0.0 <= row["pruned"]["total"] <= 1.0
    for column in PAPER_TABLE2.values():  # the paper's numbers add up the same way
        parts = sum(column["pruned"][key] for key in PRUNE_CATEGORIES)
        assert parts == pytest.approx(column["pruned"]["total"], abs=0.002)


def test_campaign_table2_has_a_column_per_scene_from_its_stored_samples(tmp_path, stacked_boxes):
    with fresh_database("sqlite", tmp_path) as url:
        engine = make_engine(url)
        sessions = make_sessions(engine)
        spec = CampaignSpec("stats", "logistics", stacked_boxes.ids, variants=1, repetitions=2)
        plan_here(sessions, spec, [[stacked_boxes], [stacked_boxes]])
        with sessions() as session:
            stats = campaign_table2(session, "stats")
            with pytest.raises(CampaignError, match="no campaign 'other'"):
                campaign_table2(session, "other")
        engine.dispose()
    assert [column["scene"] for column in stats["scenes"]] == [0, 1]
    assert [column["repetitions"] for column in stats["scenes"]] == [2, 2]
    assert stats["total"]["repetitions"] == 4
    assert stats["total"]["first_cost_per_node"]["mean"] >= 1.0  # every node costs at least 1
