"""Request and response schemas (the FastAPI template's ``XCreate`` / ``XPublic`` family).

Numbers are strict (a JSON ``false`` or ``"1"`` is not a number) and must be finite; unknown
fields are refused, so a typo is an error, not a silently ignored value. Everything else about
a scene (known types, the workspace, duplicate ids, interpenetration) is checked by
:func:`mentalsim.scene.parse_scene` and the physics, with the same messages as on the CLI.
"""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal

from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    StrictFloat,
    StrictInt,
    create_model,
    model_validator,
)

from mentalsim.cost import LOST_COST
from mentalsim.damage import BASELINES
from mentalsim.factory.jobs import CampaignSpec, Initial
from mentalsim.factory.storage import JobStatus, ModelStatus
from mentalsim.scenarios import BUILTIN_SCENARIOS
from mentalsim.sequencing import VERIFY_BUDGET, VERIFY_COST_PER_NODE
from mentalsim.whatif import REPLAY_FPS, STRATEGIES

MAX_OBJECTS = 12
#: Variant scenes one request may generate (batch 0: ``initial`` x ``variants``, about 0.1 s
#: each, generated inside the request) and a campaign may plan in all (``max_scenes`` x
#: ``variants`` jobs): bounds on what one authenticated call can make the factory do.
MAX_REQUEST_VARIANTS = 200
MAX_CAMPAIGN_JOBS = 20_000


def _finite(value: float) -> float:
    if not math.isfinite(value):
        raise ValueError("must be a finite number")
    return value


Number = Annotated[StrictFloat | StrictInt, AfterValidator(_finite)]
Vector3 = Annotated[list[Number], Field(min_length=3, max_length=3)]
Quaternion = Annotated[list[Number], Field(min_length=4, max_length=4)]
Name = Annotated[str, Field(min_length=1, max_length=200)]
Strategy = Literal[STRATEGIES]
ScenarioName = Literal[tuple(BUILTIN_SCENARIOS)]  # the scenario registry's names


class ObjectIn(BaseModel):
    model_config = ConfigDict(extra="forbid")

    id: Annotated[str, Field(min_length=1, max_length=64)]
    type: Name | None = None
    position: Vector3
    orientation: Quaternion = [0, 0, 0, 1]
    shape: Literal["box", "cylinder"] | None = None  # meshes are files: CLI and workers only
    size: Vector3 | None = None
    radius: Number | None = None
    height: Number | None = None
    mass: Number | None = None
    friction: Number | None = None


class SceneIn(BaseModel):
    model_config = ConfigDict(extra="forbid")

    scenario: ScenarioName
    objects: Annotated[list[ObjectIn], Field(min_length=1, max_length=MAX_OBJECTS)]

    def to_scene_json(self) -> dict:
        return self.model_dump(exclude_none=True)


class ClusterPublic(BaseModel):
    objects: list[str]
    object_set: str
    method: Literal["model", "plan"]
    sequence: list[str]
    confidences: list[list[float]]
    model_version: int | None
    plan_complete: bool | None = Field(
        description="plan: whether the nominal search finished within the cluster's share of "
        "the budget; false: the budget cut it short, and the answer is the best order found "
        "by then (see plan_source)"
    )
    plan_source: str | None = Field(
        None,
        description="plan: who proposed the answer: nominal, repetition k, runner-up, or "
        "nearest-first / highest-first (which won the race under noise, or, with fewer than "
        "3 runs, no search found an order in time)",
    )
    expected_damage: float | None = Field(
        None, description="plan: mean damage of the order carried out under perception noise"
    )
    damage_std: float | None = None
    lost_per_run: float | None = Field(
        None, description="plan: objects lost (or not removable) per run under noise"
    )
    runs: int | None = Field(None, description="plan: runs under noise behind these figures")
    model_sequence: list[str] | None = Field(
        None,
        description="the champion's predicted order; differs from sequence when verification "
        "rejected it",
    )
    verified: bool | None = Field(
        None,
        description="auto: whether the predicted order passed its nominal simulation (no lost "
        f"object, at most {VERIFY_COST_PER_NODE:g} a node); null: not simulated (mode=model, no "
        f"model, budget < {VERIFY_BUDGET:g} s)",
    )
    simulated_cost: float | None = Field(
        None, description="auto: summed node costs of the predicted order, simulated nominally"
    )
    simulated_lost: list[str] | None = Field(
        None, description="auto: objects the predicted order lost out of the workspace"
    )


