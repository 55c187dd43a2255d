"""``POST /v1/sequence``: a scene in, its removal sequence out (Section 5, anytime)."""

from __future__ import annotations

from typing import Annotated, Literal

from fastapi import APIRouter, Query

from mentalsim.scene import parse_scene
from mentalsim.sequencing import decide
from mentalsim.training import object_set_key
from mentalsim_api.deps import StateDep
from mentalsim_api.schemas import Message, SceneIn, SequencePublic

router = APIRouter(tags=["sequence"])
ERRORS = {
    400: {"model": Message, "description": "malformed JSON"},
    404: {"model": Message, "description": "mode=model and no model for the object set"},
    413: {"model": Message, "description": "body too large"},
    422: {"model": Message, "description": "invalid scene, with the field that is wrong"},
}


@router.post("/v1/sequence", response_model=SequencePublic, responses=ERRORS)
def post_sequence(
    scene_in: SceneIn,
    state: StateDep,
    mode: Literal["auto", "plan", "model"] = "auto",
    budget: Annotated[float, Query(gt=0, le=600, description="planning seconds")] = 10.0,
) -> SequencePublic:
    """The removal sequence of a scene: predicted by the champion of its object set, or, without
    one (``mode=auto``) or on request (``mode=plan``), planned by mental simulation."""
    scene = parse_scene(scene_in.to_scene_json())
    decision = decide(
        scene, mode=mode, champions=state.champions, time_budget=budget,
        visibility=state.visibility,
    )  # fmt: skip
    versions = [c.model_version for c in decision.clusters if c.model_version is not None]
    return SequencePublic(
        sequence=decision.sequence,
        method=decision.method,
        model_version=versions[0] if versions else None,
        object_set=object_set_key(o.type.name for o in scene.objects),
        clusters=[c.__dict__ for c in decision.clusters],
        fallback=decision.fallback,
        seconds=decision.seconds,
    )
