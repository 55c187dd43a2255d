"""RPC with gradient-boosted trees as base classifiers (beyond the paper, Section 4.1).

The paper's base classifier is a logistic regression per label pair (:mod:`mentalsim.ranking`).
What decides a good removal order is often a threshold on one relation ("the box rests on the
other one", "the can stands within 2 cm of the open front"), which a linear model can only
approximate. :class:`BoostedRPCRanker` keeps everything of RPC (the training rows, the pair
weights, the soft vote of Eq. 4.2-4.4) and replaces each pair's classifier by scikit-learn's
``HistGradientBoostingClassifier`` of shallow trees. The fitted trees are exported as plain
arrays: the model file is JSON (``docs/ranking.md``) and prediction needs no scikit-learn.
"""

from __future__ import annotations

import math
import numbers
from typing import Any

import numpy as np
from scipy.special import expit
from sklearn.ensemble import HistGradientBoostingClassifier
from threadpoolctl import threadpool_limits

from mentalsim.errors import RankingInputError
from mentalsim.ranking import (
    FORMAT,
    PairwiseRanker,
    _is_count,
    _merge,
    json_params,
    ranker_parameters,
)

BASE = "boosted_trees"  # the model file's "base"
FORMAT_VERSION = 3  # the first version with "base"


def _is_real(low: float, high: float = math.inf):
    return lambda v: isinstance(v, numbers.Real) and not isinstance(v, bool) and low < v < high