class SequencePublic(BaseModel):
    sequence: list[str]
    method: Literal["model", "plan", "mixed"]
    model_version: int | None  # of the first cluster decided by a model
    object_set: str  # of the whole scene
    clusters: list[ClusterPublic]
    fallback: str | None = Field(
        description="why a cluster was planned in auto mode: no model, or the model's order "
        "failed its simulation"
    )
    seconds: float
    verified: bool | None = Field(
        None,
        description="auto: every predicted order that was simulated passed; false: one was "
        "rejected and planned instead; null: none was simulated",
    )
    expected_damage: float | None = Field(
        None, description="summed over the clusters, when every cluster was planned"
    )
    lost_per_run: float | None = Field(
        None, description="summed over the clusters, when every cluster was planned"
    )


class _RequestSize(BaseModel):
    """The API's own bound on a campaign request (admission, not campaign semantics)."""

    model_config = ConfigDict(extra="forbid")

    @model_validator(mode="after")
    def _bounded(self) -> _RequestSize:
        for what, size, limit in (
            ("initial x variants", self.initial * self.variants, MAX_REQUEST_VARIANTS),
            ("batch x variants", self.batch * self.variants, MAX_REQUEST_VARIANTS),
            ("max_scenes x variants", self.max_scenes * self.variants, MAX_CAMPAIGN_JOBS),
        ):
            if size > limit:
                raise ValueError(f"{what} is {size} variant scenes, more than {limit}")
        return self


def _spec_field(name: str) -> tuple[Any, Any]:
    field = CampaignSpec.__pydantic_fields__[name]
    return field.annotation, field


#: ``POST /v1/campaigns``: a trained campaign on a built-in scenario, with the options, bounds,
#: defaults and descriptions of :class:`mentalsim.factory.jobs.CampaignSpec` (validated there
#: again, by the same rules, when the route builds the spec) and the request-size bounds above.
CampaignCreate = create_model(
    "CampaignCreate",
    __base__=_RequestSize,
    __module__=__name__,
    name=_spec_field("name"),
    scenario=(ScenarioName, ...),
    initial=(Initial, 10),
    **{
        name: _spec_field(name)
        for name in (
            "batch",
            "max_scenes",
            "variants",
            "repetitions",
            "seed",
            "rejected_samples",
            "pair_weights",
        )
    },  # fmt: skip
)


class ScenesEnqueue(BaseModel):
    model_config = ConfigDict(extra="forbid")

    scenes: Annotated[list[SceneIn], Field(min_length=1, max_length=1000)]


class CampaignCreated(BaseModel):
    name: str
    object_set: list[str] = Field(description="the types of the campaign's scenes")
    params: dict[str, Any] = Field(description="the options it was created with")


class CampaignSummary(BaseModel):
    name: str
    scenario: str
    object_set: list[str]


class BatchState(BaseModel):
    jobs: int
    unfinished: int = Field(description="jobs queued or running")
    queued: int
    evaluated: bool


class CampaignState(BaseModel):
    batches: dict[int, BatchState] = Field(description="batch number -> its jobs")
    total_batches: int
    finished: bool


class PolicyPublic(BaseModel):
    rejected_samples: str
    pair_weights: str


class EvaluationPublic(BaseModel):
    batch: int
    training_scenes: int
    test_scenes: int
    tau_w_median: float | None
    tau_w_q1: float | None
    tau_w_q3: float | None
    champion_tau_w_median: float | None
    promoted: bool
    retrained: bool = Field(description="the evaluated model was fitted after this batch")
    model_version: int | None
    champion_version: int | None = Field(description="the champion it was compared with")
    champion_shipped: bool
    seconds: float


class Beaten(BaseModel):
    batch: int
    version: int | None


class AgainstShipped(BaseModel):
    version: int | None = Field(description="the shipped champion compared with")
    compared: int
    beaten: Beaten | None = Field(description="the first model that beat it")
    test_scenes: int
    min_test_scenes: int


