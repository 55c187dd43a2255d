"""The model registry: versions with their metrics; promote (roll back to) a version."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, HTTPException, Path

from mentalsim.storage import Model
from mentalsim.training import list_models, rollback, unpin
from mentalsim_api.deps import KeyDep, SessionDep, StateDep
from mentalsim_api.schemas import Message

router = APIRouter(tags=["models"])
ERRORS = {
    401: {"model": Message, "description": "missing or wrong X-API-Key"},
    404: {"model": Message, "description": "no such model version"},
    409: {"model": Message, "description": "the champion already, or not pinned"},
    422: {"model": Message, "description": "invalid request"},
}


@router.get("/v1/models", responses=ERRORS)
def get_models(session: SessionDep, object_set: str | None = None) -> list[dict[str, Any]]:
    """Model versions, newest first, with metrics, status and the reason for it."""
    return list_models(session, object_set)


Version = Annotated[int, Path(ge=1, le=2**31 - 1, description="a model version")]


def _change(state, version: int, change) -> dict[str, Any]:
    """Apply ``change`` (:func:`rollback` or :func:`unpin`) to ``version`` in one transaction;
    404 if there is no such version."""
    with state.sessions.begin() as session:
        if session.get(Model, version) is None:
            raise HTTPException(404, f"no model version {version}")
        row = change(session, version, actor="api")
        return {"version": row.version, "object_set": row.object_set, "status": row.status,
                "pinned": row.pinned}  # fmt: skip


@router.post("/v1/models/{version}/promote", dependencies=[KeyDep], responses=ERRORS)
def promote(version: Version, state: StateDep) -> dict[str, Any]:
    """Make ``version`` the champion of its object set (a rollback) and pin it: the trainer's
    gate keeps it until it is unpinned. The API serves it at once."""
    return _change(state, version, rollback)


@router.post("/v1/models/{version}/unpin", dependencies=[KeyDep], responses=ERRORS)
def unpin_model(version: Version, state: StateDep) -> dict[str, Any]:
    """Let the gate replace the pinned champion ``version`` again (409 if it is not pinned)."""
    return _change(state, version, unpin)
