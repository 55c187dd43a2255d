"""Table 2's mental simulation statistics, from plans and from a campaign's stored samples."""

from __future__ import annotations

import importlib
from pathlib import Path

import pytest
from mentalsim_dashboard.routes import campaigns

from factory_support import fresh_database, plan_here
from mentalsim import planner
from mentalsim.app import report
from mentalsim.factory import simulation_statistics
from mentalsim.factory.campaigns import CampaignError
from mentalsim.factory.jobs import CampaignSpec, get_or_create_campaign
from mentalsim.factory.simulation_statistics import PAPER_TABLE2, campaign_table2, table2
from mentalsim.factory.storage import make_engine, make_sessions
from mentalsim.planner import PRUNE_CATEGORIES, PruneRule, plan

DASHBOARD_JS = (
    Path(__file__).resolve().parents[1]
    / "services/dashboard/mentalsim_dashboard/static/dashboard.js"
)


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


@pytest.fixture
def extra_rule(monkeypatch):
    """A sixth pruning rule added to ``PRUNE_RULES`` alone, as a new rule would be: the modules
    that read the table when imported are imported again with it, and without it afterwards."""
    rule = PruneRule("too_heavy", "too heavy")  # not in the paper: no paper shares
    readers = (simulation_statistics, report, campaigns)
    monkeypatch.setattr(planner, "PRUNE_RULES", (*planner.PRUNE_RULES, rule))
    monkeypatch.setattr(planner, "PRUNE_CATEGORIES", (*planner.PRUNE_CATEGORIES, rule.key))
    for module in readers:
        importlib.reload(module)
    yield rule
    monkeypatch.undo()
    for module in readers:
        importlib.reload(module)


def test_every_pruning_rule_has_a_title_in_the_report_and_the_dashboard(
    tmp_path, stacked_boxes, extra_rule
):
    titles = [rule.title for rule in planner.PRUNE_RULES]
    ours = simulation_statistics.table2([_plan([1.0, 1.0], [], {extra_rule.key: 4}, 0)])
    assert ours["pruned"][extra_rule.key] == pytest.approx(0.1)
    paper = simulation_statistics.PAPER_TABLE2
    assert paper["total"]["pruned"][extra_rule.key] is None  # the paper has no such column
    results = {"scenarios": {"logistics": {"scenes": [], "total": ours}}, "paper": paper}
    head, _, total, *papers = report.table2_markdown(results, "logistics").splitlines()
    cells = [cell.strip() for cell in head.strip("|").split("|")]
    assert cells[3:-1] == ["pruned", *titles] and cells[-2] == "too heavy"
    assert total.split("|")[-3].strip() == "10.0%"
    assert [line.split("|")[-3].strip() for line in papers] == ["-", "-"]

    with fresh_database("sqlite", tmp_path) as url:
        engine = make_engine(url)
        sessions = make_sessions(engine)
        with sessions.begin() as session:
            get_or_create_campaign(session, CampaignSpec("stats", "logistics", stacked_boxes.ids))
        with sessions() as session:
            body = campaigns.get_table2("stats", session)
        engine.dispose()
    assert [rule["title"] for rule in body["prune_rules"]] == titles
    assert body["prune_rules"][-1] == {"key": "too_heavy", "title": "too heavy"}
    script = DASHBOARD_JS.read_text()
    assert "table.prune_rules" in script  # its columns come from the JSON ...
    assert not [rule.key for rule in planner.PRUNE_RULES if rule.key in script]  # ... alone


def test_a_report_of_results_from_before_a_rule_was_added_shows_no_share_for_it(extra_rule):
    old = dict.fromkeys(("total", *PRUNE_CATEGORIES), 0.25)  # a results.json of five rules
    column = {"first_cost_per_node": {"mean": None}, "second_cost_per_node": {"mean": None},
              "pruned": old, "significant": None}  # fmt: skip
    results = {"scenarios": {"ours": {"scenes": [], "total": column}}, "paper": {}}
    total = report.table2_markdown(results, "ours").splitlines()[2]
    cells = [cell.strip() for cell in total.strip("|").split("|")]
    assert cells[-3:] == ["25.0%", "-", "-"]  # planning failure, too heavy, significant
