"""Anytime deployment (Section 5): the removal sequence of a perceived scene, now.

With a champion model for the scene's object set, the sequence is predicted from the scene
features in milliseconds (Section 4); without one, mental simulation plans it within a time
budget (Sections 2-3), robustly: the order with the least expected damage under the noise a
real robot meets (:func:`mentalsim.robust.plan_robust`). Scenes of more than four objects are
split into clusters (Section 6.1.3) and each cluster is decided on its own: a cluster with a
model is predicted from the features of its own objects, one without is planned with every
object still in the scene. The time budget is the whole scene's: each cluster gets what is left
of it in proportion to its objects (S1), and a cluster whose plan the budget cuts short says
so (``plan_complete``, ``plan_source``).

In ``auto`` mode a predicted order is *verified* before it is answered, when the budget allows
(:data:`VERIFY_BUDGET`): carried out once in physics without noise
(:func:`mentalsim.damage.execute`, the removal the planner simulates), from the state the
previous clusters left. If it loses an object, cannot remove one, or costs more than
:data:`VERIFY_COST_PER_NODE` per node, the cluster is planned instead with what remains of its
share of the budget, and the answer says why.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from contextlib import AbstractContextManager, ExitStack
from dataclasses import asdict, dataclass, field
from functools import partial

import numpy as np

from mentalsim.clustering import by_cluster
from mentalsim.damage import Execution, execute
from mentalsim.errors import MentalsimError, NotFoundError, StoppedError, UnavailableError
from mentalsim.features import encoding_of, scene_features
from mentalsim.metrics import ranks_to_order
from mentalsim.noise import NOISELESS, NoiseDraw
from mentalsim.planner import SIGNIFICANT_COST
from mentalsim.ranking import PairwiseRanker
from mentalsim.robust import DEFAULT_BUDGET, Stop, plan_robust
from mentalsim.scene import Scene, object_set_key

MODES = ("auto", "plan", "model")

#: A verified order may cost at most this much per node, the paper's threshold of significant
#: movement (Table 2). An order that moves nothing costs exactly 1 a node; on 56 generated
#: 4-object scenes of both scenarios this rule kept 155 of the 174 orders within 0.5 of the
#: cheapest and rejected all 968 orders more than 5 worse than it (most of them lose an object).
VERIFY_COST_PER_NODE = SIGNIFICANT_COST
#: The least share of the budget (seconds) a cluster needs for its predicted order to be
#: verified: the slowest
#: nominal run of a 4-object scene measured (0.25 s; median 0.06 s) with some room.
VERIFY_BUDGET = 0.3

#: object set key -> (model version, model) of its champion, or None
Champions = Callable[[str], tuple[int, PairwiseRanker] | None]


class NoModelError(NotFoundError):
    """``mode=model`` and no champion exists for an object set."""


@dataclass
class ClusterDecision:
    objects: list[str]  # in canonical label order
    object_set: str
    method: str  # "model" | "plan"
    sequence: list[str]
    confidences: list[list[float]]  # P(row removed before column), objects x objects
    model_version: int | None = None
    plan_complete: bool | None = None  # plan: whether the nominal search finished in its budget
    plan_source: str | None = None  # plan: who proposed the answer ("nominal", "nearest-first")
    expected_damage: float | None = None  # plan: mean damage of the order carried out under noise
    damage_std: float | None = None
    lost_per_run: float | None = None  # plan: objects lost (or not removable) per run
    runs: int | None = None  # plan: runs under noise behind these figures
    model_sequence: list[str] | None = None  # the champion's predicted order
    verified: bool | None = None  # auto: the prediction passed (True) or failed (False) a run
    simulated_cost: float | None = None  # auto: the predicted order's cost, carried out nominally
    simulated_lost: list[str] | None = None  # auto: objects that run lost


@dataclass
class Decision:
    sequence: list[str]
    method: str  # "model", "plan" or "mixed"
    clusters: list[ClusterDecision] = field(default_factory=list)
    fallback: str | None = None  # why planning was used in auto mode
    seconds: float = 0.0
    verified: bool | None = None  # every verified prediction passed; None: none was verified

    def to_dict(self) -> dict:
        return asdict(self)


def _predict(scene: Scene, model: PairwiseRanker, visibility) -> tuple[list[str], np.ndarray]:
    """The model's order from the scene's features in the encoding the model was trained on."""
    features = scene_features(
        scene,
        encoding=encoding_of(model.feature_names_in_),
        visibility=visibility(scene) if visibility else None,
    )
    pairs = model.predict_proba_pairs(features.values[None, :])
    order = ranks_to_order(model.rank_pairs(pairs)[0])
    return [scene.ids[i] for i in order], pairs[0]


def _plan_matrix(sequence: list[str], objects: list[str]) -> np.ndarray:
    """Confidences of a single plan: 1 where the row comes first, 0 otherwise."""
    position = {o: k for k, o in enumerate(sequence)}
    n = len(objects)
    return np.array(
        [[float(i != j and position[a] < position[b]) for j, b in enumerate(objects)]
         for i, a in enumerate(objects)]
    ).reshape(n, n)  # fmt: skip


def _verify(
    scene: Scene, sequence: list[str], active: list[str], seed: int
) -> tuple[Execution, str | None]:
    """The predicted ``sequence`` carried out once without noise, and what is wrong with it
    (``None``: it is kept)."""
    run = execute(scene, sequence, draw=NoiseDraw(NOISELESS, (seed,)), active=active)
    nodes = len(run.node_costs)
    if run.lost:
        return run, f"loses {', '.join(run.lost)}"
    if run.failures:
        return run, f"cannot remove {', '.join(run.failures)}"
    if run.cost > VERIFY_COST_PER_NODE * nodes:
        return run, (
            f"costs {run.cost:.2f} over {nodes} nodes (more than {VERIFY_COST_PER_NODE:g} a node)"
        )
    return run, None


def _plan(
    scene, sub, key, *, seed, time_budget, executor, reserve, stop
) -> tuple[ClusterDecision, dict]:
    """The robust plan of cluster ``sub`` in ``scene``, and where it leaves the other objects;
    ``reserve()`` first takes the request's planning slot."""
    reserve()
    result = plan_robust(
        scene, seed=seed, active=sub.ids, time_budget=time_budget, executor=executor, stop=stop
    )
    if stop is not None and stop.is_set():
        raise StoppedError("planning stopped before its answer: the caller went away")
    if result.sequence is None:
        raise MentalsimError(f"no removal sequence exists for objects {sub.ids}")
    finite = result.runs > 0
    decision = ClusterDecision(
        sub.ids, key, "plan", result.sequence, _plan_matrix(result.sequence, sub.ids).tolist(),
        plan_complete=result.complete, plan_source=result.source,
        expected_damage=result.expected_damage if finite else None,
        damage_std=result.damage_std if finite else None,
        lost_per_run=result.lost_per_run if finite else None,
        runs=result.runs,
    )  # fmt: skip
    return decision, result.final_poses


