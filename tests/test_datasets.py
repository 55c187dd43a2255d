"""Planned data sets: a real campaign exported to a file and replayed through the trainer."""

from __future__ import annotations

import gzip
import json

import pytest
from sqlalchemy import select, update

from factory_support import fresh_database, run_campaign_here
from mentalsim.app.benchmarks.training import synthetic_campaign
from mentalsim.app.cli.main import main
from mentalsim.app.datasets import (
    export_campaign,
    fit,
    load_dataset,
    read_dataset,
    replay,
    write_dataset,
)
from mentalsim.factory import shipped, training
from mentalsim.factory.campaigns import learning_curve
from mentalsim.factory.jobs import CampaignSpec
from mentalsim.factory.registry import current_champion
from mentalsim.factory.simulation_statistics import campaign_table2
from mentalsim.factory.storage import Sample, Scene, Variant, make_engine, make_sessions
from mentalsim.factory.training import DEFAULT_PAIR_WEIGHTS, DEFAULT_REJECTED_SAMPLES
from mentalsim.features import feature_names
from mentalsim.ranking import RPCRanker

#: A real trained campaign: 5 shelf scenes x 2 variants x 2 repetitions, retrained after the 3
#: initial scenes and after each further scene. Its gate promotes the first model and rejects
#: the next two, so a replay must repeat a rejection too. (Planning the jobs is most of the
#: module's time: 2 repetitions plan a third less than 3, and seed 5 gives with 2 what seed 1
#: gave with 3, a promotion and two rejections.)
SPEC = CampaignSpec(
    name="tiny", scenario="supermarket", object_set=[], variants=2, repetitions=2, seed=5,
    initial=3, batch=1, max_scenes=5,
)  # fmt: skip


@pytest.fixture(scope="module")
def planned(tmp_path_factory):
    """The live campaign's database URL, its learning curve and its exported file."""
    tmp = tmp_path_factory.mktemp("datasets")
    with fresh_database("sqlite", tmp) as url:
        engine = make_engine(url)
        sessions = make_sessions(engine)
        run_campaign_here(sessions, SPEC)
        path = tmp / "tiny.json.gz"
        with sessions() as session:
            curve = learning_curve(session, "tiny")
            write_dataset(export_campaign(session, "tiny"), path)
        yield url, curve, path
        engine.dispose()


def test_a_replay_evaluates_every_batch_as_the_live_trainer_did(planned, tmp_path, capsys):
    url, curve, _ = planned
    path, model = tmp_path / "again.json.gz", tmp_path / "champion.json"
    with pytest.MonkeyPatch.context() as env:
        env.setenv("DATABASE_URL", url)
        assert main(["dataset", "export", "--campaign", "tiny", "--out", str(path)]) == 0
    assert "5 scenes, 20 samples" in capsys.readouterr().out
    assert main(["dataset", "replay", str(path), "--json", "--model-out", str(model)]) == 0
    result = json.loads(capsys.readouterr().out)
    fields = ("training_scenes", "tau_w_median", "champion_tau_w_median", "promoted", "retrained")
    live = [{k: e[k] for k in ("batch", *fields)} for e in curve["evaluations"]]
    assert [{k: b[k] for k in ("batch", *fields)} for b in result["batches"]] == live
    assert [e["promoted"] for e in live] == [True, False, False]  # the gate's both answers
    assert len(live) == 3 and result["policy"]["rejected_samples"] == DEFAULT_REJECTED_SAMPLES
    champion = RPCRanker.load(model)
    assert champion.feature_names_in_ == feature_names(4, "paper")
    assert result["final"]["model_version"] is not None and result["fig13"]["splits"] == 5