@ranker_parameters
class BoostedRPCRanker(PairwiseRanker):
    """Label ranking by pairwise comparison with gradient-boosted trees per label pair.

    Pair k's classifier is fitted on the merged training rows (identical feature rows carry
    their summed weight and weighted fraction of "i before j", as in
    :class:`~mentalsim.ranking.RPCRanker`): each row enters as a positive example of weight
    ``w * fraction`` and a negative one of weight ``w * (1 - fraction)``, which is the same log
    loss. Features are cut into at most ``max_bins`` bins at quantiles of the distinct rows,
    unweighted; the trees' thresholds are then mapped back to feature values, so a fitted
    model predicts from raw features.

    Parameters
    ----------
    n_trees : int, default=300
        Boosting iterations (trees) per pair; no early stopping, so the fit is deterministic.
    learning_rate : float, default=0.1
    max_depth : int, default=3
        Depth of every tree: 3 lets a tree combine three relations.
    l2_regularization : float, default=1.0
        L2 penalty on the leaf values.
    max_bins : int, default=255
        Candidate thresholds per feature.
    min_samples_leaf : int, default=20
        Fewest merged rows in a leaf.
    voting, preference_weights
        The vote (Eq. 4.2-4.5), as for :class:`~mentalsim.ranking.PairwiseRanker`.

    Attributes
    ----------
    pairs_ : list of dict
        Per pair (i, j), i < j, in the order of ``numpy.triu_indices``: ``{"constant": p}``
        when the pair's outcome never varied, else ``{"baseline": b, "trees": [...]}``, each
        tree the arrays ``feature``, ``threshold``, ``left``, ``right``, ``value`` of its nodes
        (``feature`` -1 at a leaf; a row goes left where ``x[feature] <= threshold``).
    n_iter_ : int
        ``n_trees``.
    label_names_, feature_names_in_, n_features_in_, preference_weights_, cross_validation_
        As for :class:`~mentalsim.ranking.PairwiseRanker` (``fit`` sets no cross-validation
        record; ``mentalsim.factory.training.fit_ranker`` adds the scores of its folds).
    """

    n_trees: int = 300
    learning_rate: float = 0.1
    max_depth: int = 3
    l2_regularization: float = 1.0
    max_bins: int = 255
    min_samples_leaf: int = 20

    _parameter_checks = {
        "n_trees": (_is_count(1), "an integer >= 1"),
        "learning_rate": (_is_real(0.0), "a positive finite number"),
        "max_depth": (_is_count(1), "an integer >= 1"),
        "l2_regularization": (lambda v: _is_real(-1e-300)(v) and v >= 0, "a number >= 0"),
        "max_bins": (lambda v: _is_count(2)(v) and v <= 255, "an integer from 2 to 255"),
        "min_samples_leaf": (_is_count(1), "an integer >= 1"),
    }

    def _fit_samples(self, X, Y, weight, groups) -> None:
        """Fit one boosted classifier per label pair."""
        self._compiled_pairs = None  # a refit's trees are compiled anew
        data = _merge(X, Y, weight)
        self.preference_weights_ = data.preference_weights
        self._vote_weights()
        edges = _bin_edges(data.rows, int(self.max_bins))
        binned = np.column_stack(
            [np.searchsorted(e, data.rows[:, c], side="left") for c, e in enumerate(edges)]
        ).astype(float)
        self.pairs_ = []
        with threadpool_limits(1):  # deterministic and polite beside the planners
            for k in range(data.weight.shape[1]):
                if data.always[k] or data.never[k]:
                    self.pairs_.append({"constant": 1.0 if data.always[k] else 0.0})
                    continue
                self.pairs_.append(self._fit_pair(binned, edges, data.weight[:, k],
                                                  data.fraction[:, k]))  # fmt: skip
        self.n_iter_ = int(self.n_trees)

    def _fit_pair(self, binned, edges, weight, fraction) -> dict[str, Any]:
        y = np.repeat([1, 0], len(binned))
        w = np.concatenate([weight * fraction, weight * (1.0 - fraction)])
        kept = w > 0
        classifier = HistGradientBoostingClassifier(
            max_iter=int(self.n_trees), learning_rate=float(self.learning_rate),
            max_depth=int(self.max_depth), l2_regularization=float(self.l2_regularization),
            max_bins=int(self.max_bins), min_samples_leaf=int(self.min_samples_leaf),
            early_stopping=False,
        )  # fmt: skip
        classifier.fit(np.vstack([binned, binned])[kept], y[kept], sample_weight=w[kept])
        baseline = float(np.ravel(classifier._baseline_prediction)[0])
        trees = [_export_tree(p[0].nodes, edges) for p in classifier._predictors]
        return {"baseline": baseline, "trees": trees}

    def _predict_pairs(self, X: np.ndarray) -> np.ndarray:
        compiled = self._compiled()
        p = np.empty((len(X), len(compiled)))
        for k, pair in enumerate(compiled):
            p[:, k] = pair if isinstance(pair, float) else expit(_raw(pair, X))
        return p

    def _compiled(self) -> list:
        """Per pair its constant, or its trees as padded node arrays (built once)."""
        if getattr(self, "_compiled_pairs", None) is None:
            self._compiled_pairs = [
                float(pair["constant"]) if "constant" in pair else _compile(pair)
                for pair in self.pairs_
            ]
        return self._compiled_pairs

    def to_dict(self) -> dict[str, Any]:
        """The fitted model as JSON-serialisable data (see ``docs/ranking.md``)."""
        self._check_fitted()
        params = json_params(self.get_params())
        first, second = np.triu_indices(len(self.label_names_), k=1)
        pairs = [
            {"labels": [int(i), int(j)], **pair}
            for i, j, pair in zip(first, second, self.pairs_, strict=True)
        ]
        return {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "base": BASE,
            "params": params,
            "label_names": list(self.label_names_),
            "feature_names": self.feature_names_in_,
            "n_features": int(self.n_features_in_),
            "preference_weights": self.preference_weights_.tolist(),
            "pairs": pairs,
            "cross_validation": self.cross_validation_,
        }

    def _read_fit(self, data: dict[str, Any]) -> None:
        self.n_features_in_ = int(data["n_features"])
        self.cross_validation_ = _check_scores(data["cross_validation"])
        self.pairs_ = [_check_pair(p, self.n_features_in_) for p in data["pairs"]]
        self.n_iter_ = int(self.n_trees)

    @classmethod
    def _check_format_version(cls, data: dict[str, Any]) -> None:
        if data.get("format_version") != FORMAT_VERSION or data.get("base") != BASE:
            raise RankingInputError(
                f"not a boosted RPC model: 'format_version' must be {FORMAT_VERSION} and 'base' "
                f"{BASE!r}"
            )

    def _check_fitted(self) -> None:
        if not hasattr(self, "pairs_"):
            raise RankingInputError("this BoostedRPCRanker is not fitted yet: call fit(X, Y) first")


def _bin_edges(rows: np.ndarray, max_bins: int) -> list[np.ndarray]:
    """Per feature the bin edges: midpoints of its distinct values when they are few, else
    ``max_bins`` quantiles (unweighted, of the distinct rows)."""
    edges = []
    for column in rows.T:
        values = np.unique(column)
        if len(values) <= max_bins:
            edges.append((values[:-1] + values[1:]) / 2)
        else:
            cuts = np.quantile(values, np.linspace(0, 1, max_bins + 1)[1:-1])
            edges.append(np.unique(cuts))
    return edges


