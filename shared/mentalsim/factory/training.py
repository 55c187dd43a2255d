"""Retraining, evaluation and the promotion gate of the learned strategy (Section 5, Algorithm 4
lines 6-8; Sections 6.2.6-6.2.7); the models and champions it stores are the registry's
(:mod:`mentalsim.factory.registry`).

After a batch of a campaign is planned, :func:`retrain` fits an RPC ranker (soft voting, no
preference weights, the configuration chosen in Section 6.2.6) on the features of the campaign's
training variants and the sequences of their samples (every variant weighing 1), with its ridge
strength chosen by cross-validation over the training base scenes, and evaluates it on the test
scenes: each test base scene has its **first-ranked sequence** (the most frequent over all its
samples) as reference and its own preference weights ``w_ij`` (Eq. 4.5, from all its samples);
the model's prediction on each variant's features gives a ``tau_w`` (Eq. 4.8-4.10), averaged per
scene; the evaluation keeps the median and quartiles over the test scenes. The current champion
of the object set is evaluated on the same test scenes; the new model is promoted if ``tau_w``
did not drop (new median >= champion median), unless the champion is held (pinned by hand, or
shipped and the test scenes fewer than :data:`SHIPPED_MIN_TEST_SCENES`); otherwise it is stored
as rejected, and what happens to the batch's samples is the campaign's :class:`Policy`:
``discard`` marks them rejected (kept for audit, excluded from later training and tests:
Algorithm 4 line 8), ``keep`` leaves them in the pool. When the training set is the champion's
own (a batch of test scenes only), the fit would reproduce the champion: it is not refitted,
only scored on the grown test set. With the ``regret`` pair weights every pairwise training
example weighs what getting that pair wrong costs in the planner's own search (beyond the paper,
:func:`training_rows`).

Crash safety: fitting and evaluating happen outside any transaction; one transaction then stores
the model, the evaluation, the status flips and the rejections. A trainer killed before that
commit leaves only a ``trainings`` row in state ``running`` and the old champion intact.
"""

from __future__ import annotations

import hashlib
import json
import os
import socket
import time
from collections import Counter
from dataclasses import dataclass, field, replace
from typing import Any, NamedTuple

import numpy as np
from sqlalchemy import select, update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session, sessionmaker

from mentalsim.errors import MentalsimError
from mentalsim.factory.registry import ModelError, champion_row, record_event
from mentalsim.factory.storage import (
    Campaign,
    Evaluation,
    Features,
    Model,
    ModelStatus,
    Sample,
    Scene,
    Training,
    TrainingStatus,
    Variant,
    utcnow,
)
from mentalsim.features import slot_names
from mentalsim.metrics import order_to_ranks, preference_weights, weighted_kendall_tau
from mentalsim.ranking import PairwiseRanker, RPCRankerCV, group_folds
from mentalsim.scene import object_set_key

#: The 2:1 training/testing split (Algorithm 4 line 3): every block of three consecutive base
#: scenes holds two training scenes and one test scene, shuffled per block by the seed.
_SPLIT_BLOCK = ("train", "train", "test")
_SPLIT_STREAM = 2024  # keeps the split's random stream apart from scene generation's

#: The C grid of the trainer's cross-validation (every training variant weighs 1 in all) and
#: its number of folds over the training base scenes.
CS = tuple(float(c) for c in np.logspace(-3, 2, 8))
FOLDS = 5

