"""RPC with gradient-boosted trees per label pair (mentalsim.boosting)."""

import json

import numpy as np
import pytest
from sklearn.base import clone

from mentalsim.boosting import BoostedRPCRanker
from mentalsim.errors import RankingInputError
from mentalsim.ranking import RPCRanker

SMALL = {"n_trees": 60, "max_depth": 2, "min_samples_leaf": 5}


def _threshold_rule(n=1200, seed=0):
    """Label 0 comes first when the object stands within 0.3 of the edge on either side
    (|x0| > 0.7), else label 1: a rule no linear function of x separates."""
    rng = np.random.default_rng(seed)
    X = rng.uniform(-1, 1, size=(n, 3))
    near_edge = np.abs(X[:, 0]) > 0.7
    Y = np.where(near_edge[:, None], [1, 2, 3], [2, 1, 3])
    return X, Y


def test_boosted_trees_learn_a_threshold_rule_that_a_linear_model_cannot():
    X, Y = _threshold_rule()
    train, test = slice(0, 900), slice(900, None)
    boosted = BoostedRPCRanker(**SMALL).fit(X[train], Y[train])
    linear = RPCRanker().fit(X[train], Y[train])
    assert boosted.score(X[test], Y[test]) > 0.95
    assert linear.score(X[test], Y[test]) < 0.8  # it cannot tell both edges from the middle


def test_exported_trees_predict_what_scikit_learn_predicts():
    from sklearn.ensemble import HistGradientBoostingClassifier

    from mentalsim.boosting import _bin_edges

    X, Y = _threshold_rule(600, seed=1)
    model = BoostedRPCRanker(**SMALL).fit(X, Y)
    edges = _bin_edges(X, model.max_bins)  # the rows are distinct: no merging
    binned = np.column_stack([np.searchsorted(e, X[:, c]) for c, e in enumerate(edges)])
    y = (Y[:, 0] < Y[:, 1]).astype(int)
    reference = HistGradientBoostingClassifier(
        max_iter=60, max_depth=2, min_samples_leaf=5, l2_regularization=1.0, early_stopping=False
    ).fit(binned.astype(float), y)
    fresh = np.random.default_rng(2).uniform(-1, 1, size=(200, 3))
    fresh_binned = np.column_stack([np.searchsorted(e, fresh[:, c]) for c, e in enumerate(edges)])
    expected = reference.predict_proba(fresh_binned.astype(float))[:, 1]
    np.testing.assert_allclose(model.predict_proba_pairs(fresh)[:, 0, 1], expected, rtol=1e-12)


def test_a_boosted_model_file_loads_as_a_boosted_ranker_that_predicts_identically(tmp_path):
    X, Y = _threshold_rule(400)
    model = BoostedRPCRanker(**SMALL).fit(X, Y, label_names=["can", "box", "salt"],
                                          feature_names=["x", "y", "z"])  # fmt: skip
    model.save(tmp_path / "model.json")
    again = RPCRanker.load(tmp_path / "model.json")  # one loader for every base
    assert type(again) is BoostedRPCRanker and again.label_names_ == ["can", "box", "salt"]
    fresh = np.random.default_rng(3).uniform(-1, 1, size=(50, 3))
    np.testing.assert_array_equal(
        again.predict_proba_pairs(fresh), model.predict_proba_pairs(fresh)
    )
    assert json.loads((tmp_path / "model.json").read_text())["base"] == "boosted_trees"


def test_a_refit_predicts_with_its_own_trees():
    X, Y = _threshold_rule(400)
    model = BoostedRPCRanker(**SMALL).fit(X, Y)
    model.predict(X[:5])  # compiles the first fit's trees
    model.fit(X, Y[:, [1, 0, 2]])
    fresh = BoostedRPCRanker(**SMALL).fit(X, Y[:, [1, 0, 2]])
    np.testing.assert_array_equal(model.predict_proba_pairs(X), fresh.predict_proba_pairs(X))


def test_the_same_data_give_the_same_model_file():
    X, Y = _threshold_rule(400)
    first = BoostedRPCRanker(**SMALL).fit(X, Y).to_dict()
    assert json.dumps(BoostedRPCRanker(**SMALL).fit(X, Y).to_dict()) == json.dumps(first)


def test_a_pair_whose_outcome_never_varies_is_certain_and_the_others_still_learn():
    X, Y = _threshold_rule(600)
    Y = np.column_stack([Y, np.full(len(Y), 4)])  # label 3 always last
    model = BoostedRPCRanker(**SMALL).fit(X, Y)
    P = model.predict_proba_pairs(X[:5])
    assert (P[:, :3, 3] == 1.0).all() and "constant" in model.pairs_[2]
    assert model.score(X, Y) > 0.95


def test_pair_weights_decide_which_pair_the_trees_get_right():
    # Half the rows rank 0 before 1, half the other way, on the same features: the pair's
    # weights make one half count ten times as much, and the classifier follows it.
    X = np.tile([[0.2, 0.4]], (40, 1)) + np.linspace(0, 1, 40)[:, None]
    Y = np.where((np.arange(40) % 2 == 0)[:, None], [1, 2], [2, 1])
    heavy_first = np.where(Y[:, 0] == 1, 10.0, 1.0)[:, None]
    model = BoostedRPCRanker(**SMALL).fit(X, Y, pair_weight=heavy_first)
    assert (model.predict_proba_pairs(X)[:, 0, 1] > 0.8).all()


def test_boosted_ranker_is_a_scikit_learn_estimator():
    model = BoostedRPCRanker(n_trees=10)
    assert clone(model).get_params() == model.get_params()


@pytest.mark.parametrize(
    "params, message",
    [
        ({"n_trees": 0}, "n_trees must be an integer >= 1"),
        ({"max_bins": 256}, "max_bins must be an integer from 2 to 255"),
        ({"learning_rate": -1}, "learning_rate must be a positive finite number"),
    ],
)
def test_invalid_parameters_are_refused_naming_the_parameter(params, message):
    X, Y = _threshold_rule(50)
    with pytest.raises(RankingInputError, match=message):
        BoostedRPCRanker(**params).fit(X, Y)


def test_a_broken_boosted_model_file_is_refused_naming_the_problem(tmp_path):
    X, Y = _threshold_rule(200)
    data = BoostedRPCRanker(**SMALL).fit(X, Y).to_dict()
    data["pairs"][0]["trees"][0]["left"][0] = 999  # a child outside the tree
    (tmp_path / "broken.json").write_text(json.dumps(data))
    with pytest.raises(RankingInputError, match="broken.json: .*node arrays are not consistent"):
        RPCRanker.load(tmp_path / "broken.json")
    data["base"] = "forest"
    (tmp_path / "forest.json").write_text(json.dumps(data))
    with pytest.raises(RankingInputError, match="base 'forest' is not supported"):
        RPCRanker.load(tmp_path / "forest.json")
