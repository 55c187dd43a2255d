import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from sklearn.base import clone
from sklearn.linear_model import LogisticRegression
from sklearn.preprocessing import StandardScaler
from tqdm import tqdm

from mentalsim.app.benchmarks.ranking import (
    DATA_ENV,
    find_data_dir,
    format_report,
    make_repeated_scenes,
    measure_speed,
)
from mentalsim.app.cli.main import main
from mentalsim.boosting import BoostedRPCRanker
from mentalsim.errors import RankingInputError
from mentalsim.label_ranking_data import load_label_ranking
from mentalsim.metrics import order_to_ranks
from mentalsim.ranking import PairwiseRanker, RPCRanker, RPCRankerCV, group_folds


def _repeated_scene(orders_and_counts):
    """One scene (identical feature rows) planned many times, with the given orders."""
    orders = [order for order, count in orders_and_counts for _ in range(count)]
    return np.tile([0.3, -1.0], (len(orders), 1)), order_to_ranks(orders)


# P(0 before 1) = P(0 before 2) = 0.55 and P(1 before 2) = 0.95: soft votes 1.1, 1.4, 0.5 put
# label 1 first, binary votes 2, 1, 0 put label 0 first.
SPLIT_SCENE = _repeated_scene([([0, 1, 2], 10), ([1, 2, 0], 9), ([0, 2, 1], 1)])
SPLIT_SCENE_PROBABILITIES = [[0, 0.55, 0.55], [0.45, 0, 0.95], [0.45, 0.05, 0]]


def test_rpc_recovers_a_linear_ranking_rule():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(1500, 5))
    Y = np.argsort(np.argsort(-X @ rng.normal(size=(5, 4)), axis=1), axis=1) + 1
    model = RPCRanker().fit(X[:1000], Y[:1000])
    assert model.score(X[1000:], Y[1000:]) > 0.95


def test_repeated_rows_make_pair_classifiers_estimate_preference_probabilities():
    P = RPCRanker(tol=1e-10).fit(*SPLIT_SCENE).predict_proba_pairs(SPLIT_SCENE[0][:1])[0]
    np.testing.assert_allclose(P, SPLIT_SCENE_PROBABILITIES, atol=1e-6)
    np.testing.assert_array_equal(P + P.transpose(), 1 - np.eye(3))


def test_soft_and_binary_voting_differ_where_confidences_outweigh_wins():
    model = RPCRanker().fit(*SPLIT_SCENE)
    x = SPLIT_SCENE[0][:1]
    np.testing.assert_array_equal(model.predict(x), [[2, 1, 3]])
    np.testing.assert_array_equal(model.set_params(voting="binary").predict(x), [[1, 2, 3]])


def test_preference_weights_enter_the_vote_only_for_confident_pairs():
    # Eq. 4.4: v_ij = w_ij C_ij if C_ij > 0.5, else 0.
    model = RPCRanker().fit(*SPLIT_SCENE)
    x = SPLIT_SCENE[0][:1]
    np.testing.assert_allclose(model.preference_weights_, SPLIT_SCENE_PROBABILITIES)
    # Unit weights: votes 0.55 + 0.55 = 1.1 for label 0, 0.95 for label 1, 0 for label 2.
    model.set_params(preference_weights=np.ones((3, 3)))
    np.testing.assert_array_equal(model.predict(x), [[1, 2, 3]])
    # Training weights: 0.55^2 * 2 = 0.605 for label 0, 0.95^2 = 0.9025 for label 1.
    model.set_params(preference_weights="training")
    np.testing.assert_array_equal(model.predict(x), [[2, 1, 3]])


def test_tied_votes_go_to_the_lower_label_index():
    # Label 3 always first; labels 0, 1, 2 form a cycle, one binary vote each.
    X, Y = _repeated_scene([([3, 0, 1, 2], 5), ([3, 1, 2, 0], 5), ([3, 2, 0, 1], 5)])
    model = RPCRanker(voting="binary").fit(X, Y)
    np.testing.assert_array_equal(model.predict(X[:1]), [[2, 3, 4, 1]])