def test_a_shipped_replay_champion_is_what_a_fresh_registry_serves(planned, tmp_path, capsys):
    _, _, path = planned
    directory = tmp_path / "champions"
    assert main(["dataset", "replay", str(path), "--splits", "0", "--ship", str(directory)]) == 0
    assert "shipped the final champion as" in capsys.readouterr().out
    (entry,) = shipped.entries(directory)
    assert entry["command"].startswith(f"mentalsim dataset replay {path} ")
    assert entry["policy"]["rejected_samples"] == DEFAULT_REJECTED_SAMPLES
    with fresh_database("sqlite", tmp_path) as url:
        engine = make_engine(url)
        sessions = make_sessions(engine)
        with sessions.begin() as session:
            (version,) = shipped.install(session, directory)
        with sessions() as session:
            model = current_champion(session, entry["object_set"])
            assert model.to_dict() == RPCRanker.load(directory / entry["file"]).to_dict()
        engine.dispose()


def test_a_deployment_fit_trains_on_every_scene_and_ships_what_a_registry_serves(
    planned, tmp_path, capsys
):
    _, curve, path = planned
    directory = tmp_path / "champions"
    assert main(["dataset", "fit", str(path), "--json", "--ship", str(directory)]) == 0
    result = json.loads(capsys.readouterr().out)
    loop = max(e["training_scenes"] for e in curve["evaluations"])
    assert result["training_scenes"] == 5 > loop  # the loop's test scenes are trained on too
    assert result["samples"] == 20 and result["C"] is None  # boosted trees: no ridge to choose
    assert result["policy"]["base"] == training.DEFAULT_DEPLOYMENT_BASE == "boosted_trees"
    assert 0 < result["cv_tau_w_median"] <= 1
    (entry,) = shipped.entries(directory)
    assert entry["command"].startswith(f"mentalsim dataset fit {path} ")
    assert entry["training_scenes"] == 5 and entry["policy"]["pair_weights"] == DEFAULT_PAIR_WEIGHTS
    with fresh_database("sqlite", tmp_path) as url:
        engine = make_engine(url)
        sessions = make_sessions(engine)
        with sessions.begin() as session:
            shipped.install(session, directory)
        with sessions() as session:
            model = current_champion(session, entry["object_set"])
            assert model.to_dict() == RPCRanker.load(directory / entry["file"]).to_dict()
        engine.dispose()


@pytest.fixture(scope="module")
def logistic_fit(planned):
    """``fit`` of the exported campaign alone with the logistic base (its result is not
    changed by the tests)."""
    return fit([read_dataset(planned[2])], base="logistic")


def test_a_logistic_deployment_fit_chooses_its_c_by_cross_validation(logistic_fit):
    assert logistic_fit["C"] in training.CS and logistic_fit["policy"]["base"] == "logistic"


def test_an_unknown_pair_classifier_is_refused_in_one_line(planned, capsys):
    assert main(["dataset", "fit", str(planned[2]), "--base", "forest"]) == 2
    err = capsys.readouterr().err
    assert "base must be logistic or boosted_trees, got 'forest'" in err and "Traceback" not in err


def test_a_fit_on_two_data_sets_keeps_their_alike_numbered_scenes_apart(planned, logistic_fit):
    # the scenes and samples counted are those merged before any classifier is fitted, so
    # the logistic base (0.5 s a fit) serves as well as the default boosted trees (3.5 s)
    dataset = read_dataset(planned[2])
    once, twice = logistic_fit, fit([dataset, dataset], base="logistic")
    assert (once["training_scenes"], twice["training_scenes"]) == (5, 10)
    assert twice["samples"] == 2 * once["samples"]


def test_data_sets_of_different_object_sets_are_not_fitted_together(planned, tmp_path, capsys):
    other = read_dataset(planned[2])
    other["campaign"]["object_set"] = ["can", "can", "can", "can"]
    write_dataset(other, tmp_path / "other.json.gz")
    assert main(["dataset", "fit", str(planned[2]), str(tmp_path / "other.json.gz")]) == 2
    error = capsys.readouterr().err
    assert error.count("\n") == 1 and "different object sets" in error