def _predicted(
    scene, sub, key, champion, *, verify, seed, time_budget, executor, visibility, reserve, stop
):
    """Cluster ``sub``'s order predicted by ``champion``; with ``verify``, carried out once in
    ``scene`` and planned instead if it fails. Returns the decision, where it leaves the other
    objects, and why the prediction was rejected (``None``: kept, or not verified)."""
    start = time.perf_counter()
    version, model = champion
    sequence, matrix = _predict(sub, model, visibility)
    decision = ClusterDecision(
        sub.ids, key, "model", sequence, matrix.tolist(), version, model_sequence=sequence
    )
    if not verify:
        return decision, {}, None  # predicted, not simulated: the other objects keep their poses
    run, problem = _verify(scene, sequence, sub.ids, seed)
    final, reason = run.final_poses, None
    if problem is not None:
        reason = (
            f"model v{version}'s order {' -> '.join(sequence)} {problem} when simulated: "
            "planned by mental simulation"
        )
        left = max(time_budget - (time.perf_counter() - start), 0.0)
        decision, final = _plan(
            scene, sub, key, seed=seed, time_budget=left, executor=executor, reserve=reserve,
            stop=stop,
        )  # fmt: skip
        decision.model_sequence = sequence
    decision.verified = problem is None
    decision.simulated_cost = run.cost
    decision.simulated_lost = list(run.lost)
    return decision, final, reason


