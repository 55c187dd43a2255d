"""The trainer: Algorithm 4's loop, the tau_w gate and the model registry, against a real Redis,
real databases and real worker and trainer processes."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from sqlalchemy import select, update
from sqlalchemy.exc import OperationalError

from factory_support import factory_env, free_port, fresh_database, wait_for
from mentalsim.app.benchmarks.training import LABELS, synthetic_campaign
from mentalsim.app.cli.main import main
from mentalsim.factory.campaigns import learning_curve
from mentalsim.factory.jobs import execute_job
from mentalsim.factory.registry import current_champion, list_models, rollback
from mentalsim.factory.storage import (
    Evaluation,
    Features,
    Job,
    Model,
    Sample,
    Scene,
    Training,
    Variant,
    make_engine,
    make_sessions,
)
from mentalsim.factory.training import (
    CS,
    DEFAULT_PAIR_WEIGHTS,
    FOLDS,
    fit_ranker,
    load_campaign_data,
    regret_bounds,
    retrain,
    scene_split,
    training_rows,
)
from mentalsim.metrics import order_to_ranks
from mentalsim.ranking import RPCRanker, group_folds

pytestmark = pytest.mark.integration  # databases and trainer processes

CLI = [sys.executable, "-m", "mentalsim.app.cli.main"]


def _two_batches(sessions, **extra) -> int:
    """A synthetic campaign whose two batches, of 12 and 24 scenes, are planned (all jobs done),
    16 features per variant so that a few scenes teach the rule. Batch 1 holds two thirds of
    the training scenes: reversing its labels outweighs batch 0 (cross-validation would
    otherwise answer a contradiction by a ridge strong enough to predict one fixed order)."""
    return synthetic_campaign(
        sessions, "synthetic", scenes=36, variants=3, repetitions=10, initial=12, batch=24,
        n_features=16, **extra,
    )  # fmt: skip


def _shuffle_training_labels(sessions, campaign_id: int, batch: int) -> None:
    """Permute the labels of every sample of the batch's training scenes (reverse them)."""
    with sessions.begin() as session:
        rows = session.execute(
            select(Sample.id, Sample.sequence)
            .join(Variant, Variant.id == Sample.variant_id)
            .join(Scene, Scene.id == Variant.scene_id)
            .where(Scene.campaign_id == campaign_id, Scene.batch == batch, Scene.split == "train")
        ).all()
        for sample_id, sequence in rows:
            session.execute(
                update(Sample).where(Sample.id == sample_id).values(sequence=sequence[::-1])
            )


def _champions(sessions) -> list[int]:
    with sessions() as session:
        return list(session.scalars(select(Model.version).where(Model.status == "champion")))


def test_the_split_is_two_to_one_by_base_scene_and_deterministic_for_the_seed():
    splits = [scene_split(0, i) for i in range(30)]
    assert splits.count("train") == 20 and splits.count("test") == 10
    assert splits == [scene_split(0, i) for i in range(30)]
    assert splits != [scene_split(1, i) for i in range(30)]


def test_the_gate_promotes_unless_tau_w_dropped():
    from mentalsim.factory.training import Score, gate

    def at(median):
        return Score(median, median, median, [])

    assert gate(at(0.5), at(0.5), 1)[0]  # equal is "did not drop"
    assert gate(at(0.6), at(0.5), 1)[0]
    promoted, reason = gate(at(0.4), at(0.5), 1)
    assert not promoted and reason == "tau_w 0.400 < champion v1 0.500"
    assert gate(at(0.1), None, None) == (True, "first model of the object set")


