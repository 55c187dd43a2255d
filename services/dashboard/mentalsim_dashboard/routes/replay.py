"""The 3-D replay: one order carried out in a stored or posted scene, with its trajectories.

The page asks once per side (the planner's order and the model's by default) with the same
scene and seed, so both sides meet the same noise; nothing is written to the database.
"""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Query
from pydantic import BaseModel, ConfigDict, Field, model_validator

from mentalsim.factory.replay import replay, stored_scene
from mentalsim.robust import DEFAULT_BUDGET
from mentalsim.scene import parse_scene
from mentalsim.whatif import STRATEGIES
from mentalsim_dashboard.deps import SessionDep, StateDep

router = APIRouter(prefix="/api", tags=["replay"])
#: The most seconds one replay may plan for (``order: "planner"``): the page's user waits.
MAX_BUDGET = 10.0
ERRORS = {
    404: {"description": "no such campaign or scene; order 'model' without a champion"},
    422: {"description": "a bad scene or order: the detail names the problem"},
    429: {"description": "as many replays as cores are being simulated already"},
}


class ReplayIn(BaseModel):
    """A scene (posted, or stored: ``campaign`` and ``scene_index``) and who orders it."""

    model_config = ConfigDict(extra="forbid")

    scene: dict[str, Any] | None = Field(
        None, description="a scene's JSON, boxes and cylinders (mentalsim.scene)"
    )
    campaign: str | None = None
    scene_index: Annotated[int, Field(ge=0)] | None = None
    order: list[str] | Annotated[str, Field(description=f"one of {', '.join(STRATEGIES)}")] = (
        "planner"
    )
    seed: Annotated[int, Field(ge=0, lt=2**32)] = 0

    @model_validator(mode="after")
    def _one_scene(self) -> ReplayIn:
        stored = self.campaign is not None and self.scene_index is not None
        partial = (self.campaign is None) != (self.scene_index is None)
        if (self.scene is not None) == stored or partial:
            raise ValueError("give either scene, or campaign and scene_index")
        return self


@router.post("/replay", responses=ERRORS)
def post_replay(
    body: ReplayIn,
    session: SessionDep,
    state: StateDep,
    budget: Annotated[
        float, Query(gt=0, le=MAX_BUDGET, description="seconds for planning (order=planner)")
    ] = DEFAULT_BUDGET,
) -> dict[str, Any]:
    """Carry out an order once in physics under the noise draw of ``seed``: the answer of
    ``POST /v1/simulate`` with trajectories, plus the scene and the geometry to draw it."""
    if body.scene is not None:
        scene = parse_scene(body.scene, files=False)
    else:
        scene = stored_scene(session, body.campaign, body.scene_index)
    planning = state.planning_pool() if body.order == "planner" else None
    with state.replay_slot():
        return replay(
            scene, body.order, seed=body.seed, champions=state.champions, time_budget=budget,
            executor=planning,
        )  # fmt: skip