def test_pair_whose_outcome_never_varies_predicts_it_with_certainty():
    rng = np.random.default_rng(3)
    X = rng.normal(size=(60, 3))
    Y = np.where(X[:, :1] > 0, [[1, 2, 3]], [[1, 3, 2]])  # label 0 always first
    model = RPCRanker().fit(X, Y)
    P = model.predict_proba_pairs(rng.normal(size=(5, 3)))
    assert (P[:, 0, 1] == 1.0).all() and (P[:, 0, 2] == 1.0).all()
    assert (P[:, 1, 0] == 0.0).all()
    np.testing.assert_array_equal(model.intercept_[:2], [np.inf, np.inf])


def test_pair_classifiers_match_scikit_learn_logistic_regression_on_unmerged_rows():
    X, Y = make_repeated_scenes(
        n_scenes=30, repetitions=20, n_features=4, n_labels=3, random_state=0
    )
    weight = np.random.default_rng(4).uniform(0.5, 2.0, size=len(X))
    model = RPCRanker(C=0.5, tol=1e-10).fit(X, Y, sample_weight=weight)
    scaler = StandardScaler().fit(X, sample_weight=weight)
    np.testing.assert_allclose(model.mean_, scaler.mean_)
    np.testing.assert_allclose(model.scale_, scaler.scale_)
    for pair, (i, j) in enumerate(zip(*np.triu_indices(3, k=1), strict=True)):
        reference = LogisticRegression(C=0.5, tol=1e-12, max_iter=10_000)
        reference.fit(scaler.transform(X), Y[:, i] < Y[:, j], sample_weight=weight)
        np.testing.assert_allclose(model.coef_[pair], reference.coef_[0], atol=1e-5)
        np.testing.assert_allclose(model.intercept_[pair], reference.intercept_[0], atol=1e-5)


def test_pair_classifiers_match_scikit_learn_with_per_pair_weights():
    X, Y = make_repeated_scenes(
        n_scenes=30, repetitions=20, n_features=4, n_labels=3, random_state=1
    )
    rng = np.random.default_rng(6)
    weight = rng.uniform(0.5, 2.0, size=len(X))
    pair_weight = rng.uniform(0.0, 5.0, size=(len(X), 3)) * (rng.random((len(X), 3)) > 0.3)
    model = RPCRanker(C=0.5, tol=1e-10).fit(X, Y, weight, pair_weight=pair_weight)
    scaler = StandardScaler().fit(X, sample_weight=weight)  # the standardisation: sample weights
    np.testing.assert_allclose(model.mean_, scaler.mean_)
    for pair, (i, j) in enumerate(zip(*np.triu_indices(3, k=1), strict=True)):
        reference = LogisticRegression(C=0.5, tol=1e-12, max_iter=10_000)
        reference.fit(
            scaler.transform(X), Y[:, i] < Y[:, j], sample_weight=weight * pair_weight[:, pair]
        )
        np.testing.assert_allclose(model.coef_[pair], reference.coef_[0], atol=1e-5)
        np.testing.assert_allclose(model.intercept_[pair], reference.intercept_[0], atol=1e-5)


def test_per_pair_weights_of_all_ones_give_exactly_the_unweighted_model():
    X, Y, groups = _grouped_scenes(noise=1.0)
    ones = np.ones((len(X), 6))
    plain, weighted = RPCRanker(C=0.3).fit(X, Y), RPCRanker(C=0.3).fit(X, Y, pair_weight=ones)
    assert weighted.to_dict() == plain.to_dict()
    cv = RPCRankerCV(Cs=[0.01, 0.1, 1.0], cv=4)
    plain, weighted = (
        clone(cv).fit(X, Y, groups=groups),
        cv.fit(X, Y, pair_weight=ones, groups=groups),
    )
    np.testing.assert_array_equal(weighted.scores_, plain.scores_)
    assert weighted.to_dict() == plain.to_dict()