@pytest.mark.parametrize("kind", ["sqlite", "postgresql"])
def test_a_batch_with_shuffled_labels_lowers_tau_w_and_is_rejected(kind, tmp_path):
    with fresh_database(kind, tmp_path) as url:
        engine = make_engine(url)
        sessions = make_sessions(engine)
        campaign = _two_batches(sessions, rejected_samples="discard")
        first = retrain(sessions, campaign, 0)
        assert first.promoted and first.version is not None
        _shuffle_training_labels(sessions, campaign, 1)
        second = retrain(sessions, campaign, 1)
        assert not second.promoted
        assert second.median < second.champion_median
        assert _champions(sessions) == [first.version]
        with sessions() as session:
            assert session.get(Model, second.version).status == "rejected"
            rejected = session.execute(
                select(Scene.batch, Sample.rejected)
                .join(Variant, Variant.id == Sample.variant_id)
                .join(Scene, Scene.id == Variant.scene_id)
            ).all()
            curve = session.scalars(select(Evaluation).order_by(Evaluation.batch)).all()
        assert {r for b, r in rejected if b == 1} == {True}  # kept for audit, flagged
        assert {r for b, r in rejected if b == 0} == {False}
        assert [(e.batch, e.promoted) for e in curve] == [(0, True), (1, False)]
        assert curve[1].training_scenes > curve[0].training_scenes
        engine.dispose()


def test_a_discarding_retrain_after_a_rejected_batch_trains_without_its_samples(sessions):
    from mentalsim.factory.training import load_campaign_data

    campaign = _two_batches(sessions, rejected_samples="discard")
    retrain(sessions, campaign, 0)
    _shuffle_training_labels(sessions, campaign, 1)
    retrain(sessions, campaign, 1)
    with sessions() as session:
        data = load_campaign_data(session, campaign, up_to_batch=1)
    assert all(s.batch == 0 for s in data.scenes if s.sequences)


def test_samples_a_late_job_stores_after_its_batch_was_rejected_stay_out_of_training(sessions):
    """R7: a batch-1 job that finishes after the gate rejected batch 1 (a reaped worker that
    was still alive) stores its samples rejected, like the rest of its batch."""
    from mentalsim.factory.training import load_campaign_data

    campaign = _two_batches(sessions, rejected_samples="discard")
    retrain(sessions, campaign, 0)
    _shuffle_training_labels(sessions, campaign, 1)
    assert not retrain(sessions, campaign, 1).promoted
    with sessions.begin() as session:
        job = session.scalars(
            select(Job).join(Variant, Variant.id == Job.variant_id)
            .join(Scene, Scene.id == Variant.scene_id)
            .where(Scene.batch == 1, Scene.split == "train").limit(1)
        ).one()  # fmt: skip
        job.status, job.attempts, job.heartbeat_at = "queued", 1, None
        job_id, variant_id = job.id, job.variant_id
    late = [
        {"repetition": 100 + r, "sequence": list(LABELS), "cost": 3.0, "node_costs": [1.0] * 3,
         "second_cost": None, "second_node_costs": [], "pruned": {}, "total_nodes": 0,
         "simulated_nodes": 0, "significant_nodes": 0, "relaxed": False, "seconds": 0.0}
        for r in range(3)
    ]  # fmt: skip
    assert execute_job(sessions, job_id, worker="late", max_attempts=3, heartbeat=60,
                       stale_after=120, work=lambda *args: (late, None)) == "done"  # fmt: skip
    with sessions() as session:
        flags = session.scalars(
            select(Sample.rejected).where(Sample.variant_id == variant_id, Sample.repetition >= 100)
        ).all()
        data = load_campaign_data(session, campaign, up_to_batch=1)
    assert flags == [True, True, True]
    assert all(s.batch == 0 for s in data.scenes if s.sequences)


def _three_batches(sessions, policy: str) -> int:
    """:func:`_two_batches` and a third batch of 6 scenes, the training labels of batch 1
    reversed (its model is rejected), trained batch by batch under ``policy``."""
    campaign = synthetic_campaign(
        sessions, f"three-{policy}", scenes=42, variants=3, repetitions=10, initial=12, batch=24,
        n_features=16, rejected_samples=policy,
    )  # fmt: skip
    _shuffle_training_labels(sessions, campaign, 1)
    outcomes = [retrain(sessions, campaign, batch) for batch in range(3)]
    assert [o.promoted for o in outcomes[:2]] == [True, False]
    return campaign