def decide(
    scene: Scene,
    *,
    mode: str = "auto",
    champions: Champions,
    time_budget: float = DEFAULT_BUDGET,
    seed: int = 0,
    visibility=None,
    executor=None,
    admit: Callable[[float], AbstractContextManager] | None = None,
    stop: Stop | None = None,
) -> Decision:
    """The removal sequence of ``scene`` and how it was decided.

    Parameters
    ----------
    mode : {"auto", "plan", "model"}
        ``auto`` predicts where a champion exists, verifies the prediction when
        ``time_budget`` is at least :data:`VERIFY_BUDGET` and plans where there is no champion
        or the prediction failed; ``plan`` always plans; ``model`` only predicts (no
        simulation) and raises :class:`NoModelError` without a champion.
    champions : callable
        Object set key -> ``(version, model)`` of its champion, or ``None``; it may raise
        :class:`mentalsim.errors.UnavailableError` (the registry is down): ``auto`` then plans
        and says so, ``model`` raises it.
    time_budget : float
        Seconds for the whole scene. Each cluster gets the budget left in proportion to its
        share of the objects left: for the verification and the robust plan after it, or for
        the robust plan alone.
    visibility : callable, optional
        Scene -> visibility calibration, to reuse calibrations between calls.
    executor : concurrent.futures.Executor, optional
        A process pool for the robust plans (default: one per call, a process per core).
    admit : callable, optional
        Seconds left of the budget -> a context manager, entered before the first cluster is
        planned and held until the end; it may raise to refuse the planning (the API's 429).
    stop : mentalsim.robust.Stop, optional
        Set by the caller to abandon the request: the robust plans stop within
        0.1 s and :class:`StoppedError` is raised.
    """
    if mode not in MODES:
        raise MentalsimError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
    start = time.perf_counter()
    deadline = start + time_budget
    missing, rejected, unreachable = [], [], []  # object sets, rejected orders, registry errors
    with ExitStack() as held:
        step = partial(
            _decide_cluster, scene=scene, mode=mode, champions=champions, deadline=deadline,
            seed=seed, visibility=visibility, executor=executor, stop=stop,
            reserve=partial(_reserve, admit, held, deadline, []),
            notes=(missing, rejected, unreachable),
        )  # fmt: skip
        decisions = by_cluster(scene, step)
    reasons = [
        f"no model for object set {', '.join(sorted(set(missing)))}: planned by mental simulation"
    ] if missing else []  # fmt: skip
    reasons += [f"{problem}: planned by mental simulation" for problem in sorted(set(unreachable))]
    return _combined(decisions, "; ".join(reasons + rejected) or None, time.perf_counter() - start)


def _decide_cluster(
    current,
    group,
    *,
    scene,
    mode,
    champions,
    deadline,
    seed,
    visibility,
    executor,
    reserve,
    stop,
    notes,
) -> tuple[ClusterDecision, dict]:
    """Cluster ``group`` of ``scene`` decided in ``current`` (the earlier clusters removed, the
    others where they left them) with the budget left in proportion to its share of the objects
    left: the decision and where it leaves the others. ``notes`` gathers why clusters were
    planned: object sets without a model, rejected orders, registry errors."""
    missing, rejected, unreachable = notes
    share = max(deadline - time.perf_counter(), 0.0) * len(group) / len(current.objects)
    sub = scene.with_objects(scene.object(i) for i in group)
    key = object_set_key(o.type.name for o in sub.objects)
    champion = _champion(champions, key, mode, unreachable)
    if champion is None:
        if mode == "auto" and not unreachable:
            missing.append(key)
        return _plan(
            current, sub, key, seed=seed, time_budget=share, executor=executor, reserve=reserve,
            stop=stop,
        )  # fmt: skip
    decision, final, reason = _predicted(
        current, sub, key, champion, seed=seed, time_budget=share,
        verify=mode == "auto" and share >= VERIFY_BUDGET,
        executor=executor, visibility=visibility, reserve=reserve, stop=stop,
    )  # fmt: skip
    if reason is not None:
        rejected.append(reason)
    return decision, final


def _reserve(admit, held: ExitStack, deadline: float, slot: list) -> None:
    """Enter the planning slot (``admit``) once, when the first cluster is planned; ``held``
    keeps it until the scene's end."""
    if admit is not None and not slot:
        slot.append(held.enter_context(admit(max(deadline - time.perf_counter(), 0.0))))


def _champion(champions: Champions, key: str, mode: str, unreachable: list[str]):
    """The champion of object set ``key`` for ``mode`` (None: plan). A registry that does not
    answer is noted in ``unreachable`` in auto mode (planning needs no registry)."""
    try:
        champion = None if mode == "plan" else champions(key)
    except UnavailableError as error:
        if mode == "model":
            raise
        unreachable.append(str(error))
        return None
    if champion is None and mode == "model":
        raise NoModelError(f"no model for object set {key!r}: train one or use mode=plan")
    return champion


def _combined(decisions: list[ClusterDecision], fallback: str | None, seconds: float) -> Decision:
    """The scene's decision from its clusters' in turn."""
    methods = {d.method for d in decisions}
    checks = [d.verified for d in decisions if d.verified is not None]
    return Decision(
        sequence=[i for d in decisions for i in d.sequence],
        method=methods.pop() if len(methods) == 1 else "mixed",
        clusters=decisions,
        fallback=fallback,
        seconds=seconds,
        verified=all(checks) if checks else None,
    )
