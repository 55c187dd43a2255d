"""``POST /v1/simulate``: what an order does when carried out once (issue 17)."""

from __future__ import annotations

import time
from functools import partial
from typing import Annotated

from fastapi import APIRouter, Body, Query, Request

from mentalsim.robust import DEFAULT_BUDGET
from mentalsim.scene import parse_scene
from mentalsim.whatif import simulate
from mentalsim_api.admission import until_disconnect
from mentalsim_api.deps import StateDep
from mentalsim_api.openapi import scene_errors, scene_examples
from mentalsim_api.schemas import SimulateIn, SimulationPublic

router = APIRouter(tags=["simulate"])
ERRORS = scene_errors(
    "order", "invalid scene, or an order that is not the scene's objects: the detail names it"
)
EXAMPLES = {
    name: {**example, "value": {"scene": example["value"], "order": "planner", "seed": 0}}
    for name, example in scene_examples().items()
}


@router.post("/v1/simulate", responses=ERRORS)
async def post_simulate(
    request: Request,
    body: Annotated[SimulateIn, Body(openapi_examples=EXAMPLES)],
    state: StateDep,
    budget: Annotated[
        float,
        Query(gt=0, le=600, description="seconds for planning the order (order=planner)"),
    ] = DEFAULT_BUDGET,
) -> SimulationPublic:
    """Carry out an order in physics once, under the noise draw of ``seed``, as a robot would
    (``damage.execute``): each step's node cost, the objects lost and those that could not be
    removed, and with ``trajectories`` every step's sampled poses for a replay. The order is
    given, or picked by the planner, the champion model or a baseline. It takes one of the
    ``MENTALSIM_API_MAX_PLANS`` planning slots, or gets 429; its planning stops when its
    client disconnects."""
    start = time.perf_counter()
    work = partial(_answer, body, state, budget, start)
    return await until_disconnect(request, work, state.admission, budget)


def _answer(body: SimulateIn, state, budget, start, stop) -> SimulationPublic:
    scene = parse_scene(body.scene.to_scene_json())
    order = body.order if isinstance(body.order, str) else list(body.order)
    answer = simulate(
        scene, order, seed=body.seed, trajectories=body.trajectories,
        champions=state.champions, executor=state.planning_pool(),
        time_budget=max(budget - (time.perf_counter() - start), 0.0), stop=stop,
    )  # fmt: skip
    return SimulationPublic(**answer.to_dict(trajectories=body.trajectories))