def test_a_pair_weight_of_zero_makes_that_pairs_classifier_ignore_those_rows():
    X, Y, _ = _grouped_scenes(noise=1.0)
    ignored = np.arange(len(X)) % 2 == 0
    pair_weight = np.ones((len(X), 6))
    pair_weight[ignored, 0] = 0.0  # pair (0, 1) ignores the even rows
    flipped = Y.copy()
    flipped[ignored] = 5 - Y[ignored]  # the even rows' rankings reversed: every pair flips
    model = RPCRanker(C=0.3).fit(X, Y, pair_weight=pair_weight)
    other = RPCRanker(C=0.3).fit(X, flipped, pair_weight=pair_weight)
    np.testing.assert_allclose(other.coef_[0], model.coef_[0], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(other.intercept_[0], model.intercept_[0], rtol=1e-12)
    assert np.abs(other.coef_[1:] - model.coef_[1:]).max() > 0.1  # the other pairs saw it


def test_cross_validation_weighs_every_folds_pairs_with_their_pair_weights():
    X, Y, groups = _grouped_scenes(noise=1.0)
    pair_weight = np.random.default_rng(2).uniform(0.1, 10.0, size=(len(X), 6))
    cv = RPCRankerCV(Cs=[0.1, 1.0], cv=3).fit(X, Y, pair_weight=pair_weight, groups=groups)
    for f, (train, test) in enumerate(group_folds(groups, 3)):
        for k, C in enumerate([0.1, 1.0]):
            fold = RPCRanker(C=C).fit(X[train], Y[train], pair_weight=pair_weight[train])
            assert cv.scores_[f, k] == pytest.approx(fold.score(X[test], Y[test]), abs=1e-12)
    assert (
        cv.scores_.tolist()
        != RPCRankerCV(Cs=[0.1, 1.0], cv=3).fit(X, Y, groups=groups).scores_.tolist()
    )


@pytest.mark.parametrize("weights", ["training", np.full((4, 4), 0.7)])
def test_json_round_trip_predicts_identically(tmp_path, weights):
    rng = np.random.default_rng(5)
    X = rng.normal(size=(200, 4))
    Y = np.argsort(np.argsort(-X[:, :3] - rng.normal(size=(200, 3)), axis=1), axis=1) + 1
    Y = np.column_stack([Y + 1, np.ones(200, dtype=int)])  # label 3 always first: constant pairs
    model = RPCRanker(C=0.3, preference_weights=weights).fit(
        X, Y, label_names=["box", "bottle", "barrel", "can"], feature_names=list("abcd")
    )
    path = tmp_path / "model.json"
    model.save(path)
    text = path.read_text()
    json.loads(text, parse_constant=lambda name: pytest.fail(f"non-standard JSON {name}"))
    loaded = RPCRanker.load(path)
    X_new = rng.normal(size=(50, 4))
    np.testing.assert_array_equal(
        loaded.predict_proba_pairs(X_new), model.predict_proba_pairs(X_new)
    )
    np.testing.assert_array_equal(loaded.predict(X_new), model.predict(X_new))
    np.testing.assert_equal(loaded.get_params(), model.get_params())
    assert loaded.label_names_ == ["box", "bottle", "barrel", "can"]
    assert loaded.feature_names_in_ == ["a", "b", "c", "d"]
    assert loaded.to_dict() == json.loads(text)


def test_rpc_ranker_is_a_scikit_learn_estimator():
    model = RPCRanker(C=2.0, voting="binary")
    assert clone(model).get_params() == model.get_params()
    assert "coef_" not in vars(model)
    cv = RPCRankerCV(Cs=[0.1, 1.0], cv=3, voting="binary")
    assert clone(cv).get_params() == cv.get_params()
    assert "C" not in cv.get_params() and "C_" not in vars(cv)


RANKERS = [RPCRanker, RPCRankerCV, BoostedRPCRanker]


@pytest.mark.parametrize("ranker", RANKERS)
def test_every_parameter_of_a_ranker_is_checked_and_every_check_is_of_a_parameter(ranker):
    checked = [
        name for klass in ranker.__mro__ for name in vars(klass).get("_parameter_checks", {})
    ]
    assert sorted(checked) == sorted(ranker().get_params())  # each checked once
    assert repr(ranker()) == f"{ranker.__name__}()"
    assert repr(ranker(voting="binary")) == f"{ranker.__name__}(voting='binary')"


def test_the_rankers_share_one_base_and_only_their_own_parameters():
    assert all(issubclass(ranker, PairwiseRanker) for ranker in RANKERS)
    assert not issubclass(RPCRankerCV, RPCRanker) and not issubclass(BoostedRPCRanker, RPCRanker)
    assert set(RPCRankerCV().get_params()) == {"Cs", "cv", "scoring", "voting",
                                               "preference_weights", "tol", "max_iter"}  # fmt: skip
    assert not {"C", "tol", "max_iter"} & set(BoostedRPCRanker().get_params())
    with pytest.raises(TypeError, match="abstract"):
        PairwiseRanker()
    model = BoostedRPCRanker(n_trees=10, min_samples_leaf=2)
    assert model.set_params(voting="binary") is model and model.voting == "binary"
    assert clone(model).get_params() == model.get_params()


@pytest.mark.parametrize(
    "ranker", [RPCRanker(), RPCRankerCV(Cs=[0.1, 1.0], cv=2), BoostedRPCRanker(n_trees=5)]
)
def test_every_ranker_takes_the_same_fit_arguments(tmp_path, ranker):
    X, Y, groups = _grouped_scenes(n_groups=6, variants=3)
    weight = np.linspace(0.5, 1.5, len(X))
    pair_weight = np.ones((len(X), 6))
    names = {"label_names": list("abcd"), "feature_names": list("wxyz")}
    model = clone(ranker).fit(X, Y, weight, pair_weight=pair_weight, groups=groups, **names)
    assert model.score(X, Y) > 0.5
    model.save(tmp_path / "model.json")
    again = PairwiseRanker.load(tmp_path / "model.json")
    np.testing.assert_array_equal(again.predict_proba_pairs(X), model.predict_proba_pairs(X))
    with pytest.raises(RankingInputError, match=r"groups must have shape \(18,\)"):
        clone(ranker).fit(X, Y, groups=groups[:2])
    if not isinstance(ranker, RPCRankerCV):  # the others ignore the groups
        ungrouped = clone(ranker).fit(X, Y, weight, pair_weight=pair_weight, **names)
        assert ungrouped.to_dict() == model.to_dict()


def test_a_version_1_model_file_still_loads(tmp_path):
    path = tmp_path / "v1.json"
    path.write_text(
        json.dumps(
            {
                "format": "mentalsim.rpc_ranker",
                "format_version": 1,
                "params": {"C": 1.0, "max_iter": 100, "preference_weights": None,
                           "tol": 1e-06, "voting": "soft"},
                "label_names": ["box", "bottle", "barrel"],
                "feature_names": ["height", "visibility"],
                "mean": [1.5, 0.75],
                "scale": [1.118033988749895, 0.5590169943749475],
                "preference_weights": [[0.0, 1.0, 1.0], [0.0, 0.0, 0.5], [0.0, 0.5, 0.0]],
                "n_iter": 3,
                "pairs": [
                    {"labels": [0, 1], "constant": 1.0},
                    {"labels": [0, 2], "constant": 1.0},
                    {"labels": [1, 2], "coef": [-0.42486296982910177, -0.4248629698291017],
                     "intercept": -0.026376684817468434},
                ],
            }
        )
    )  # fmt: skip
    model = RPCRanker.load(path)
    assert model.C == 1.0 and model.cross_validation_ is None
    np.testing.assert_array_equal(model.predict([[2.0, 1.0], [1.0, 0.5]]), [[1, 3, 2], [1, 2, 3]])
    assert model.to_dict()["format_version"] == 2


def _grouped_scenes(n_groups=20, variants=3, n_features=4, noise=0.0, seed=0):
    """Scenes of ``variants`` noisy copies each, ranked by a linear rule of their features plus
    Gumbel noise (a Plackett-Luce draw per variant), and each scene's index as group."""
    rng = np.random.default_rng(seed)
    base = rng.normal(size=(n_groups, n_features))
    X = np.repeat(base, variants, axis=0) + 0.05 * rng.normal(
        size=(n_groups * variants, n_features)
    )
    scores = X @ rng.normal(size=(n_features, 4)) + noise * rng.gumbel(size=(len(X), 4))
    Y = np.argsort(np.argsort(-scores, axis=1), axis=1) + 1
    return X, Y, np.repeat(np.arange(n_groups), variants)


def test_cross_validation_holds_out_whole_groups():
    # Each scene gets its own random ranking and its own feature direction (one-hot): a model
    # only ranks a scene well if that scene was among its training samples.
    rng = np.random.default_rng(1)
    groups = np.repeat(np.arange(20), 3)
    X = np.eye(20)[groups] + 0.05 * rng.normal(size=(60, 20))
    Y = np.argsort(rng.random((20, 4)), axis=1)[groups] + 1
    grouped = RPCRankerCV(Cs=[1.0, 100.0], cv=5).fit(X, Y, groups=groups)
    leaky = RPCRankerCV(Cs=[1.0, 100.0], cv=5).fit(X, Y, groups=np.arange(60))
    assert grouped.scores_.mean(axis=0).max() < 0.3  # held-out scenes are new to the model
    assert leaky.scores_.mean(axis=0).max() > 0.8  # a variant's scene was also in training
    for train, test in group_folds(groups, 5):
        assert not set(groups[train]) & set(groups[test])


def test_group_folds_hold_out_every_group_once():
    groups = np.array(["b", "a", "c", "a", "d", "b", "e"])
    folds = group_folds(groups, 3)
    assert len(folds) == 3
    held_out = [sorted(set(groups[test])) for _, test in folds]
    assert held_out == [["a", "d"], ["b", "e"], ["c"]]
    for train, test in folds:
        assert sorted([*train, *test]) == list(range(7))
    assert len(group_folds(groups, 10)) == 5  # at most one fold per group


def test_cross_validation_chooses_a_weaker_ridge_for_a_cleaner_rule():
    X, Y, groups = _grouped_scenes(noise=0.1)
    clean = RPCRankerCV().fit(X, Y, groups=groups)
    X_noisy, Y_noisy, noisy_groups = _grouped_scenes(noise=3.0)
    noisy = RPCRankerCV().fit(X_noisy, Y_noisy, groups=noisy_groups)
    assert clean.C_ > noisy.C_
    np.testing.assert_allclose(clean.Cs_, np.logspace(-3, 2, 8))
    assert clean.scores_.shape == (5, 8)
    chosen, best = clean.C_, np.argmax(clean.scores_.mean(axis=0))
    assert chosen == clean.Cs_[best]
    refit = RPCRanker(C=clean.C_).fit(X, Y)  # the final model: refitted on all samples
    np.testing.assert_allclose(clean.coef_, refit.coef_, atol=1e-8)


def test_the_chosen_c_survives_the_json_round_trip(tmp_path):
    X, Y, groups = _grouped_scenes(noise=1.0)
    model = RPCRankerCV(Cs=[0.01, 0.1, 1.0, 10.0], cv=4).fit(X, Y, groups=groups)
    path = tmp_path / "model.json"
    model.save(path)
    loaded = RPCRanker.load(path)
    assert type(loaded) is RPCRanker and loaded.C == model.C_
    assert loaded.cross_validation_ == {
        "Cs": [0.01, 0.1, 1.0, 10.0],
        "folds": 4,
        "scoring": "mean_tau",
        "scores": model.scores_.tolist(),
    }
    np.testing.assert_array_equal(loaded.predict_proba_pairs(X), model.predict_proba_pairs(X))
    assert loaded.to_dict() == json.loads(path.read_text())


@pytest.mark.parametrize(
    ("params", "fit_kwargs", "message"),
    [
        ({"Cs": 0}, {}, "RPCRankerCV parameter Cs must be an integer >= 1 or a sequence"),
        ({"Cs": [1.0, -1.0]}, {}, "parameter Cs must be"),
        ({"cv": 1}, {}, "RPCRankerCV parameter cv must be an integer >= 2"),
        ({"scoring": "tau_w"}, {}, "parameter scoring must be None or a callable"),
        ({}, {"groups": [0, 1]}, r"groups must have shape \(6,\), got shape \(2,\)"),
        ({}, {"groups": [0] * 6}, "needs samples of at least 2 groups"),
    ],
)
def test_invalid_cross_validation_parameters_are_rejected_with_a_clear_message(
    params, fit_kwargs, message
):
    X, Y, _ = _grouped_scenes(n_groups=3, variants=2)
    with pytest.raises(RankingInputError, match=message):
        RPCRankerCV(**params).fit(X, Y, **fit_kwargs)


@pytest.mark.parametrize(
    ("X", "Y", "message"),
    [
        (np.zeros((3, 2)), [[1, 2], [2, 1]], r"Y must have shape \(3, n_labels\)"),
        (np.zeros(3), [[1, 2]] * 3, r"X must have shape \(n_samples, n_features\)"),
        (np.zeros((3, 2)), [[1, 2], [2, 1], [1, 1]], "Y row 2 is \\[1, 1\\]: a ranking must be"),
        (np.zeros((2, 2)), [[0, 1], [1, 0]], "permutation of 1..2"),
        (np.zeros((2, 2)), [[1, 2, 3], [1, 2, 4]], "permutation of 1..3"),
        ([[0.0, np.nan], [1.0, 2.0]], [[1, 2], [2, 1]], "X contains NaN or infinity"),
        ([[0.0, np.inf], [1.0, 2.0]], [[1, 2], [2, 1]], "X contains NaN or infinity"),
        ([["a", "b"], ["c", "d"]], [[1, 2], [2, 1]], "X must be a rectangular array of numbers"),
    ],
)
def test_invalid_training_data_is_rejected_with_a_clear_message(X, Y, message):
    with pytest.raises(RankingInputError, match=message):
        RPCRanker().fit(X, Y)


@pytest.mark.parametrize(
    ("params", "fit_kwargs", "message"),
    [
        ({"C": 0}, {}, "parameter C must be a positive finite number"),
        ({"voting": "hard"}, {}, "parameter voting must be 'soft' or 'binary'"),
        ({"max_iter": 0}, {}, "parameter max_iter must be an integer >= 1"),
        ({"preference_weights": np.ones((2, 2))}, {}, r"shape \(3, 3\)"),
        ({}, {"sample_weight": [1, -1, 1, 1]}, "sample_weight must be finite, non-negative"),
        ({}, {"sample_weight": [1, 1]}, r"sample_weight must have shape \(4,\)"),
        ({}, {"label_names": ["a", "b"]}, "label_names must hold 3 names, got 2"),
        ({}, {"pair_weight": np.ones((4, 2))}, r"pair_weight must have shape \(4, 3\), one column"),
        ({}, {"pair_weight": np.full((4, 3), -1.0)}, "pair_weight must be finite and non-negative"),
        ({}, {"pair_weight": [[0, 1, 1]] * 4}, r"gives label pair \(0, 1\) no sample of positive"),
    ],
)
def test_invalid_parameters_are_rejected_with_a_clear_message(params, fit_kwargs, message):
    X, Y = np.arange(8.0).reshape(4, 2), [[1, 2, 3], [3, 2, 1], [2, 1, 3], [1, 3, 2]]
    with pytest.raises(RankingInputError, match=message):
        RPCRanker(**params).fit(X, Y, **fit_kwargs)


@pytest.mark.parametrize(
    "estimator",
    [RPCRanker(), RPCRankerCV(Cs=(1.0,), cv=2), BoostedRPCRanker(n_trees=2)],
    ids=lambda e: type(e).__name__,
)
def test_predicting_needs_a_fitted_model_and_the_fitted_feature_count_and_names_the_estimator(
    estimator,
):
    name = type(estimator).__name__
    with pytest.raises(RankingInputError, match=f"this {name} is not fitted yet"):
        estimator.predict(np.zeros((1, 2)))
    X, Y = SPLIT_SCENE
    model = clone(estimator).fit(X, Y, groups=np.arange(len(X)) % 2)  # two folds for the CV
    with pytest.raises(RankingInputError, match=f"X has 3 features, but this {name} was fitted"):
        model.predict(np.zeros((1, 3)))


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("{", "RPCRanker model file .* is not valid JSON"),
        ('{"format": "other"}', "not an RPCRanker model"),
        ('{"format": "mentalsim.rpc_ranker", "format_version": 99}', "format_version 99"),
        ('{"format": "mentalsim.rpc_ranker", "format_version": 1}', "missing field 'params'"),
    ],
)
def test_loading_a_broken_model_file_names_the_problem(tmp_path, text, message):
    path = tmp_path / "model.json"
    path.write_text(text)
    with pytest.raises(RankingInputError, match=message):
        RPCRanker.load(path)


