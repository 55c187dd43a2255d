"""Mental simulation statistics: the numbers of Table 2 (Section 6.2.3).

Per planning repetition: the mean cost per node of the first- and of the second-ranked
sequence, the share of the tree's nodes pruned in each category of Section 6.1.4, and the share
of nodes with significant movement (simulated nodes costing more than
:data:`mentalsim.planner.SIGNIFICANT_COST`). Table 2 gives the mean (and for the costs the
standard deviation) of these over all repetitions of a scene, and over all scenes in total.
A repetition is any mapping with the fields of :class:`mentalsim.planner.PlanResult`
(``PlanResult.to_dict()`` or a stored sample).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np
from sqlalchemy.orm import Session

from mentalsim.factory.campaigns import find_campaign
from mentalsim.factory.storage import Sample, Scene, Variant, campaign_variants
from mentalsim.planner import PRUNE_CATEGORIES, PRUNE_RULES, pruned_counts

# Table 2 of the paper: scenes 1-4 and the total (costs: mean, std; shares: fractions); each
# rule's share from its ``PruneRule.paper_shares`` (None for a rule the paper has not).
PAPER_TABLE2: dict[str, dict[str, Any]] = {
    column: {
        "first_cost_per_node": {"mean": first[0], "std": first[1]},
        "second_cost_per_node": {"mean": second[0], "std": second[1]},
        "pruned": {"total": pruned_total} | {
            rule.key: None if rule.paper_shares is None else rule.paper_shares[k]
            for rule in PRUNE_RULES
        },
        "significant": significant,
    }
    for k, (column, first, second, pruned_total, significant) in enumerate((
        ("1", (1.008, 0.008), (1.337, 0.868), 0.348, 0.138),
        ("2", (1.208, 0.074), (1.429, 0.326), 0.504, 0.119),
        ("3", (1.349, 0.359), (1.700, 1.728), 0.583, 0.148),
        ("4", (1.975, 0.321), (3.764, 7.393), 0.619, 0.189),
        ("total", (1.382, 0.435), (2.051, 3.878), 0.513, 0.149),
    ))
}  # fmt: skip


def _mean_std(values: list[float]) -> dict[str, float | None]:
    if not values:
        return {"mean": None, "std": None}
    return {"mean": float(np.mean(values)), "std": float(np.std(values))}


def table2(plans: Iterable[Mapping[str, Any]]) -> dict[str, Any]:
    """Table 2's column for a set of planning repetitions.

    A repetition without a sequence (nothing feasible) counts for the pruning shares only; the
    second-ranked cost per node only counts repetitions that found a second sequence.
    """
    first, second, significant = [], [], []
    pruned = {key: [] for key in ("total", *PRUNE_CATEGORIES)}
    count = 0
    for p in plans:
        count += 1
        costs, second_costs = p["node_costs"], p["second_node_costs"]
        if costs:
            first.append(sum(costs) / len(costs))
        if second_costs:
            second.append(sum(second_costs) / len(second_costs))
        total = p["total_nodes"]
        if not total:
            continue
        for key, nodes in pruned_counts(p["pruned"]).items():
            pruned[key].append(nodes / total)
        pruned["total"].append(sum(p["pruned"].values()) / total)
        significant.append(p["significant_nodes"] / total)
    return {
        "repetitions": count,
        "first_cost_per_node": _mean_std(first),
        "second_cost_per_node": _mean_std(second),
        "pruned": {key: float(np.mean(v)) if v else None for key, v in pruned.items()},
        "significant": float(np.mean(significant)) if significant else None,
    }


_FIELDS = ("node_costs", "second_node_costs", "pruned", "total_nodes", "significant_nodes")


def stored_plans(session: Session, campaign_id: int) -> dict[int, list[dict[str, Any]]]:
    """A campaign's stored repetitions per base scene index, in (scene, variant, repetition)
    order, with the fields :func:`table2` reads."""
    rows = session.execute(
        campaign_variants(campaign_id, Scene.index, *(getattr(Sample, name) for name in _FIELDS))
        .join(Sample, Sample.variant_id == Variant.id)
        .order_by(Scene.index, Variant.variant, Sample.repetition)
    )
    by_scene: dict[int, list[dict[str, Any]]] = {}
    for index, *values in rows:
        by_scene.setdefault(index, []).append(dict(zip(_FIELDS, values, strict=True)))
    return by_scene


def campaign_table2(session: Session, campaign_name: str) -> dict[str, Any]:
    """Table 2 of a campaign from its stored samples: one entry per scene (the paper's columns,
    the dashboard's rows) and the total.

    Raises :class:`mentalsim.factory.campaigns.CampaignError` for an unknown campaign.
    """
    by_scene = stored_plans(session, find_campaign(session, campaign_name).id)
    everything = [p for plans in by_scene.values() for p in plans]
    return {
        "campaign": campaign_name,
        "scenes": [{"scene": index, **table2(plans)} for index, plans in by_scene.items()],
        "total": table2(everything),
    }