class LearningCurve(BaseModel):
    """A campaign's progress and its learning curve: tau_w per evaluation (Fig. 14)."""

    campaign: str
    scenario: str
    object_set: list[str]
    params: dict[str, Any]
    policy: PolicyPublic | None = Field(description="trained campaigns: the training policy")
    state: CampaignState | None = Field(description="trained campaigns: jobs per batch")
    trainings_not_finished: list[int] = Field(description="batches being trained now")
    evaluations: list[EvaluationPublic]
    against_shipped: AgainstShipped | None


class ScenesQueued(BaseModel):
    jobs: list[int]
    sent: bool = Field(
        description="false: the broker refused them; they stay queued and a worker sends them"
    )
    replayed: bool = Field(description="a retry of an earlier post with the same Idempotency-Key")


class JobPublic(BaseModel):
    id: int
    status: JobStatus
    attempts: int
    worker: str | None = Field(description="host:pid of the worker that ran it last")
    seconds: float | None = Field(description="planning time of the last attempt")
    error: str | None


class ModelEventPublic(BaseModel):
    status: str
    reason: str
    actor: str
    at: str = Field(description="ISO 8601, seconds")


class ModelPublic(BaseModel):
    version: int
    object_set: str
    campaign_id: int | None = Field(description="null: a shipped champion")
    status: ModelStatus
    reason: str
    parent_version: int | None = Field(description="the champion it challenged")
    training_scenes: int
    metrics: dict[str, Any]
    pinned: bool
    created_at: str = Field(description="ISO 8601, seconds")
    history: list[ModelEventPublic] = Field(description="its status changes, oldest first")


class ModelChanged(BaseModel):
    version: int
    object_set: str
    status: ModelStatus
    pinned: bool


class Health(BaseModel):
    status: Literal["alive"]


class Readiness(BaseModel):
    ready: bool
    database: str = Field(description="ok, or unreachable: why")
    broker: str = Field(description="ok, or unreachable: why")
    models: str | None = Field(None, description="the champions in the registry")


class Message(BaseModel):
    """The body of every 4xx and 5xx answer the API gives (its exception handlers')."""

    detail: str = Field(description="what is wrong, naming the field or the setting")


class SimulateIn(BaseModel):
    """``POST /v1/simulate``: a scene and the order to carry out in it (issue 17)."""

    model_config = ConfigDict(extra="forbid")

    scene: SceneIn
    order: list[Annotated[str, Field(min_length=1, max_length=64)]] | Strategy = Field(
        description="the objects' ids in removal order, or who picks it: planner (robust "
        "planning, Section 3), model (the champion of the object set) or a baseline "
        f"({', '.join(BASELINES)})"
    )
    seed: Annotated[StrictInt, Field(ge=0, le=2**32 - 1)] = Field(
        0, description="the perception and grasp noise draw (as damage.execute's rng)"
    )
    trajectories: bool = Field(
        False, description=f"also every step's sampled poses, {REPLAY_FPS:g} frames per second"
    )


class StepPublic(BaseModel):
    object: str
    outcome: Literal["removed", "pushed", "no_grasp", "failed"] = Field(
        description="removed; pushed away (tried again after the others); no plannable grasp; "
        "failed (pushed or no grasp at its second try: left in the scene)"
    )
    cost: float | None = Field(description="its node cost (Eq. 3.1); null: not a node")
    lost: list[str] = Field(description="objects this step pushed out of the workspace")
    frames: dict[str, list[list[float] | None]] | None = Field(
        None,
        description="trajectories=true: object id (and gripper) -> poses (x, y, z, qx, qy, qz, "
        "qw) per frame; null: out of the scene",
    )


class ReplayPublic(BaseModel):
    fps: float
    start: dict[str, list[float]] = Field(description="each object's settled pose at the start")


class SimulationPublic(BaseModel):
    order: list[str] = Field(description="the order carried out, as asked or as picked")
    strategy: str = Field(description="given, planner, model or the baseline's name")
    seed: int
    sequence: list[str] = Field(description="the order as carried out (pushed objects later)")
    node_costs: list[float]
    cost: float = Field(description="summed node costs")
    lost: list[str]
    failures: list[str]
    damage: float = Field(description=f"cost plus {LOST_COST:g} per lost object")
    steps: list[StepPublic]
    seconds: float
    replay: ReplayPublic | None = None