def test_loader_reads_the_label_ranking_format(tmp_path):
    path = tmp_path / "tiny.csv"
    path.write_text("2,2,3\n0.5,-1,2,1,3\n1.5,2e-3,3,2,1\n")
    data = load_label_ranking(path)
    assert data.name == "tiny"
    np.testing.assert_array_equal(data.X, [[0.5, -1.0], [1.5, 0.002]])
    np.testing.assert_array_equal(data.Y, [[2, 1, 3], [3, 2, 1]])
    assert data.Y.dtype == np.int64


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("", "empty file"),
        ("2,2\n", "line 1: the header must be n_samples,n_features,n_labels"),
        ("2,2,3\n0,0,1,2,3\n", "announces 2 samples but the file holds 1"),
        ("1,2,3\n0,0,1,2\n", "line 2: 4 values, expected 5"),
        ("1,2,3\n0,x,1,2,3\n", "line 2: a value is not a number"),
        ("1,2,3\n0,nan,1,2,3\n", "line 2: NaN or infinity"),
        ("2,2,3\n0,0,1,2,3\n0,0,1,1,3\n", "line 3: the last 3 values must be a permutation"),
    ],
)
def test_loader_rejects_malformed_files_naming_the_line(tmp_path, text, message):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(RankingInputError, match=message):
        load_label_ranking(path)