#: What happens to the samples of a batch whose model the gate rejected: ``discard`` leaves
#: them out of every later training and test (Algorithm 4 line 8), ``keep`` rejects only the
#: model and trains later models on them too. ``keep`` by default: on replayed runs its final
#: champions trained on more scenes and their orders did less damage (docs/trainer.md).
REJECTED_SAMPLES = ("discard", "keep")
DEFAULT_REJECTED_SAMPLES = "keep"
#: Weights of the pairwise training examples: ``none`` weighs every pair alike (the paper),
#: ``regret`` by what getting the pair wrong costs in the planner's search (:func:`training_rows`).
#: ``regret`` by default: on replays of both scenarios' 80-scene runs its final champions did
#: the least damage and lost the fewest objects under noise (docs/trainer.md).
PAIR_WEIGHTS = ("none", "regret")
DEFAULT_PAIR_WEIGHTS = "regret"
#: Damage units per unit of pair weight: ``1 + regret / REGRET_SCALE`` before normalisation, so
#: a pair whose inversion costs nothing weighs 1 and one that drops a box
#: (``planner.REGRET_CAP`` = 40) weighs 41.
REGRET_SCALE = 1.0
#: The pair classifiers of RPC: ``logistic`` (ridge logistic regression, the paper, C by grouped
#: cross-validation) or ``boosted_trees`` (:class:`mentalsim.boosting.BoostedRPCRanker`, beyond
#: the paper). The loop's trainer fits ``logistic`` (the paper's Algorithm 4, measured in
#: docs/trainer.md); the deployment fit of the shipped champions ``boosted_trees``: on 120
#: validation scenes per scenario its orders did 9 % (shelf) and 6 % (container) less damage
#: and lost fewer objects (docs/trainer.md).
BASES = ("logistic", "boosted_trees")
DEFAULT_DEPLOYMENT_BASE = "boosted_trees"
#: A shipped champion was chosen on 120 validation scenes of executed damage (docs/trainer.md);
#: a campaign's model replaces one only on at least this many test scenes: a median over the 3
#: of a demo says little (a 6-scene demo model once beat a 180-scene champion 1.000 to 0.933).
SHIPPED_MIN_TEST_SCENES = 20


@dataclass(frozen=True)
class Policy:
    """How a trained campaign trains (``campaigns.params``): ``rejected_samples`` (one of
    :data:`REJECTED_SAMPLES`) and ``pair_weights`` (one of :data:`PAIR_WEIGHTS`)."""

    rejected_samples: str = DEFAULT_REJECTED_SAMPLES
    pair_weights: str = DEFAULT_PAIR_WEIGHTS

    @classmethod
    def of(cls, params: dict[str, Any]) -> Policy:
        """The policy of a campaign's ``params``; campaigns made before the policies had names
        discard rejected samples and weigh every pair alike."""
        return cls(params.get("rejected_samples", "discard"), params.get("pair_weights", "none"))

    @classmethod
    def named(cls, rejected_samples: str | None = None, pair_weights: str | None = None) -> Policy:
        """The policy of these names (None: the default); a :class:`PolicyError` names an
        unknown one."""
        default = cls()
        policy = cls(
            default.rejected_samples if rejected_samples is None else rejected_samples,
            default.pair_weights if pair_weights is None else pair_weights,
        )
        for option, value, known in (
            ("rejected-samples", policy.rejected_samples, REJECTED_SAMPLES),
            ("pair-weights", policy.pair_weights, PAIR_WEIGHTS),
        ):
            if value not in known:
                raise PolicyError(f"--{option} must be {' or '.join(known)}, got {value!r}")
        return policy


class PolicyError(MentalsimError):
    """A training policy has an unknown value."""


def scene_split(seed: int, index: int) -> str:
    """``train`` or ``test`` for base scene ``index``: deterministic for ``seed``, 2:1 in
    every block of three scenes, independent of how the scenes are batched."""
    block, slot = divmod(index, len(_SPLIT_BLOCK))
    rng = np.random.default_rng(np.random.SeedSequence([seed, _SPLIT_STREAM, block]))
    return _SPLIT_BLOCK[int(rng.permutation(len(_SPLIT_BLOCK))[slot])]


@dataclass
class SceneData:
    """One base scene's variants: features and, per variant, its samples' sequences."""

    index: int
    split: str
    batch: int
    features: list[np.ndarray] = field(default_factory=list)  # per variant, (n_features,)
    sequences: list[np.ndarray] = field(default_factory=list)  # per variant, (m, n_labels)
    # per variant, (n_labels, n_labels): Features.pair_regret in label slots; None: not known
    regrets: list[np.ndarray | None] = field(default_factory=list)


@dataclass
class CampaignData:
    labels: list[str]
    feature_names: list[str]
    scenes: list[SceneData]

    def split(self, name: str) -> list[SceneData]:
        return [s for s in self.scenes if s.split == name and s.sequences]


