"""A campaign's learning curve, scenes, preference patterns and Table 2 (read only)."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter

from mentalsim.factory.overview import campaign_list, campaign_scenes, learning_curve_fit
from mentalsim.factory.preference_patterns import campaign_patterns
from mentalsim.factory.simulation_statistics import PAPER_TABLE2, campaign_table2
from mentalsim.planner import PRUNE_RULES
from mentalsim_dashboard.deps import SessionDep

router = APIRouter(prefix="/api", tags=["campaigns"])
NOT_FOUND = {404: {"description": "no such campaign or scene"}}


@router.get("/campaigns")
def get_campaigns(session: SessionDep) -> list[dict[str, Any]]:
    """Every campaign, newest first (the campaign selector)."""
    return campaign_list(session)


@router.get("/campaigns/{name}/curve", responses=NOT_FOUND)
def get_curve(name: str, session: SessionDep) -> dict[str, Any]:
    """The learning curve (Fig. 14) with its least-squares line under ``fit``."""
    return learning_curve_fit(session, name)


@router.get("/campaigns/{name}/scenes", responses=NOT_FOUND)
def get_scenes(name: str, session: SessionDep) -> list[dict[str, Any]]:
    """The campaign's base scenes (the scene selector)."""
    return campaign_scenes(session, name)


@router.get("/campaigns/{name}/scenes/{index}/patterns", responses=NOT_FOUND)
def get_patterns(name: str, index: int, session: SessionDep) -> dict[str, Any]:
    """w_ij, the histogram of first-ranked sequences and the scene's outlines (Figs. 11-12)."""
    return campaign_patterns(session, name, index)


@router.get("/campaigns/{name}/table2", responses=NOT_FOUND)
def get_table2(name: str, session: SessionDep) -> dict[str, Any]:
    """The mental simulation statistics of Table 2, per scene and in total, with the paper's
    total beside them and the pruning rules (key and title, in column order) to draw."""
    return {
        **campaign_table2(session, name),
        "paper_total": PAPER_TABLE2["total"],
        "prune_rules": [{"key": rule.key, "title": rule.title} for rule in PRUNE_RULES],
    }
