"""The model registry: versions with their metrics; promote (roll back to) or unpin a version."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, HTTPException, Path

from mentalsim.factory.registry import list_models, rollback, unpin
from mentalsim.factory.storage import Model
from mentalsim_api.deps import KeyDep, SessionDep, StateDep
from mentalsim_api.openapi import errors
from mentalsim_api.schemas import ModelChanged, ModelPublic

router = APIRouter(tags=["models"])
NO_VERSION = {404: "no such model version"}
CONCURRENT = "; or a concurrent request changed it first"


@router.get("/v1/models", responses=errors(422, 503))
def get_models(session: SessionDep, object_set: str | None = None) -> list[ModelPublic]:
    """Model versions, newest first, with metrics, status and the reason for it."""
    return list_models(session, object_set)


Version = Annotated[int, Path(ge=1, le=2**31 - 1, description="a model version")]


def _change(state, version: int, change) -> ModelChanged:
    """Apply ``change`` (:func:`rollback` or :func:`unpin`) to ``version`` in one transaction;
    404 if there is no such version."""
    with state.sessions.begin() as session:
        if session.get(Model, version) is None:
            raise HTTPException(404, f"no model version {version}")
        row = change(session, version, actor="api")
        return ModelChanged(
            version=row.version, object_set=row.object_set, status=row.status, pinned=row.pinned
        )


@router.post(
    "/v1/models/{version}/promote", dependencies=[KeyDep],
    responses=errors(401, 422, 503, own=NO_VERSION | {409: "the champion already" + CONCURRENT}),
)  # fmt: skip
def promote(version: Version, state: StateDep) -> ModelChanged:
    """Make ``version`` the champion of its object set (a rollback) and pin it: the trainer's
    gate keeps it until it is unpinned. The API serves it at once."""
    return _change(state, version, rollback)


@router.post(
    "/v1/models/{version}/unpin", dependencies=[KeyDep],
    responses=errors(401, 422, 503, own=NO_VERSION | {409: "not pinned" + CONCURRENT}),
)  # fmt: skip
def unpin_model(version: Version, state: StateDep) -> ModelChanged:
    """Let the gate replace the pinned champion ``version`` again (409 if it is not pinned)."""
    return _change(state, version, unpin)