def load_campaign_data(
    session: Session, campaign_id: int, *, up_to_batch: int, include_rejected: bool = False
) -> CampaignData:
    """Features and non-rejected sample sequences of a campaign's batches ``<= up_to_batch``,
    as label slots: index k is the k-th object of the variant's label order
    (``Features.labels``). ``include_rejected`` also loads the samples the gate rejected (the
    whole data set, as Section 6.2.6 trains on it). Only variants whose feature names are
    those of the first variant are loaded: one object count, one feature encoding."""
    rows = session.execute(
        select(
            Scene.index,
            Scene.split,
            Scene.batch,
            Features.variant_id,
            Features.labels,
            Features.names,
        )
        .join(Variant, Variant.scene_id == Scene.id)
        .join(Features, Features.variant_id == Variant.id)
        .where(Scene.campaign_id == campaign_id, Scene.batch <= up_to_batch)
        .order_by(Scene.index, Variant.variant)
    ).all()
    if not rows:
        return CampaignData([], [], [])
    variant_ids = [r.variant_id for r in rows]
    values, regrets = {}, {}
    for variant_id, vector, regret in session.execute(
        select(Features.variant_id, Features.values, Features.pair_regret).where(
            Features.variant_id.in_(variant_ids)
        )
    ):
        values[variant_id] = vector
        regrets[variant_id] = None if regret is None else np.asarray(regret, dtype=float)
    sequences: dict[int, list[list[str]]] = {}
    kept = [Scene.campaign_id == campaign_id, Scene.batch <= up_to_batch]
    if not include_rejected:
        kept.append(Sample.rejected.is_(False))
    for variant_id, sequence in session.execute(
        select(Sample.variant_id, Sample.sequence)
        .join(Variant, Variant.id == Sample.variant_id)
        .join(Scene, Scene.id == Variant.scene_id)
        .where(*kept)
        .order_by(Sample.variant_id, Sample.repetition)
    ):
        if sequence:
            sequences.setdefault(variant_id, []).append(sequence)
    # labels are the label slots obj0, obj1, ... of the canonical order, not object ids: two
    # scenes name their two DHL boxes in either order, slot k is always the k-th in label order
    labels, names = slot_names(len(rows[0].labels)), rows[0].names
    scenes: dict[int, SceneData] = {}
    for r in rows:
        scene = scenes.setdefault(r.index, SceneData(r.index, r.split, r.batch))
        found = sequences.get(r.variant_id)
        if not found or r.names != names:
            continue  # no feasible plan stored (or other features): nothing to learn
        position = {object_id: k for k, object_id in enumerate(r.labels)}
        scene.features.append(np.asarray(values[r.variant_id], dtype=float))
        scene.sequences.append(np.array([[position[o] for o in s] for s in found], dtype=np.int64))
        scene.regrets.append(regrets[r.variant_id])
    return CampaignData(labels, list(names), list(scenes.values()))


class Rows(NamedTuple):
    """The training set of :func:`training_rows`, in the arguments of ``PairwiseRanker.fit``."""

    X: np.ndarray  # (n_rows, n_features)
    Y: np.ndarray  # (n_rows, n_labels), rankings
    weight: np.ndarray  # (n_rows,), sample_weight
    groups: np.ndarray  # (n_rows,), base scene index
    pair_weight: np.ndarray | None  # (n_rows, n_pairs) or None: every pair alike

    def take(self, index: np.ndarray) -> Rows:
        """The rows at ``index`` (of a fold)."""
        return Rows(*(None if column is None else column[index] for column in self))