def test_an_exported_campaign_loads_back_with_its_table_2(planned, tmp_path):
    url, _, path = planned
    engine = make_engine(url)
    with make_sessions(engine)() as session:
        before = campaign_table2(session, "tiny")
    engine.dispose()
    with fresh_database("sqlite", tmp_path) as copy:
        engine = make_engine(copy)
        sessions = make_sessions(engine)
        load_dataset(sessions, read_dataset(path))
        with sessions() as session:
            assert campaign_table2(session, "tiny") == before
            sequences = session.scalars(select(Sample.sequence)).all()
        engine.dispose()
    assert len(sequences) == 20 and all(len(s) == 4 for s in sequences)


def test_a_replay_in_another_encoding_and_batch_size_computes_the_features_again(planned):
    dataset = read_dataset(planned[2])
    result = replay(dataset, encoding="linear", batch=2, splits=0)
    assert result["policy"] == {
        "rejected_samples": DEFAULT_REJECTED_SAMPLES, "pair_weights": DEFAULT_PAIR_WEIGHTS,
        "feature_encoding": "linear", "batch": 2,
    }  # fmt: skip
    assert [b["scenes_planned"] for b in result["batches"]] == [3, 5]
    assert result["fig13"] is None


def _rejected_batch(sessions) -> int:
    """A synthetic campaign of three batches whose second batch's training labels are
    reversed: its model is rejected."""
    campaign = synthetic_campaign(
        sessions, "three", scenes=42, variants=3, repetitions=10, initial=12, batch=24,
        n_features=16,
    )  # fmt: skip
    with sessions.begin() as session:
        rows = session.execute(
            select(Sample.id, Sample.sequence)
            .join(Variant, Variant.id == Sample.variant_id)
            .join(Scene, Scene.id == Variant.scene_id)
            .where(Scene.batch == 1, Scene.split == "train")
        ).all()
        for sample_id, sequence in rows:
            session.execute(
                update(Sample).where(Sample.id == sample_id).values(sequence=sequence[::-1])
            )
    return campaign


def test_keep_and_discard_replays_train_on_other_scenes_after_a_rejected_batch(tmp_path):
    with fresh_database("sqlite", tmp_path) as url:
        engine = make_engine(url)
        sessions = make_sessions(engine)
        _rejected_batch(sessions)
        with sessions() as session:
            dataset = export_campaign(session, "three")
        engine.dispose()
    keep, discard = (replay(dataset, rejected_samples=p, splits=0) for p in ("keep", "discard"))
    for result in (keep, discard):
        assert [b["promoted"] for b in result["batches"][:2]] == [True, False]
    assert keep["batches"][2]["training_scenes"] == 28  # 8 + 16 + 4: batch 1's kept
    assert discard["batches"][2]["training_scenes"] == 12  # 8 + 4


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--rejected-samples", "maybe"], "--rejected-samples must be discard or keep"),
        (["--pair-weights", "maybe"], "--pair-weights must be none or regret"),
        (["--encoding", "maybe"], "unknown feature encoding 'maybe'"),
        (["--splits", "-1"], "--splits must be 0 or more, got -1"),
    ],
)
def test_bad_replay_options_are_one_line_errors(planned, capsys, args, message):
    assert main(["dataset", "replay", str(planned[2]), *args]) == 2
    error = capsys.readouterr().err
    assert error.count("\n") == 1 and message in error


def test_bad_files_are_one_line_errors(tmp_path, capsys):
    plain = tmp_path / "plain.json"
    plain.write_text("{}")
    other = tmp_path / "other.json.gz"
    other.write_bytes(gzip.compress(b'{"format": "something else"}'))
    newer = tmp_path / "newer.json.gz"
    newer.write_bytes(gzip.compress(b'{"format": "mentalsim.dataset", "format_version": 9}'))
    for path, message in (
        (tmp_path / "missing.json.gz", "cannot read data set"),
        (plain, "cannot read data set"),
        (other, "is not a mentalsim data set"),
        (newer, "format_version 9 is not supported"),
    ):
        assert main(["dataset", "replay", str(path)]) == 2
        error = capsys.readouterr().err
        assert error.count("\n") == 1 and message in error
