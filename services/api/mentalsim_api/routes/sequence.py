"""``POST /v1/sequence``: a scene in, its removal sequence out (Section 5, anytime)."""

from __future__ import annotations

import time
from functools import partial
from typing import Annotated, Literal

from fastapi import APIRouter, Body, Query, Request

from mentalsim.robust import DEFAULT_BUDGET
from mentalsim.scene import object_set_key, parse_scene
from mentalsim.sequencing import VERIFY_BUDGET, decide
from mentalsim_api.admission import until_disconnect
from mentalsim_api.deps import StateDep
from mentalsim_api.openapi import scene_errors, scene_examples
from mentalsim_api.schemas import SceneIn, SequencePublic

router = APIRouter(tags=["sequence"])
ERRORS = scene_errors("mode", "invalid scene: the detail names the field that is wrong")


@router.post("/v1/sequence", responses=ERRORS)
async def post_sequence(
    request: Request,
    scene_in: Annotated[SceneIn, Body(openapi_examples=scene_examples())],
    state: StateDep,
    mode: Literal["auto", "plan", "model"] = "auto",
    budget: Annotated[
        float,
        Query(
            gt=0,
            le=600,
            description="seconds for the whole request, shared by its clusters in proportion to "
            "their objects: of verifying the model's order (auto, from a share of "
            f"{VERIFY_BUDGET:g} s) and of robust planning",
        ),
    ] = DEFAULT_BUDGET,
) -> SequencePublic:
    """The removal sequence of a scene: predicted by the champion of its object set, or, without
    one (``mode=auto``) or on request (``mode=plan``), planned by mental simulation: the order
    with the least expected damage under perception noise, with that damage and its lost
    objects. ``mode=auto`` simulates the predicted order once and plans instead if it loses an
    object or costs more than 2.0 a node (``verified``, ``fallback``); ``mode=model`` only
    predicts. A request that plans takes one of ``MENTALSIM_API_MAX_PLANS`` slots, or gets 429;
    its planning stops when its client disconnects."""
    start = time.perf_counter()  # the budget counts from here: parsing a scene takes time too
    work = partial(_answer, scene_in, state, mode, budget, start)
    if mode == "plan":  # its slot taken before parsing: a burst's excess costs nothing
        return await until_disconnect(request, work, state.admission, budget)
    return await until_disconnect(request, work)  # a slot taken if it must plan


def _answer(scene_in: SceneIn, state, mode, budget, start, stop) -> SequencePublic:
    scene = parse_scene(scene_in.to_scene_json())
    decision = decide(
        scene, mode=mode, champions=state.champions,
        time_budget=max(budget - (time.perf_counter() - start), 0.0),
        visibility=state.visibility, executor=state.planning_pool(),
        admit=None if mode == "plan" else partial(state.admission.slot, stop=stop), stop=stop,
    )  # fmt: skip
    versions = [c.model_version for c in decision.clusters if c.model_version is not None]
    planned = all(c.expected_damage is not None for c in decision.clusters)
    return SequencePublic(
        sequence=decision.sequence,
        method=decision.method,
        model_version=versions[0] if versions else None,
        object_set=object_set_key(o.type.name for o in scene.objects),
        clusters=[c.__dict__ for c in decision.clusters],
        fallback=decision.fallback,
        seconds=time.perf_counter() - start,
        expected_damage=sum(c.expected_damage for c in decision.clusters) if planned else None,
        lost_per_run=sum(c.lost_per_run for c in decision.clusters) if planned else None,
        verified=decision.verified,
    )