def training_rows(data: CampaignData, pair_weights: str = "none") -> Rows:
    """The training set of the training scenes.

    One row per distinct (variant, sequence): the variant's features, the sequence as ranking,
    its share of the variant's samples as weight (every variant weighs 1 in all, however often
    it was planned) and the base scene's index as group.

    ``pair_weights="regret"`` (damage-aware training, beyond the paper) adds a weight per row
    and label pair: for the pair (i, j) with i before j in the row's sequence it is
    ``1 + pair_regret[j][i] / REGRET_SCALE``, what removing j before i costs more than the best
    order in the variant's nominal exhaustive search (``Features.pair_regret``), so a pair
    whose inversion costs nothing weighs 1 and one whose inversion drops a box up to 41. A
    variant without regrets (planned before they were stored) weighs 1 on every pair. The
    weights are then divided by their mean over the rows (weighted by ``weight``) and pairs:
    the total weight stays that of the unweighted rows, so the C grid keeps its meaning.
    """
    if pair_weights not in PAIR_WEIGHTS:
        raise PolicyError(f"pair_weights must be {' or '.join(PAIR_WEIGHTS)}, got {pair_weights!r}")
    n = len(data.labels)
    first, second = np.triu_indices(n, k=1)
    X, Y, weight, groups, pair_weight = [], [], [], [], []
    for scene in data.split("train"):
        for features, sequences, regret in zip(
            scene.features, scene.sequences, _regrets(scene), strict=True
        ):
            distinct, counts = np.unique(sequences, axis=0, return_counts=True)
            ranks = order_to_ranks(distinct)
            X.append(np.broadcast_to(features, (len(distinct), len(features))))
            Y.append(ranks)
            weight.append(counts / len(sequences))
            groups.append(np.full(len(distinct), scene.index))
            if regret is None:
                pair_weight.append(np.ones((len(distinct), len(first))))
            else:  # the regret of each pair the other way round than in the row's sequence
                before = ranks[:, first] < ranks[:, second]
                reverse = np.where(before, regret[second, first], regret[first, second])
                pair_weight.append(1.0 + np.maximum(reverse, 0.0) / REGRET_SCALE)
    if not X:
        raise ModelError("no training scene has planned samples yet")
    weight = np.concatenate(weight)
    rows = Rows(np.concatenate(X), np.concatenate(Y), weight, np.concatenate(groups), None)
    if pair_weights == "none":
        return rows
    pair_weight = np.concatenate(pair_weight)
    return rows._replace(pair_weight=pair_weight / (weight @ pair_weight).mean() * weight.sum())


def _regrets(scene: SceneData) -> list[np.ndarray | None]:
    return scene.regrets or [None] * len(scene.features)


def fit_ranker(
    data: CampaignData, pair_weights: str = "none", base: str = "logistic"
) -> PairwiseRanker:
    """RPC on the training scenes: soft voting, no preference weights (Section 6.2.6).

    ``logistic``: the ridge strength C chosen from :data:`CS` by cross-validation over the
    training base scenes (:data:`FOLDS` folds) on the median tau_w of the held-out scenes
    (:func:`tau_w_scorer`). ``boosted_trees``: a :class:`~mentalsim.boosting.BoostedRPCRanker`
    of fixed parameters, scored by the same grouped cross-validation (``cross_validation_``)
    and refitted on every scene. The rows are :func:`training_rows`: each variant weighs 1, so
    the regularisation does not depend on the number of planning repetitions; ``pair_weights``
    as there.
    """
    if base not in BASES:
        raise PolicyError(f"base must be {' or '.join(BASES)}, got {base!r}")
    rows = training_rows(data, pair_weights)
    if len(np.unique(rows.groups)) < 2:
        raise ModelError("cross-validation needs at least 2 training scenes")

    def fit(model: PairwiseRanker, part: Rows) -> PairwiseRanker:
        return model.fit(part.X, part.Y, part.weight, pair_weight=part.pair_weight,
                         groups=part.groups, label_names=data.labels,
                         feature_names=data.feature_names)  # fmt: skip

    if base == "logistic":
        return fit(RPCRankerCV(Cs=CS, cv=FOLDS, scoring=tau_w_scorer(data), voting="soft"), rows)
    from mentalsim.boosting import BoostedRPCRanker

    scoring, scores = tau_w_scorer(data), []
    for train, test in group_folds(rows.groups, FOLDS):
        fold, held_out = fit(BoostedRPCRanker(), rows.take(train)), rows.take(test)
        scores.append(scoring(fold, held_out.X, held_out.Y, sample_weight=held_out.weight,
                              groups=held_out.groups))  # fmt: skip
    model = fit(BoostedRPCRanker(), rows)
    model.cross_validation_ = {"folds": len(scores), "scoring": "median_tau_w", "scores": scores}
    return model


def training_set_key(data: CampaignData, pair_weights: str = "none") -> str:
    """A digest of everything :func:`fit_ranker` sees (the training scenes' features,
    sequences and, with regret weights, regrets; the labels, feature names and the C search):
    two training sets with one key give one model. Stored with every model."""
    digest = hashlib.sha256()
    setup = [data.labels, data.feature_names, pair_weights, REGRET_SCALE, list(CS), FOLDS]
    digest.update(json.dumps(setup).encode())
    for scene in data.split("train"):
        digest.update(np.int64(scene.index).tobytes())
        for features, sequences, regret in zip(
            scene.features, scene.sequences, _regrets(scene), strict=True
        ):
            digest.update(np.int64(len(sequences)).tobytes())
            digest.update(np.ascontiguousarray(features, dtype=float).tobytes())
            digest.update(np.ascontiguousarray(sequences, dtype=np.int64).tobytes())
            if pair_weights == "regret":
                digest.update(b"-" if regret is None else regret.tobytes())
    return digest.hexdigest()