def test_the_keep_samples_policy_trains_later_models_on_a_rejected_batchs_samples(tmp_path):
    # the discard policy does not; two databases, so that each has its own champion
    trained = {}
    for policy in ("keep", "discard"):
        with fresh_database("sqlite", tmp_path / policy) as url:
            engine = make_engine(url)
            sessions = make_sessions(engine)
            campaign = _three_batches(sessions, policy)
            with sessions() as session:
                data = load_campaign_data(session, campaign, up_to_batch=2)
                last = session.scalars(select(Evaluation).where(Evaluation.batch == 2)).one()
                flagged = session.scalars(select(Sample.rejected).distinct()).all()
            trained[policy] = {s.index for s in data.split("train")}, last.training_scenes
            assert sorted(flagged) == ([False] if policy == "keep" else [False, True])
            engine.dispose()
    batch_1 = set(range(12, 36))
    keep, discard = trained["keep"], trained["discard"]
    assert batch_1 & keep[0] and not batch_1 & discard[0]
    assert keep[1] == len(keep[0]) == 28 and discard[1] == len(discard[0]) == 12


def test_a_batch_of_test_scenes_only_scores_the_champion_without_refitting(sessions):
    campaign = synthetic_campaign(
        sessions, "tests-only", scenes=15, variants=2, repetitions=5, initial=12, batch=1,
        n_features=16, rejected_samples="discard",  # after a rejection: the champion's set
    )  # fmt: skip
    outcomes = [retrain(sessions, campaign, batch) for batch in range(4)]
    with sessions() as session:
        splits = dict(session.execute(select(Scene.index, Scene.split)).all())
        curve = learning_curve(session, "tests-only")["evaluations"]
        models = session.scalars(select(Model.version)).all()
    champion = outcomes[0].version
    for outcome, entry in zip(outcomes[1:], curve[1:], strict=True):
        test_only = splits[11 + outcome.batch] == "test"
        assert outcome.retrained is entry["retrained"] is not test_only
        if test_only:  # the champion again, on one more test scene
            assert outcome.promoted and outcome.version == entry["model_version"] == champion
            assert outcome.median == outcome.champion_median
            assert entry["test_scenes"] == curve[outcome.batch - 1]["test_scenes"] + 1
            assert "training set unchanged" in outcome.reason
        champion = outcome.version if outcome.promoted else champion
    assert any(splits[i] == "test" for i in (12, 13, 14))
    assert len(models) == 1 + sum(o.retrained for o in outcomes[1:])  # no model for it


def test_a_rolled_back_champion_stays_until_unpinned_and_every_change_is_logged(
    sessions, monkeypatch, capsys
):
    """R15: the next batch's model used to undo a rollback at once, and each change wrote over
    the model's reason. Now a rollback pins: the gate's model is stored rejected, the batch's
    samples stay (a pin is no verdict on them, even under discard), and the history keeps
    every change with who made it."""
    from mentalsim.factory.storage import ModelEvent

    campaign = synthetic_campaign(
        sessions, "pinned", scenes=36, variants=3, repetitions=10, initial=12, batch=12,
        n_features=16, rejected_samples="discard",
    )  # fmt: skip
    v1 = retrain(sessions, campaign, 0).version
    second = retrain(sessions, campaign, 1)
    assert second.promoted
    with sessions.begin() as session:
        rollback(session, v1, actor="cli ops@host")
    third = retrain(sessions, campaign, 2)
    assert not third.promoted and f"champion v{v1} is pinned" in third.reason
    assert _champions(sessions) == [v1]
    with sessions() as session:
        assert not any(session.scalars(select(Sample.rejected)))  # batch 2's samples stay
        history = list_models(session)
    by_version = {m["version"]: m for m in history}
    assert by_version[v1]["pinned"] and [e["status"] for e in by_version[v1]["history"]] == [
        "champion", "retired", "champion"
    ]  # fmt: skip
    assert by_version[v1]["history"][-1]["actor"] == "cli ops@host"
    assert by_version[v1]["history"][0]["reason"].startswith("first model")  # kept, not lost
    monkeypatch.setenv("DATABASE_URL", str(sessions.kw["bind"].url))
    assert main(["model", "unpin", str(v1)]) == 0
    assert f"model v{v1} is unpinned" in capsys.readouterr().out
    assert main(["model", "unpin", str(v1)]) == 2
    assert "is not pinned" in capsys.readouterr().err
    with sessions() as session:
        assert session.scalar(
            select(ModelEvent.reason).order_by(ModelEvent.id.desc()).limit(1)
        ) == ("unpinned: the gate may replace it again")


