"""Anytime deployment (Section 5): the removal sequence of a perceived scene, now.

With a champion model for the scene's object set, the sequence is predicted from the scene
features in milliseconds (Section 4); without one, mental simulation plans it within a time
budget (Sections 2-3), robustly: the order with the least expected damage under the noise a
real robot meets (:func:`mentalsim.robust.plan_robust`). Scenes of more than four objects are
split into clusters (Section 6.1.3) and each cluster is decided on its own: a cluster with a
model is predicted from the features of its own objects, one without is planned with every
object still in the scene.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import numpy as np

from mentalsim.clustering import MAX_CLUSTER, clusters
from mentalsim.errors import MentalsimError
from mentalsim.features import encoding_of, scene_features
from mentalsim.metrics import ranks_to_order
from mentalsim.ranking import RPCRanker
from mentalsim.robust import DEFAULT_BUDGET, plan_robust
from mentalsim.scene import Scene
from mentalsim.training import object_set_key

MODES = ("auto", "plan", "model")

#: object set key -> (model version, model) of its champion, or None
Champions = Callable[[str], tuple[int, RPCRanker] | None]


class NoModelError(MentalsimError):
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
    expected_damage: float | None = None  # plan: mean damage of the order carried out under noise
    damage_std: float | None = None
    lost_per_run: float | None = None  # plan: objects lost (or not removable) per run
    runs: int | None = None  # plan: runs under noise behind these figures


@dataclass
class Decision:
    sequence: list[str]
    method: str  # "model", "plan" or "mixed"
    clusters: list[ClusterDecision] = field(default_factory=list)
    fallback: str | None = None  # why planning was used in auto mode
    seconds: float = 0.0

    def to_dict(self) -> dict:
        return asdict(self)


def _predict(scene: Scene, model: RPCRanker, visibility) -> tuple[list[str], np.ndarray]:
    """The model's order from the scene's features in the encoding the model was trained on."""
    features = scene_features(
        scene,
        encoding=encoding_of(model.feature_names_in_),
        visibility=visibility(scene) if visibility else None,
    )
    x = features.values[None, :]
    order = ranks_to_order(model.predict(x)[0])
    return [scene.ids[i] for i in order], model.predict_proba_pairs(x)[0]


def _plan_matrix(sequence: list[str], objects: list[str]) -> np.ndarray:
    """Confidences of a single plan: 1 where the row comes first, 0 otherwise."""
    position = {o: k for k, o in enumerate(sequence)}
    n = len(objects)
    return np.array(
        [[float(i != j and position[a] < position[b]) for j, b in enumerate(objects)]
         for i, a in enumerate(objects)]
    ).reshape(n, n)  # fmt: skip


def decide(
    scene: Scene,
    *,
    mode: str = "auto",
    champions: Champions,
    time_budget: float = DEFAULT_BUDGET,
    seed: int = 0,
    visibility=None,
    executor=None,
) -> Decision:
    """The removal sequence of ``scene`` and how it was decided.

    Parameters
    ----------
    mode : {"auto", "plan", "model"}
        ``auto`` predicts where a champion exists and plans elsewhere; ``plan`` always plans;
        ``model`` never plans and raises :class:`NoModelError` without a champion.
    champions : callable
        Object set key -> ``(version, model)`` of its champion, or ``None``.
    time_budget : float
        Seconds each planned cluster's robust plan may take.
    visibility : callable, optional
        Scene -> visibility calibration, to reuse calibrations between calls.
    executor : concurrent.futures.Executor, optional
        A process pool for the robust plans (default: one per call, a process per core).
    """
    if mode not in MODES:
        raise MentalsimError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
    start = time.perf_counter()
    groups = clusters(scene) if len(scene.objects) > MAX_CLUSTER else [scene.ids]
    current = scene
    decisions: list[ClusterDecision] = []
    missing: list[str] = []
    for group in groups:
        sub = scene.with_objects(scene.object(i) for i in group)
        key = object_set_key(o.type.name for o in sub.objects)
        champion = None if mode == "plan" else champions(key)
        if champion is None and mode == "model":
            raise NoModelError(f"no model for object set {key!r}: train one or use mode=plan")
        if champion is not None:
            version, model = champion
            sequence, matrix = _predict(sub, model, visibility)
            decisions.append(
                ClusterDecision(sub.ids, key, "model", sequence, matrix.tolist(), version)
            )
            final = {}  # predicted, not simulated: the other objects keep their poses
        else:
            if mode == "auto":
                missing.append(key)
            result = plan_robust(
                current, seed=seed, active=sub.ids, time_budget=time_budget, executor=executor
            )
            if result.sequence is None:
                raise MentalsimError(f"no removal sequence exists for objects {sub.ids}")
            sequence = result.sequence
            finite = result.runs > 0
            decisions.append(
                ClusterDecision(
                    sub.ids, key, "plan", sequence, _plan_matrix(sequence, sub.ids).tolist(),
                    plan_complete=result.nominal.complete if result.nominal else None,
                    expected_damage=result.expected_damage if finite else None,
                    damage_std=result.damage_std if finite else None,
                    lost_per_run=result.lost_per_run if finite else None,
                    runs=result.runs,
                )
            )  # fmt: skip
            final = result.final_poses
        removed = set(group)
        left = [o for o in current.objects if o.id not in removed]
        if left:
            current = current.with_objects(
                o.with_pose(final[o.id][:3], final[o.id][3:]) if o.id in final else o for o in left
            )
    methods = {d.method for d in decisions}
    return Decision(
        sequence=[i for d in decisions for i in d.sequence],
        method=methods.pop() if len(methods) == 1 else "mixed",
        clusters=decisions,
        fallback=(
            f"no model for object set {', '.join(sorted(set(missing)))}: planned by mental "
            "simulation"
            if missing
            else None
        ),
        seconds=time.perf_counter() - start,
    )