def tau_w_scorer(data: CampaignData):
    """The scoring of :func:`fit_ranker`'s cross-validation: the median tau_w of the held-out
    training scenes, each against its own first-ranked sequence and ``w_ij`` (as
    :func:`reference_rankings` and :func:`score` evaluate the test scenes)."""
    held_out = replace(data, scenes=[replace(s, split="test") for s in data.split("train")])
    references = {scene.index: (scene, r, w) for scene, r, w in reference_rankings(held_out)}

    def median_tau_w(estimator: PairwiseRanker, X, Y, *, sample_weight, groups) -> float:
        return score(estimator, [references[int(g)] for g in np.unique(groups)]).median

    return median_tau_w


@dataclass(frozen=True)
class Score:
    """``tau_w`` of a model on the test scenes: median, quartiles and the value per scene."""

    median: float | None
    q1: float | None
    q3: float | None
    per_scene: list[dict[str, Any]]


def reference_rankings(data: CampaignData) -> list[tuple[SceneData, np.ndarray, np.ndarray]]:
    """Per test scene: its first-ranked sequence as rank vector and its ``w_ij``.

    The first-ranked sequence is the most frequent one over all the scene's samples (ties: the
    lexicographically smallest sequence of label indices).
    """
    references = []
    for scene in data.split("test"):
        everything = np.concatenate(scene.sequences)
        counts = Counter(map(tuple, everything))
        best = max(sorted(counts), key=lambda s: counts[s])  # max keeps the first of a tie
        w = preference_weights(everything, len(data.labels))
        references.append((scene, order_to_ranks(np.array(best)), w))
    return references


def score(model: PairwiseRanker, references) -> Score:
    """``tau_w`` of ``model`` per test scene (mean over its variants) and over the scenes."""
    if not references:
        return Score(None, None, None, [])
    features = np.array([f for scene, _, _ in references for f in scene.features])
    predicted = model.predict(features)
    per_scene, start = [], 0
    for scene, ranks, w in references:
        stop = start + len(scene.features)
        tau = weighted_kendall_tau(predicted[start:stop], ranks, w)
        per_scene.append({"scene": scene.index, "tau_w": float(np.mean(tau))})
        start = stop
    values = np.array([entry["tau_w"] for entry in per_scene])
    q1, median, q3 = (float(v) for v in np.percentile(values, [25, 50, 75]))
    return Score(median, q1, q3, per_scene)


def regret_bounds(model: PairwiseRanker, scenes: list[SceneData]) -> np.ndarray:
    """How much damage the model's orders do at least, per variant of ``scenes`` that has pair
    regrets: the largest ``pair_regret[a][b]`` over the pairs (a before b) of the predicted
    order, a lower bound on how much more than the best order it does in the variant's
    nominal exhaustive search (``cost.LOST_COST`` = 20 or more: as bad as losing an object)."""
    known = [(f, r) for s in scenes for f, r in zip(s.features, _regrets(s), strict=True)
             if r is not None]  # fmt: skip
    if not known:
        return np.zeros(0)
    ranks = model.predict(np.array([f for f, _ in known]))
    before = ranks[:, :, None] < ranks[:, None, :]  # [v, a, b]: a before b
    return np.where(before, np.array([r for _, r in known]), 0.0).max(axis=(1, 2))


def _compatible(model: PairwiseRanker, data: CampaignData) -> bool:
    """Whether ``model`` ranks these labels from these features (names: one encoding)."""
    return model.label_names_ == data.labels and model.feature_names_in_ == data.feature_names


@dataclass(frozen=True)
class Outcome:
    """What :func:`retrain` recorded for a batch (or found already recorded). ``retrained`` is
    False when the training set was the champion's: ``version`` is then the champion's."""

    batch: int
    version: int | None
    promoted: bool
    median: float | None
    champion_median: float | None
    training_scenes: int
    seconds: float
    reason: str
    retrained: bool = True