def test_rollback_makes_an_earlier_model_the_champion_again(sessions, monkeypatch, capsys):
    campaign = _two_batches(sessions)
    v1 = retrain(sessions, campaign, 0).version
    _shuffle_training_labels(sessions, campaign, 1)
    v2 = retrain(sessions, campaign, 1).version
    with sessions.begin() as session:
        rollback(session, v2)
    assert _champions(sessions) == [v2]
    monkeypatch.setenv("DATABASE_URL", str(sessions.kw["bind"].url))
    assert main(["model", "rollback", str(v1)]) == 0
    assert f"model v{v1} is the champion" in capsys.readouterr().out
    with sessions() as session:
        assert session.get(Model, v2).status == "retired"
        champion = current_champion(session, session.get(Model, v1).object_set)
        features = session.scalars(select(Features.values)).first()
    assert _champions(sessions) == [v1]
    assert sorted(champion.predict([features])[0]) == [1, 2, 3, 4]
    assert main(["model", "rollback", "99"]) == 2
    assert "no model version 99" in capsys.readouterr().err
    assert main(["model", "rollback", str(v1)]) == 2
    assert "already the champion" in capsys.readouterr().err


def _planned(sessions):
    """The data of both batches of :func:`_two_batches`' campaign."""
    campaign = _two_batches(sessions)
    with sessions() as session:
        return load_campaign_data(session, campaign, up_to_batch=1)


def test_every_training_variant_weighs_one_however_often_it_was_planned(sessions):
    data = _planned(sessions)
    X, _, weight, _, pair_weight = training_rows(data)
    assert pair_weight is None  # every pair alike
    variant = np.unique(X, axis=0, return_inverse=True)[1]  # the variants' features differ
    assert variant.max() + 1 == sum(len(s.features) for s in data.split("train")) == 24 * 3
    np.testing.assert_allclose(np.bincount(variant, weights=weight), 1.0, rtol=1e-12)


