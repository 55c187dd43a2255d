"""The factory (jobs, throughput, queue depth, workers, host CPU), its history and the model
registry."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Query

from mentalsim.factory.overview import HISTORY_HOURS, factory_overview, night_history, registry
from mentalsim_dashboard.deps import SessionDep, StateDep

router = APIRouter(prefix="/api", tags=["factory"])


@router.get("/factory")
def get_factory(session: SessionDep, state: StateDep) -> dict[str, Any]:
    """Jobs by state, jobs per hour (last 10 min), queue depth and each worker's state."""
    return factory_overview(
        session, state.settings.redis_url, stale_after=state.settings.stale_after
    )


@router.get("/history")
def get_history(
    session: SessionDep,
    state: StateDep,
    hours: Annotated[float, Query(gt=0, le=24 * 7, description="how far back")] = HISTORY_HOURS,
) -> dict[str, Any]:
    """The night's history in 10-minute buckets: plans and jobs finished, workers per state,
    the latest state changes and the failed jobs with their reasons and scenes."""
    return night_history(session, stale_after=state.settings.stale_after, hours=hours)


@router.get("/models")
def get_models(session: SessionDep) -> list[dict[str, Any]]:
    """The model registry, newest first: τ_w, champion / rejected / retired and why."""
    return registry(session)


@router.get("/config")
def get_config(state: StateDep) -> dict[str, Any]:
    """What the page needs to know about the server: how often to poll."""
    return {"refresh_seconds": state.refresh}


@router.get("/healthz", include_in_schema=False)
def healthz() -> dict[str, str]:
    return {"status": "alive"}