def gate(new: Score, old: Score | None, champion: int | None) -> tuple[bool, str]:
    """Promote the new model? Algorithm 4 line 8: yes unless tau_w decreased on the test scenes.

    ``old`` is the champion's score on the same test scenes (None if there is no champion, or
    one that cannot rank this campaign's labels and features); ``champion`` its version.
    """
    if champion is None:
        return True, "first model of the object set"
    if old is None:
        return True, f"champion v{champion} ranks other labels or features"
    if new.median is None or old.median is None:
        return False, "no test scene to compare on: the champion stays"
    verdict = ">=" if new.median >= old.median else "<"
    reason = f"tau_w {new.median:.3f} {verdict} champion v{champion} {old.median:.3f}"
    return new.median >= old.median, reason


def _trainer_name() -> str:
    return f"{socket.gethostname()}:{os.getpid()}"


def retrain(
    sessions: sessionmaker, campaign_id: int, batch: int, *, pause: float = 0.0
) -> Outcome | None:
    """Retrain on the campaign's batches ``<= batch``, evaluate, gate, record (atomically).

    Returns None when another trainer recorded this batch first or the champion changed while
    training, or another trainer promoted a new object set's first champion meanwhile (the
    caller tries again). ``pause`` waits between fitting and the commit (a test
    hook that makes the "killed mid-training" window wide).
    """
    start = time.perf_counter()
    with sessions.begin() as session:
        if _evaluation(session, campaign_id, batch) is not None:
            return None
        campaign = session.get(Campaign, campaign_id)
        key = object_set_key(campaign.object_set)
        training = Training(campaign_id=campaign_id, batch=batch, trainer=_trainer_name())
        session.add(training)
        session.flush()
        training_id = training.id
        session.execute(  # this trainer's earlier try of the batch, if the database went away
            update(Training)  # before it could record how that try ended
            .where(Training.campaign_id == campaign_id, Training.batch == batch,
                   Training.trainer == training.trainer,
                   Training.status == TrainingStatus.RUNNING, Training.id != training_id)
            .values(status=TrainingStatus.FAILED, finished_at=utcnow(), error="not recorded "
                    f"(the database was lost); tried again as training {training_id}")
        )  # fmt: skip
    try:
        outcome = _train_and_record(sessions, campaign_id, batch, key, training_id, start, pause)
        if outcome is None:  # lost a race: the row must not look like a trainer still running
            _mark_failed(sessions, training_id, "another trainer recorded this batch or "
                         "changed the champion first; retried")  # fmt: skip
        return outcome
    except IntegrityError:  # another trainer stored the object set's first champion meanwhile
        _mark_failed(sessions, training_id, "another trainer promoted a champion first; retried")
        return None
    except Exception as error:  # a failed run is marked; a killed one stays "running"
        _mark_failed(sessions, training_id, str(error)[:2000])
        raise


def _mark_failed(sessions: sessionmaker, training_id: int, error: str) -> None:
    with sessions.begin() as session:
        session.execute(
            update(Training)
            .where(Training.id == training_id)
            .values(status=TrainingStatus.FAILED, finished_at=utcnow(), error=error)
        )