def test_duplicating_every_sample_of_a_training_set_leaves_the_fitted_model_unchanged(sessions):
    data = _planned(sessions)
    twice = replace(
        data,
        scenes=[
            replace(s, sequences=[np.concatenate([q, q]) for q in s.sequences]) for s in data.scenes
        ],
    )
    model, again = fit_ranker(data), fit_ranker(twice)
    assert again.C_ == model.C_
    np.testing.assert_allclose(again.coef_, model.coef_, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(again.intercept_, model.intercept_, rtol=1e-12, atol=1e-12)


def test_a_boosted_fit_ignores_duplicated_samples_and_records_its_folds(sessions):
    data = _planned(sessions)
    twice = replace(
        data,
        scenes=[
            replace(s, sequences=[np.concatenate([q, q]) for q in s.sequences]) for s in data.scenes
        ],
    )
    model = fit_ranker(data, "regret", base="boosted_trees")
    assert fit_ranker(twice, "regret", base="boosted_trees").to_dict() == model.to_dict()
    record = model.cross_validation_
    assert record["folds"] == FOLDS == len(record["scores"]) and record["scoring"] == "median_tau_w"


def test_no_base_scene_falls_on_both_sides_of_a_cross_validation_fold(sessions):
    data = _planned(sessions)
    X, _, _, groups, _ = training_rows(data)
    folds = group_folds(groups, FOLDS)
    assert len(folds) == FOLDS
    held_out = []
    for train, test in folds:
        assert not set(groups[train]) & set(groups[test])
        assert not {x.tobytes() for x in X[train]} & {x.tobytes() for x in X[test]}  # variants
        held_out += sorted(set(groups[test]))
    assert sorted(held_out) == sorted(s.index for s in data.split("train"))  # each once


def test_the_trainer_stores_the_cross_validated_c_with_its_model(sessions):
    campaign = _two_batches(sessions)
    retrain(sessions, campaign, 0)
    with sessions() as session:
        champion = current_champion(session, session.scalars(select(Model.object_set)).one())
    record = champion.cross_validation_
    assert record["Cs"] == list(CS) and record["folds"] == FOLDS
    assert record["scoring"] == "median_tau_w"
    best = int(np.argmax(np.mean(record["scores"], axis=0)))
    assert record["Cs"][best] == champion.C


def test_damage_aware_weights_a_pair_whose_inversion_drops_a_box_weighs_more(
    sessions, stacked_boxes
):
    # than a pair whose inversion costs nothing: the regrets of the planner's own search
    from factory_support import plan_here
    from mentalsim.factory.jobs import CampaignSpec

    spec = CampaignSpec(name="stack", scenario="logistics", object_set=[], repetitions=2)
    plan_here(sessions, spec, [[stacked_boxes]])
    with sessions() as session:
        data = load_campaign_data(session, 1, up_to_batch=0)
    (scene,) = data.split("train")
    assert scene.regrets[0] is not None  # stored by the worker with the features
    rows = training_rows(data, "regret")
    slot = {object_id: k for k, object_id in enumerate(stacked_boxes.ids)}
    pairs = list(zip(*np.triu_indices(4, k=1), strict=True))
    stacked = pairs.index(tuple(sorted((slot["top"], slot["bottom"]))))
    apart = pairs.index(tuple(sorted((slot["barrel"], slot["bottle"]))))
    top_first = rows.Y[:, slot["top"]] < rows.Y[:, slot["bottom"]]
    assert top_first.any()
    weights = rows.pair_weight[top_first]
    assert (weights[:, stacked] > 5 * weights[:, apart]).all()
    assert (rows.weight @ rows.pair_weight).sum() == pytest.approx(rows.weight.sum() * 6)
    assert training_rows(data).pair_weight is None  # "none": every pair alike
    # and an order that pulls the bottom box out first does at least that much more damage
    planned = RPCRanker().fit(rows.X[:1], rows.Y[:1])
    wrong = [slot[o] for o in ("bottom", "top", "barrel", "bottle")]
    bottom_first = RPCRanker().fit(rows.X[:1], order_to_ranks([wrong]))
    assert regret_bounds(bottom_first, [scene])[0] >= 10.0 > regret_bounds(planned, [scene])[0]


def test_variants_planned_without_regrets_weigh_one_on_every_pair(sessions):
    data = _planned(sessions)  # synthetic rows: no Features.pair_regret
    rows = training_rows(data, "regret")
    np.testing.assert_allclose(rows.pair_weight, 1.0, rtol=1e-14)
    plain, weighted = fit_ranker(data), fit_ranker(data, "regret")
    assert weighted.C_ == plain.C_
    np.testing.assert_allclose(weighted.coef_, plain.coef_, rtol=1e-9, atol=1e-12)


def _rename_features(sessions, campaign_id: int, batches: tuple[int, ...]) -> None:
    """Give the features of the batches' variants other names (as another encoding has)."""
    with sessions.begin() as session:
        rows = session.execute(
            select(Features.variant_id, Features.names)
            .join(Variant, Variant.id == Features.variant_id)
            .join(Scene, Scene.id == Variant.scene_id)
            .where(Scene.campaign_id == campaign_id, Scene.batch.in_(batches))
        ).all()
        for variant_id, names in rows:
            session.execute(
                update(Features)
                .where(Features.variant_id == variant_id)
                .values(names=[f"other.{name}" for name in names])
            )


def test_variants_whose_features_have_other_names_are_not_mixed_into_training(sessions):
    campaign = _two_batches(sessions)
    _rename_features(sessions, campaign, (1,))
    with sessions() as session:
        data = load_campaign_data(session, campaign, up_to_batch=1)
    assert {s.batch for s in data.scenes if s.features} == {0}
    assert not any(name.startswith("other.") for name in data.feature_names)


def test_a_champion_trained_on_other_features_is_not_compared_with(sessions):
    campaign = _two_batches(sessions)
    first = retrain(sessions, campaign, 0)
    _rename_features(sessions, campaign, (0, 1))  # same count of values, other names
    second = retrain(sessions, campaign, 1)
    assert second.promoted and second.champion_median is None
    assert second.reason == f"champion v{first.version} ranks other labels or features"


def test_a_worker_computes_the_features_in_its_campaigns_encoding(sessions):
    from mentalsim.factory.jobs import CampaignSpec, get_or_create_campaign, plan_variant
    from mentalsim.features import DEFAULT_ENCODING, feature_names
    from mentalsim.generation import generate_scenes
    from mentalsim.scenarios import BUILTIN_SCENARIOS

    with sessions.begin() as session:
        spec = CampaignSpec(name="new", scenario="supermarket", object_set=[])
        assert get_or_create_campaign(session, spec).params["feature_encoding"] == DEFAULT_ENCODING
    scene = generate_scenes(BUILTIN_SCENARIOS["supermarket"], 1, seed=3, variants=1)[0][0]
    for params, encoding in (({"feature_encoding": "linear"}, "linear"), ({}, "paper")):
        _, features = plan_variant(scene.to_dict(), {"repetitions": 1, **params}, (0, 0, 0))
        assert features["names"] == feature_names(4, encoding)  # {}: made before encodings


def test_campaign_create_and_enqueue_name_a_bad_option_in_one_line(sessions, monkeypatch, capsys):
    """The options are checked by the campaign spec (the API's bounds too), before anything is
    generated or stored."""
    from mentalsim.factory.storage import Campaign

    monkeypatch.setenv("DATABASE_URL", str(sessions.kw["bind"].url))
    create = ["campaign", "create", "c", "--scenario", "logistics"]
    for options, message in (
        (["--initial", "2"], "--initial: Input should be greater than or equal to 3, got 2"),
        (["--max-scenes", "5"], "max_scenes (5) must not be below initial (10)"),
        (["--variants", "0"], "--variants: Input should be greater than or equal to 1, got 0"),
        (["--noise", "nan"], "--noise: Input should be a finite number, got nan"),
        (["--rejected-samples", "maybe"],
         "--rejected-samples: Input should be 'discard' or 'keep', got 'maybe'"),
        (["--pair-weights", "maybe"],
         "--pair-weights: Input should be 'none' or 'regret', got 'maybe'"),
    ):  # fmt: skip
        assert main([*create, *options]) == 2
        error = capsys.readouterr().err
        assert error.count("\n") == 1 and message in error
    assert main(["enqueue", "--campaign", "a b", "--repetitions", "0"]) == 2
    error = capsys.readouterr().err
    assert "--name: String should match pattern" in error and "--repetitions: Input" in error
    assert main(["campaign", "show", "nothing"]) == 2
    assert "no campaign 'nothing'" in capsys.readouterr().err
    with sessions() as session:
        assert session.query(Campaign).count() == 0


def test_campaign_show_names_the_training_policy(sessions, monkeypatch, capsys):
    from mentalsim.factory.storage import Campaign

    synthetic_campaign(sessions, "kept", scenes=3, variants=1, repetitions=2, initial=3,
                       rejected_samples="keep")  # fmt: skip
    old = synthetic_campaign(sessions, "old", scenes=3, variants=1, repetitions=2, initial=3)
    with sessions.begin() as session:  # as a campaign made before the policies had names
        row = session.get(Campaign, old)
        row.params = {
            k: v for k, v in row.params.items() if k not in ("rejected_samples", "pair_weights")
        }
    monkeypatch.setenv("DATABASE_URL", str(sessions.kw["bind"].url))
    assert main(["campaign", "show", "kept"]) == 0
    out = capsys.readouterr().out
    assert f"policy: rejected batches' samples keep, pair weights {DEFAULT_PAIR_WEIGHTS}" in out
    assert main(["campaign", "show", "old"]) == 0
    assert "policy: rejected batches' samples discard, pair weights none" in capsys.readouterr().out


def _trainer(env, log: Path) -> subprocess.Popen:
    return subprocess.Popen(
        [*CLI, "trainer"], env=env, stdout=open(log, "ab"), stderr=subprocess.STDOUT,  # noqa: SIM115
        start_new_session=True,
    )  # fmt: skip


def test_a_trainer_killed_mid_training_resumes_and_the_champion_stays_loadable(tmp_path):
    with fresh_database("sqlite", tmp_path) as url:
        engine = make_engine(url)
        sessions = make_sessions(engine)
        campaign = _two_batches(sessions)
        champion = retrain(sessions, campaign, 0).version
        env = factory_env(url, f"redis://127.0.0.1:{free_port()}/0", tmp_path / "var")

        def training_batch_1():
            with sessions() as session:
                return session.scalars(
                    select(Training).where(Training.batch == 1, Training.status == "running")
                ).first()

        trainer = _trainer(dict(env, MENTALSIM_TRAIN_PAUSE="60"), tmp_path / "t1.log")
        try:
            wait_for(training_batch_1, 60, "the trainer to start training batch 1")
        finally:
            os.killpg(trainer.pid, signal.SIGKILL)
            trainer.wait()
        with sessions() as session:
            assert session.scalar(select(Evaluation).where(Evaluation.batch == 1)) is None
            assert current_champion(session, session.get(Model, champion).object_set) is not None
        assert _champions(sessions) == [champion]

        trainer = _trainer(env, tmp_path / "t2.log")
        try:
            evaluated = wait_for(
                lambda: _evaluation(sessions, 1), 60, "the restarted trainer to evaluate batch 1"
            )
        finally:
            os.killpg(trainer.pid, signal.SIGTERM)
            trainer.wait(timeout=30)
        assert trainer.returncode == 0
        with sessions() as session:
            states = session.scalars(
                select(Training.status).where(Training.batch == 1).order_by(Training.id)
            ).all()
            object_set = session.get(Model, champion).object_set
            assert current_champion(session, object_set) is not None
        assert states == ["running", "done"]  # the killed run stays visible
        assert len(_champions(sessions)) == 1
        assert evaluated.training_scenes > 0
        engine.dispose()


def _evaluation(sessions, batch):
    with sessions() as session:
        return session.scalar(select(Evaluation).where(Evaluation.batch == batch))


def test_compose_runs_one_trainer_after_the_migration():
    import yaml

    trainer = yaml.safe_load((Path(__file__).parents[1] / "docker-compose.yml").read_text())[
        "services"
    ]["trainer"]
    assert trainer["command"] == "mentalsim trainer"
    assert trainer["depends_on"]["migrate"]["condition"] == "service_completed_successfully"


def test_trainer_benchmark_retrains_and_evaluates_synthetic_rows():
    from mentalsim.app.benchmarks.training import run_benchmark

    report = run_benchmark(scenes=12, variants=2, repetitions=5)
    assert report["samples"] == 120
    assert report["training_scenes"] + report["test_scenes"] == 12
    assert report["retrain_and_evaluate_seconds"] > 0


def test_scenes_that_name_their_identical_objects_in_another_order_are_all_trained_on(tmp_path):
    from mentalsim.factory.storage import (
        Campaign,
        Features,
        Job,
        Sample,
        Scene,
        Variant,
        make_engine,
        make_sessions,
    )
    from mentalsim.factory.training import load_campaign_data

    with fresh_database("sqlite", tmp_path) as database:
        engine = make_engine(database)
        sessions = make_sessions(engine)
        with sessions.begin() as session:
            campaign = Campaign(name="c", scenario="logistics", object_set=[], params={})
            session.add(campaign)
            session.flush()
            # the label order puts the nearer box first: here box_1, there box_2
            for index, labels in enumerate((["box_1", "box_2"], ["box_2", "box_1"])):
                scene = Scene(campaign_id=campaign.id, index=index, split="train", batch=0)
                session.add(scene)
                session.flush()
                variant = Variant(scene_id=scene.id, variant=0, scene_json={})
                session.add(variant)
                session.flush()
                job = Job(variant_id=variant.id, campaign_id=campaign.id, status="done")
                session.add(job)
                session.flush()
                session.add(
                    Features(variant_id=variant.id, labels=labels, names=["f"], values=[1.0])
                )
                session.add(
                    Sample(
                        variant_id=variant.id, job_id=job.id, repetition=0,
                        sequence=["box_2", "box_1"], node_costs=[1.0], second_node_costs=[],
                        pruned={}, total_nodes=2, simulated_nodes=2, significant_nodes=0,
                        seconds=0.1,
                    )
                )  # fmt: skip
        with sessions() as session:
            data = load_campaign_data(session, campaign.id, up_to_batch=0)
        engine.dispose()
    assert data.labels == ["obj0", "obj1"]
    assert [len(s.features) for s in data.scenes] == [1, 1]
    # box_2 went first in both: slot 1 of the first scene, slot 0 of the second
    assert [s.sequences[0].tolist() for s in data.scenes] == [[[1, 0]], [[0, 1]]]


@pytest.mark.parametrize("kind", ["sqlite", "postgresql"])
def test_two_trainers_racing_for_a_new_object_sets_first_champion_promote_one(kind, tmp_path):
    with fresh_database(kind, tmp_path) as url:
        engine = make_engine(url)
        sessions = make_sessions(engine)
        campaigns = [  # two campaigns of one object set that has no model yet
            synthetic_campaign(
                sessions,
                name,
                scenes=12,
                variants=2,
                repetitions=5,
                initial=12,
                seed=seed,
                n_features=16,
            )  # fmt: skip
            for seed, name in enumerate(("first", "second"))
        ]
        with ThreadPoolExecutor(2) as pool:  # both fit, wait, then store: a real race
            outcomes = list(pool.map(lambda c: retrain(sessions, c, 0, pause=1.0), campaigns))
        assert len(_champions(sessions)) == 1
        winner = [o for o in outcomes if o is not None]
        assert len(winner) == 1 and winner[0].promoted
        loser = campaigns[outcomes.index(None)]
        again = retrain(sessions, loser, 0)  # the caller's retry compares with the winner
        assert again is not None and again.champion_median is not None
        assert len(_champions(sessions)) == 1
        engine.dispose()


def test_two_trainers_retraining_one_batch_record_it_once_and_leave_no_training_running(sessions):
    """R12: the trainer that lost the race left its training row 'running' forever, which the
    learning curve reports as a trainer that died mid-training."""
    campaign = _two_batches(sessions)
    with ThreadPoolExecutor(2) as pool:
        outcomes = list(pool.map(lambda _: retrain(sessions, campaign, 0, pause=1.0), range(2)))
    assert sum(o is not None for o in outcomes) == 1
    with sessions() as session:
        states = sorted(session.scalars(select(Training.status)))
        evaluations = session.scalars(select(Evaluation.batch)).all()
    assert states == ["done", "failed"] and evaluations == [0]


def test_a_trainer_that_lost_the_database_mid_training_closes_its_row_when_it_tries_again(
    sessions, monkeypatch
):
    """The soak found it: with PostgreSQL down, a live trainer could store neither the
    training nor its failure; it trained the batch again under a new row and the first stayed
    'running', a trainer that died mid-training to every reader."""
    from mentalsim.factory import training

    campaign = _two_batches(sessions)
    real, sessions_down = training._mark_failed, []

    def database_down(*args, **kwargs):  # storing the failure fails as well
        sessions_down.append(1)
        raise OperationalError("UPDATE trainings", {}, Exception("server closed the connection"))

    def record_fails(*args, **kwargs):
        raise OperationalError("INSERT INTO models", {}, Exception("server closed the connection"))

    monkeypatch.setattr(training, "_mark_failed", database_down)
    monkeypatch.setattr(training, "_train_and_record", record_fails)
    with pytest.raises(OperationalError):
        retrain(sessions, campaign, 0)
    monkeypatch.undo()
    assert sessions_down and training._mark_failed is real
    outcome = retrain(sessions, campaign, 0)  # the same trainer, the database back
    assert outcome is not None
    with sessions() as session:
        rows = session.execute(select(Training.status, Training.error).order_by(Training.id)).all()
    assert [status for status, _ in rows] == ["failed", "done"]
    assert rows[0].error.startswith("not recorded (the database was lost); tried again")