def _export_tree(nodes: np.ndarray, edges: list[np.ndarray]) -> dict[str, list]:
    """A fitted tree's nodes with thresholds on raw feature values.

    The classifier saw bin numbers ``b = #(edges < x)`` and sends ``b <= t`` left; for an
    integer b that is ``b <= floor(t)``, i.e. ``x <= edges[floor(t)]``.
    """
    leaf = nodes["is_leaf"].astype(bool)
    feature = np.where(leaf, -1, nodes["feature_idx"]).astype(int)
    threshold = [
        0.0 if f < 0 else float(edges[f][int(math.floor(t))])
        for f, t in zip(feature, nodes["num_threshold"], strict=True)
    ]
    return {
        "feature": feature.tolist(),
        "threshold": threshold,
        "left": np.where(leaf, 0, nodes["left"]).astype(int).tolist(),
        "right": np.where(leaf, 0, nodes["right"]).astype(int).tolist(),
        "value": np.where(leaf, nodes["value"], 0.0).astype(float).tolist(),
    }


def _check_scores(record: Any) -> dict[str, Any] | None:
    """A cross-validation record of a fixed model: the ``scores`` of its ``folds``."""
    if record is None:
        return None
    scores = np.asarray(record["scores"], dtype=float)
    if scores.shape != (int(record["folds"]),):
        raise ValueError("'cross_validation' must hold one score per fold")
    return {"folds": int(record["folds"]), "scoring": str(record["scoring"]),
            "scores": scores.tolist()}  # fmt: skip


def _check_pair(pair: dict[str, Any], n_features: int) -> dict[str, Any]:
    if "constant" in pair:
        if pair["constant"] not in (0, 1):
            raise ValueError(f"pair {pair['labels']}: 'constant' must be 0 or 1")
        return {"constant": float(pair["constant"])}
    trees = []
    for tree in pair["trees"]:
        sizes = {len(tree[key]) for key in ("feature", "threshold", "left", "right", "value")}
        feature = np.asarray(tree["feature"], dtype=int)
        nodes = len(feature)
        children = np.concatenate([tree["left"], tree["right"]])[np.tile(feature >= 0, 2)]
        if (
            len(sizes) != 1
            or not nodes
            or (feature >= n_features).any()
            or ((children <= 0) | (children >= nodes)).any()
            or not np.isfinite(np.concatenate([tree["threshold"], tree["value"]])).all()
        ):
            raise ValueError(f"pair {pair['labels']}: a tree's node arrays are not consistent")
        trees.append({key: list(tree[key]) for key in ("feature", "threshold", "left", "right",
                                                        "value")})  # fmt: skip
    if not math.isfinite(pair["baseline"]):
        raise ValueError(f"pair {pair['labels']}: 'baseline' must be finite")
    return {"baseline": float(pair["baseline"]), "trees": trees}


def _compile(pair: dict[str, Any]) -> tuple:
    """A pair's trees as arrays of shape (n_trees, max_nodes), leaves pointing at themselves."""
    trees = pair["trees"]
    size = max(len(t["feature"]) for t in trees)

    def padded(key, fill, dtype):
        out = np.full((len(trees), size), fill, dtype=dtype)
        for k, tree in enumerate(trees):
            out[k, : len(tree[key])] = tree[key]
        return out

    feature = padded("feature", -1, np.intp)
    leaf = feature < 0
    index = np.broadcast_to(np.arange(size), feature.shape)
    left = np.where(leaf, index, padded("left", 0, np.intp))
    right = np.where(leaf, index, padded("right", 0, np.intp))
    depth = _depth(left, right, leaf)
    return (pair["baseline"], np.maximum(feature, 0), padded("threshold", 0.0, float), left,
            right, padded("value", 0.0, float), depth)  # fmt: skip


def _depth(left: np.ndarray, right: np.ndarray, leaf: np.ndarray) -> int:
    """The number of steps from the roots to the deepest leaf."""
    node = np.zeros((len(left), 1), dtype=np.intp)
    trees = np.arange(len(left))[:, None]
    for steps in range(left.shape[1]):
        if leaf[trees, node].all():
            return steps
        node = np.concatenate([left[trees, node], right[trees, node]], axis=1)
    return left.shape[1]


def _raw(compiled: tuple, X: np.ndarray) -> np.ndarray:
    """The summed leaf values plus the baseline: the log-odds of "i before j" per row of X."""
    baseline, feature, threshold, left, right, value, depth = compiled
    trees = np.arange(feature.shape[0])[None, :]
    node = np.zeros((len(X), feature.shape[0]), dtype=np.intp)
    rows = np.arange(len(X))[:, None]
    for _ in range(depth):
        goes_left = X[rows, feature[trees, node]] <= threshold[trees, node]
        node = np.where(goes_left, left[trees, node], right[trees, node])
    return baseline + value[trees, node].sum(axis=1)