def _train_and_record(sessions, campaign_id, batch, key, training_id, start, pause):
    with sessions() as session:
        policy = Policy.of(session.get(Campaign, campaign_id).params)
        data = load_campaign_data(session, campaign_id, up_to_batch=batch)
        champion = champion_row(session, key)
        champion_version = None if champion is None else champion.version
        champion_model = None if champion is None else PairwiseRanker.from_dict(champion.model)
        champion_set = None if champion is None else champion.metrics.get("training_set")
    references = reference_rankings(data)
    n_train = len(data.split("train"))
    training_set = training_set_key(data, policy.pair_weights)
    comparable = champion_model is not None and data.labels and _compatible(champion_model, data)
    old = score(champion_model, references) if comparable else None
    retrained = not (n_train and old is not None and champion_set == training_set)
    if not retrained:  # the fit would give the champion again: score it on the new test scenes
        model, new, promoted = None, old, True
        reason = f"training set unchanged: champion v{champion_version} kept, not refitted"
    else:
        model, new, promoted, reason = _fit_gated(data, policy, references, old, champion_version)
    if pause:
        time.sleep(pause)
    seconds = time.perf_counter() - start
    with sessions.begin() as session:
        if _evaluation(session, campaign_id, batch) is not None:
            return None
        current = champion_row(session, key, lock=True)
        if (None if current is None else current.version) != champion_version:
            return None  # rolled back or promoted meanwhile: compare again
        version = None if retrained else champion_version
        held = _held(current, len(references)) if promoted and retrained else None
        if held:  # the gate's verdict does not replace this champion (yet)
            promoted, reason = False, f"{reason}; not promoted: {held}"
        if promoted and retrained and current is not None:  # retired first: one champion
            current.status = ModelStatus.RETIRED
            session.flush()
        if model is not None:
            row = Model(
                object_set=key,
                campaign_id=campaign_id,
                status=ModelStatus.CHAMPION if promoted else ModelStatus.REJECTED,
                reason=reason,
                parent_version=champion_version,
                training_scenes=n_train,
                metrics={
                    "batch": batch,
                    "tau_w_median": new.median,
                    "tau_w_q1": new.q1,
                    "tau_w_q3": new.q3,
                    "test_scenes": len(references),
                    "champion_tau_w_median": None if old is None else old.median,
                    "pair_weights": policy.pair_weights,
                    "training_set": training_set,
                },  # fmt: skip
                model=model.to_dict(),
            )
            session.add(row)
            session.flush()
            version = row.version
            record_event(session, row, _trainer_name())
        if promoted and retrained and current is not None:
            current.reason = f"replaced by v{version}"
            record_event(session, current, _trainer_name())
        discard = not promoted and not held and policy.rejected_samples == "discard"
        if discard and model is not None:  # a hold is no verdict on the batch: samples stay
            _reject_batch(session, campaign_id, batch)
        session.add(Evaluation(
            campaign_id=campaign_id, batch=batch, model_version=version, training_scenes=n_train,
            test_scenes=len(references), median=new.median, q1=new.q1, q3=new.q3,
            champion_median=None if old is None else old.median, per_scene=new.per_scene,
            promoted=promoted, seconds=seconds,
        ))  # fmt: skip
        session.execute(
            update(Training)
            .where(Training.id == training_id)
            .values(status=TrainingStatus.DONE, finished_at=utcnow())
        )
    return Outcome(
        batch, version, promoted, new.median, None if old is None else old.median,
        n_train, seconds, reason, retrained,
    )  # fmt: skip


def _fit_gated(data: CampaignData, policy: Policy, references, old: Score | None, version):
    """A new model fitted on the training scenes, its score on the test scenes, and the
    gate's verdict against the score ``old`` of champion ``version`` (Algorithm 4, lines
    6-8)."""
    try:
        model = fit_ranker(data, policy.pair_weights)
    except ModelError as error:
        return None, Score(None, None, None, []), False, str(error)
    new = score(model, references)
    promoted, reason = gate(new, old, version)
    return model, new, promoted, reason


def _reject_batch(session: Session, campaign_id: int, batch: int) -> None:
    """Mark a rejected batch's samples ``rejected``: later trainings leave them out
    (``rejected_samples="discard"``, Algorithm 4 line 8)."""
    session.execute(
        update(Sample)
        .where(
            Sample.variant_id.in_(
                select(Variant.id)
                .join(Scene, Scene.id == Variant.scene_id)
                .where(Scene.campaign_id == campaign_id, Scene.batch == batch)
            )
        )
        .values(rejected=True)
    )


def _held(champion: Model | None, test_scenes: int) -> str | None:
    """Why a champion that the gate would replace stays, or None: it is pinned (chosen by
    hand), or it is shipped and the campaign has fewer than :data:`SHIPPED_MIN_TEST_SCENES`."""
    if champion is None:
        return None
    if champion.pinned:
        return (
            f"champion v{champion.version} is pinned (chosen by hand), unpin it to let the "
            "gate replace it"
        )
    if champion.metrics.get("shipped") and test_scenes < SHIPPED_MIN_TEST_SCENES:
        return (
            f"shipped champion v{champion.version} is replaced on >= "
            f"{SHIPPED_MIN_TEST_SCENES} test scenes only ({test_scenes} here)"
        )
    return None


def _evaluation(session: Session, campaign_id: int, batch: int) -> Evaluation | None:
    return session.scalar(
        select(Evaluation).where(Evaluation.campaign_id == campaign_id, Evaluation.batch == batch)
    )