IRIS = Path(__file__).resolve().parent / "data" / "label_ranking" / "iris.csv"  # 150 x 4, 3 labels


def test_data_directory_comes_from_the_option_or_the_environment_or_is_asked_for(
    tmp_path, monkeypatch
):
    monkeypatch.setenv(DATA_ENV, str(tmp_path))
    assert find_data_dir(None) == tmp_path
    monkeypatch.delenv(DATA_ENV)
    with pytest.raises(RankingInputError, match="pass --data DIR or set"):
        find_data_dir(None)
    with pytest.raises(RankingInputError, match="does not exist"):
        find_data_dir(tmp_path / "missing")


def test_benchmark_runs_on_iris_and_prints_json(tmp_path, capsys):
    shutil.copy(IRIS, tmp_path)
    assert main(["bench", "ranking", "--data", str(tmp_path), "--json", "--no-speed"]) == 0
    report = json.loads(capsys.readouterr().out)
    (iris,) = report["datasets"]
    assert iris["name"] == "iris" and iris["n_samples"] == 150 and report["folds"] == 10
    assert iris["tau_soft"] > 0.8 and iris["tau_soft"] >= iris["tau_reference"] - 0.005
    assert "speed" not in report


def test_speed_measurement_reports_fit_and_prediction_times():
    with tqdm(disable=True) as progress:
        speed = measure_speed(progress, n_scenes=20, repetitions=5, n_features=6, n_labels=3)
    assert speed["n_samples"] == 100 and speed["repetitions"] == 5
    assert 0 < speed["predict_one_ms_median"] <= speed["predict_one_ms_p99"]
    assert speed["fit_seconds"] > 0 and speed["fit_seconds_all_rows_distinct"] > 0
    assert "RPC fit, 20 scenes x 5 repetitions" in format_report(
        {"folds": 10, "seed": 0, "C": 1.0, "datasets": [], "speed": speed}
    )


def test_benchmark_reports_a_missing_data_directory_in_one_line(tmp_path, capsys):
    assert main(["bench", "ranking", "--data", str(tmp_path / "missing")]) == 2
    assert "does not exist" in capsys.readouterr().err
