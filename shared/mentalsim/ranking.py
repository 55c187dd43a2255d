"""Label ranking by pairwise comparison (RPC): the learned manipulation strategy (Section 4.1,
Section 4.5, Eq. 4.2-4.5).

One ridge-regularised logistic regression per label pair (i, j), i < j, estimates the
confidence ``C_ij = P(label i before label j | x)`` (the paper's base classifier, its
references 45 and 52). The votes ``C_ij`` are summed per label (Eq. 4.2, optionally weighted by
preference weights, Eq. 4.3-4.5) and the labels are ranked by their sums.
:class:`RPCRankerCV` chooses the ridge strength by cross-validation over groups of samples
(the base scenes), as scikit-learn's ``LogisticRegressionCV`` does over folds.

:class:`PairwiseRanker` is what every ranker shares: the parameters of the vote, ``fit``'s
arguments and checks, prediction and the model file. :class:`RPCRanker`, :class:`RPCRankerCV`
and :class:`mentalsim.boosting.BoostedRPCRanker` derive from it, each declaring only its own
parameters and how it fits its pair classifiers.
"""

from __future__ import annotations

import json
import math
import numbers
import warnings
from abc import ABCMeta, abstractmethod
from collections.abc import Callable, Sequence
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, Self

import numpy as np
from numpy.typing import ArrayLike
from scipy.special import expit
from sklearn.base import BaseEstimator
from sklearn.exceptions import ConvergenceWarning
from threadpoolctl import threadpool_limits

from mentalsim.errors import RankingInputError, read_json
from mentalsim.metrics import check_ranks, kendall_tau, preference_weights, ranks_to_order

FORMAT = "mentalsim.rpc_ranker"
FORMAT_VERSION = 2  # 2 added "cross_validation"; files of version 1 are still read
_READABLE_VERSIONS = (1, 2)


def _is_number(value: Any) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


def _is_positive(value: Any) -> bool:
    return _is_number(value) and 0 < value < math.inf


def _is_grid(value: Any) -> bool:
    if isinstance(value, numbers.Integral) and not isinstance(value, bool):
        return value >= 1
    if isinstance(value, str | bytes) or not isinstance(value, Sequence | np.ndarray):
        return False
    return len(value) >= 1 and all(_is_positive(c) for c in value)


def _is_count(low: int) -> Callable[[Any], bool]:
    return lambda v: isinstance(v, numbers.Integral) and not isinstance(v, bool) and v >= low


def json_params(params: dict[str, Any]) -> dict[str, Any]:
    """A ranker's ``get_params()`` as JSON data: a matrix of ``preference_weights`` as lists."""
    weights = params["preference_weights"]
    if not (weights is None or isinstance(weights, str)):
        params["preference_weights"] = np.asarray(weights).tolist()
    return params


#: Declares a ranker's parameters as dataclass fields, each in the class that introduces it
#: (its subclasses inherit it): the generated ``__init__`` is the keyword-only signature that
#: scikit-learn's ``get_params``, ``set_params`` and ``clone`` introspect, and ``eq=False``,
#: ``repr=False`` keep ``BaseEstimator``'s repr and the identity equality and hash. Each such
#: class checks its parameters in its ``_parameter_checks`` (``PairwiseRanker._check_params``).
ranker_parameters = dataclass(eq=False, repr=False, kw_only=True)


@ranker_parameters
class PairwiseRanker(BaseEstimator, metaclass=ABCMeta):
    """Label ranking by pairwise comparison (RPC, Section 4.1): what every ranker shares.

    One base classifier per label pair (i, j), i < j, gives the confidence
    ``C_ij = P(label i before label j | x)``; every label sums its votes (Eq. 4.2-4.4) and the
    labels are ranked by their sums. A subclass declares the parameters of its base
    classifiers and provides their fit (``_fit_samples``), their confidences
    (``_predict_pairs``) and their part of the model file (``to_dict``, ``_read_fit``,
    ``_check_format_version``); ``fit`` with the checks of the training data, prediction,
    scoring and reading the model file are shared. All rankers take the same ``fit``
    arguments, so any one of them can stand in for another, and :meth:`load` and
    :meth:`from_dict` read the model file of every one of them.

    Parameters
    ----------
    voting : {"soft", "binary"}, default="soft"
        ``C_ij`` in the vote (Eq. 4.2): the confidence in [0, 1], or 1 if it exceeds 0.5 and
        0 otherwise.
    preference_weights : None, "training" or array-like of shape (n_labels, n_labels), \
default=None
        Preference weights ``w_ij`` of Eq. 4.3-4.5. With weights a label earns
        ``v_ij = w_ij * C_ij`` from pair (i, j) if ``C_ij > 0.5`` and nothing otherwise;
        "training" uses ``preference_weights_``.

    Attributes
    ----------
    n_features_in_ : int
        Number of features seen in ``fit``.
    feature_names_in_ : list of str or None
        The ``feature_names`` given to ``fit``.
    label_names_ : list of str
        The ``label_names`` given to ``fit``, else ``"0", "1", ...``.
    preference_weights_ : ndarray of shape (n_labels, n_labels)
        Eq. 4.5 on the training rankings: weighted fraction of samples ranking i before j.
    n_iter_ : int
        Iterations of the last fit (Newton steps of its slowest pair, or trees per pair).
    cross_validation_ : dict or None
        How the model's parameters were chosen or scored by cross-validation (kept by save
        and load); None after a fit that chose nothing.

    Notes
    -----
    Ties between vote sums are broken deterministically: the lower label index comes first.
    ``voting``, ``preference_weights`` only affect prediction and may be changed on a fitted
    model with ``set_params``.
    """

    voting: str = "soft"
    preference_weights: str | ArrayLike | None = None

    #: ``{name: (valid, expected)}`` for the parameters this class declares (not inherited
    #: ones); ``_check_params`` checks those of every class of the ranker.
    _parameter_checks = {
        "voting": (lambda v: isinstance(v, str) and v in ("soft", "binary"), "'soft' or 'binary'"),
        "preference_weights": (
            lambda v: v is None or not isinstance(v, str) or v == "training",
            "None, 'training' or an array of shape (n_labels, n_labels)",
        ),
    }

    def fit(
        self,
        X: ArrayLike,
        Y: ArrayLike,
        sample_weight: ArrayLike | None = None,
        *,
        pair_weight: ArrayLike | None = None,
        groups: ArrayLike | None = None,
        label_names: Sequence[str] | None = None,
        feature_names: Sequence[str] | None = None,
    ) -> Self:
        """Fit one base classifier per label pair (Section 4.1).

        Parameters
        ----------
        X : array-like of shape (n_samples, n_features)
            Scene features.
        Y : array-like of shape (n_samples, n_labels)
            Rankings: ``Y[s, j]`` is the position of label j in sample s, 1 = first; every
            row a permutation of 1..n_labels.
        sample_weight : array-like of shape (n_samples,), default=None
            Non-negative weight per sample; samples of weight 0 are ignored. It also weighs
            ``preference_weights_`` (and the standardisation of :class:`RPCRanker`).
        pair_weight : array-like of shape (n_samples, n_pairs), default=None
            Non-negative multiplier of ``sample_weight`` per sample and label pair, pairs in
            the order of ``numpy.triu_indices(n_labels, 1)``: pair k's classifier weighs
            sample s by ``sample_weight[s] * pair_weight[s, k]`` (0: it ignores the sample).
            None: all ones (the same fit).
        groups : array-like of shape (n_samples,), default=None
            Group of each sample (e.g. its base scene): used by :class:`RPCRankerCV` to form
            its folds; the other rankers check its shape and ignore it.
        label_names : sequence of str of length n_labels, default=None
        feature_names : sequence of str of length n_features, default=None

        Returns
        -------
        self : PairwiseRanker
            The fitted ranker; ``cross_validation_`` is the record of the fit's
            cross-validation, None for a ranker that does not cross-validate.
        """
        self._check_params()
        X, Y, weight, groups = self._check_training_data(
            X, Y, sample_weight, pair_weight, groups, label_names, feature_names
        )
        self.cross_validation_ = self._fit_samples(X, Y, weight, groups)
        return self

    @abstractmethod
    def _fit_samples(
        self, X: np.ndarray, Y: np.ndarray, weight: _Weights, groups: np.ndarray | None
    ) -> dict[str, Any] | None:
        """Fit the pair classifiers on the checked samples of positive weight (and their
        groups, if given); returns the record of the cross-validation, or None."""

    @abstractmethod
    def _predict_pairs(self, X: np.ndarray) -> np.ndarray:
        """P(label i before label j) of the checked features ``X``, of shape (n_samples,
        n_pairs), pairs in the order of ``numpy.triu_indices(n_labels, 1)``."""

    @abstractmethod
    def to_dict(self) -> dict[str, Any]:
        """The fitted model as JSON-serialisable data (see ``docs/ranking.md``)."""

    @abstractmethod
    def _check_fitted(self) -> None:
        """Raise a :class:`RankingInputError` unless the model is fitted."""

    @abstractmethod
    def _read_fit(self, data: dict[str, Any]) -> None:
        """Set the fitted attributes that :meth:`to_dict` wrote of the base classifiers (and
        ``n_features_in_``, ``n_iter_``, ``cross_validation_``); raise a ``ValueError``
        (``KeyError``, ``TypeError``) where ``data`` is not consistent."""

    @classmethod
    @abstractmethod
    def _check_format_version(cls, data: dict[str, Any]) -> None:
        """Raise a :class:`RankingInputError` unless this class reads ``data``'s format version."""

    def _check_training_data(
        self, X, Y, sample_weight, pair_weight, groups, label_names, feature_names
    ) -> tuple[np.ndarray, np.ndarray, _Weights, np.ndarray | None]:
        """``X``, ``Y``, the weights (``sample_weight``, and ``pair_weight`` times it as
        columns) and the ``groups`` of the samples of positive sample weight; sets the names
        and ``n_features_in_``."""
        X = _check_features(X)
        Y = check_ranks(Y, name="Y")
        if Y.ndim != 2 or len(Y) != len(X):
            raise RankingInputError(
                f"Y must have shape ({len(X)}, n_labels) to match X, got shape {Y.shape}"
            )
        sample = _check_sample_weight(sample_weight, len(X))
        weight = _Weights(sample, sample[:, None] * _check_pair_weight(pair_weight, Y.shape))
        self.label_names_ = _check_names(label_names, Y.shape[1], "label_names") or [
            str(label) for label in range(Y.shape[1])
        ]
        self.feature_names_in_ = _check_names(feature_names, X.shape[1], "feature_names")
        self.n_features_in_ = X.shape[1]
        kept = sample > 0
        if groups is not None:
            groups = np.asarray(groups)
            if groups.shape != kept.shape:
                raise RankingInputError(
                    f"groups must have shape {kept.shape}, got shape {groups.shape}"
                )
            groups = groups[kept]
        return X[kept], Y[kept], weight[kept], groups

    def predict_proba_pairs(self, X: ArrayLike) -> np.ndarray:
        """Pairwise confidences of the base classifiers.

        Parameters
        ----------
        X : array-like of shape (n_samples, n_features)

        Returns
        -------
        P : ndarray of shape (n_samples, n_labels, n_labels)
            ``P[s, i, j]`` = P(label i before label j), ``P[s, j, i] = 1 - P[s, i, j]``;
            the diagonal is 0.
        """
        X = self._check_predict_features(X)
        p = self._predict_pairs(X)
        n_labels = len(self.label_names_)
        first, second = np.triu_indices(n_labels, k=1)
        P = np.zeros((len(X), n_labels, n_labels))
        P[:, first, second] = p
        P[:, second, first] = 1.0 - p
        return P

    def predict(self, X: ArrayLike) -> np.ndarray:
        """Rank the labels by their vote sums (Eq. 4.2-4.4), ties to the lower label index.

        Parameters
        ----------
        X : array-like of shape (n_samples, n_features)
            Scene features, as for :meth:`predict_proba_pairs`.

        Returns
        -------
        Y : ndarray of int64 of shape (n_samples, n_labels)
            Rankings, ``Y[s, j]`` the position of label j, 1 = first.
        """
        return self.rank_pairs(self.predict_proba_pairs(X))

    def rank_pairs(self, P: np.ndarray) -> np.ndarray:
        """The rankings :meth:`predict` gives for pairwise confidences ``P`` of shape
        (n_samples, n_labels, n_labels), as :meth:`predict_proba_pairs` returns them."""
        w = self._vote_weights()
        votes = (P > 0.5).astype(float) if self.voting == "binary" else P
        if w is not None:
            votes = np.where(votes > 0.5, w * votes, 0.0)
        order = np.argsort(-votes.sum(axis=2), axis=1, kind="stable")
        return np.argsort(order, axis=1) + 1

    def score(self, X: ArrayLike, Y: ArrayLike) -> float:
        """Mean Kendall's tau (Eq. 4.7) between ``predict(X)`` and the rankings ``Y``.

        Parameters
        ----------
        X : array-like of shape (n_samples, n_features)
        Y : array-like of shape (n_samples, n_labels)

        Returns
        -------
        tau : float
        """
        return float(np.mean(kendall_tau(self.predict(X), Y)))

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> PairwiseRanker:
        """Rebuild a fitted model from :meth:`to_dict` data; it predicts exactly the same.

        Every ranker class reads the data of every ranker: a file without a ``"base"`` comes
        back as an :class:`RPCRanker` (a model fitted by :class:`RPCRankerCV` as the
        RPCRanker of its chosen ``C``, with its ``cross_validation_`` record), a file with
        ``"base": "boosted_trees"`` as a :class:`mentalsim.boosting.BoostedRPCRanker`.
        """
        kind = _ranker_class(data)
        kind._check_format_version(data)
        try:
            model = kind(**data["params"])
            model._check_params()
            model.label_names_ = [str(name) for name in data["label_names"]]
            names = data["feature_names"]
            model.feature_names_in_ = None if names is None else [str(name) for name in names]
            model.preference_weights_ = np.array(data["preference_weights"], dtype=float)
            n_labels = len(model.label_names_)
            expected = np.column_stack(np.triu_indices(n_labels, k=1)).tolist()
            if [pair["labels"] for pair in data["pairs"]] != expected:
                raise ValueError(f"'pairs' must list the label pairs {expected} in order")
            model._read_fit(data)
            if model.preference_weights_.shape != (n_labels, n_labels) or (
                names is not None and len(names) != model.n_features_in_
            ):
                raise ValueError("array sizes do not match the numbers of labels and features")
            model._vote_weights()
        except KeyError as error:
            raise RankingInputError(f"invalid RPCRanker model: missing field {error}") from None
        except (TypeError, ValueError) as error:  # RankingInputError is a ValueError
            raise RankingInputError(f"invalid RPCRanker model: {error}") from None
        return model

    def save(self, path: str | Path) -> None:
        """Write the fitted model to ``path`` as JSON (no pickle)."""
        Path(path).write_text(json.dumps(self.to_dict(), allow_nan=False) + "\n")

    @classmethod
    def load(cls, path: str | Path) -> PairwiseRanker:
        """Read a model written by :meth:`save` (of any ranker, as :meth:`from_dict`)."""
        data = read_json(path, "RPCRanker model", RankingInputError)
        try:
            return cls.from_dict(data)
        except RankingInputError as error:
            raise RankingInputError(f"{path}: {error}") from None

    def _check_params(self) -> None:
        """Check every parameter by the ``_parameter_checks`` of the class declaring it."""
        for klass in reversed(type(self).__mro__):
            for name, (valid, expected) in vars(klass).get("_parameter_checks", {}).items():
                value = getattr(self, name)
                if not valid(value):
                    raise RankingInputError(
                        f"{type(self).__name__} parameter {name} must be {expected}, got {value!r}"
                    )

    def _check_predict_features(self, X: ArrayLike) -> np.ndarray:
        self._check_fitted()
        X = _check_features(X)
        if X.shape[1] != self.n_features_in_:
            raise RankingInputError(
                f"X has {X.shape[1]} features, but this {type(self).__name__} was fitted with "
                f"{self.n_features_in_}"
            )
        return X

    def _vote_weights(self) -> np.ndarray | None:
        """The w_ij of Eq. 4.4 for the current ``preference_weights`` parameter, or None."""
        self._check_params()
        if self.preference_weights is None:
            return None
        if isinstance(self.preference_weights, str):
            return self.preference_weights_
        n_labels = len(self.label_names_)
        w = np.asarray(self.preference_weights, dtype=float)
        if w.shape != (n_labels, n_labels):
            raise RankingInputError(
                f"preference_weights must have shape ({n_labels}, {n_labels}), got {w.shape}"
            )
        if not ((w >= 0) & (w <= 1)).all():
            raise RankingInputError("preference_weights must hold values in [0, 1]")
        return w


@ranker_parameters
class _LogisticRPC(PairwiseRanker):
    """RPC with ridge logistic base classifiers fitted by Newton's method: what
    :class:`RPCRanker` and :class:`RPCRankerCV` share (their ``tol``, ``max_iter``, the
    attributes of the fit, prediction and the model file of version 2)."""

    tol: float = 1e-6
    max_iter: int = 100

    _parameter_checks = {
        "tol": (_is_positive, "a positive finite number"),
        "max_iter": (_is_count(1), "an integer >= 1"),
    }

    def _fit_pairs(
        self, data: _Merged, *, C: float, start: np.ndarray | None = None
    ) -> np.ndarray | None:
        """Fit the pair classifiers on merged rows; returns the parameters of the pairs that
        vary (coefficients and intercept per row), the warm start of a fit with another C."""
        self.mean_, self.scale_ = data.mean, data.scale
        self.preference_weights_ = data.preference_weights
        self._vote_weights()
        varies = ~(data.always | data.never)
        self.coef_ = np.zeros((len(varies), data.rows.shape[1]))
        self.intercept_ = np.where(data.always, np.inf, np.where(data.never, -np.inf, 0.0))
        self.n_iter_ = 0
        if not varies.any():
            return None
        params, self.n_iter_ = _fit_logistic(
            (data.rows - data.mean) / data.scale,
            data.weight[:, varies],
            data.fraction[:, varies],
            C=C,
            tol=float(self.tol),
            max_iter=int(self.max_iter),
            start=start,
        )
        self.coef_[varies], self.intercept_[varies] = params[:, :-1], params[:, -1]
        return params

    def _predict_pairs(self, X: np.ndarray) -> np.ndarray:
        return expit(((X - self.mean_) / self.scale_) @ self.coef_.T + self.intercept_)

    def to_dict(self) -> dict[str, Any]:
        """The fitted model as JSON-serialisable data (see ``docs/ranking.md``)."""
        self._check_fitted()
        params = json_params(self._ranker_params())
        params["C"], params["tol"] = float(params["C"]), float(params["tol"])
        params["max_iter"] = int(params["max_iter"])
        pairs = []
        first, second = np.triu_indices(len(self.label_names_), k=1)
        for i, j, coef, intercept in zip(first, second, self.coef_, self.intercept_, strict=True):
            pair: dict[str, Any] = {"labels": [int(i), int(j)]}
            if np.isfinite(intercept):
                pair.update(coef=coef.tolist(), intercept=float(intercept))
            else:
                pair["constant"] = 1.0 if intercept > 0 else 0.0
            pairs.append(pair)
        return {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "params": params,
            "label_names": list(self.label_names_),
            "feature_names": self.feature_names_in_,
            "mean": self.mean_.tolist(),
            "scale": self.scale_.tolist(),
            "preference_weights": self.preference_weights_.tolist(),
            "n_iter": int(self.n_iter_),
            "pairs": pairs,
            "cross_validation": self.cross_validation_,
        }

    def _read_fit(self, data: dict[str, Any]) -> None:
        version = data["format_version"]
        self.cross_validation_ = (
            _check_cross_validation(data["cross_validation"]) if version >= 2 else None
        )
        self.mean_ = np.array(data["mean"], dtype=float)
        self.scale_ = np.array(data["scale"], dtype=float)
        self.n_features_in_ = len(self.mean_)
        self.n_iter_ = int(data["n_iter"])
        pairs = data["pairs"]
        self.coef_ = np.zeros((len(pairs), self.n_features_in_))
        self.intercept_ = np.empty(len(pairs))
        for k, pair in enumerate(pairs):
            if "constant" in pair:
                if pair["constant"] not in (0, 1):
                    raise ValueError(f"pair {pair['labels']}: 'constant' must be 0 or 1")
                self.intercept_[k] = np.inf if pair["constant"] else -np.inf
            else:
                self.coef_[k] = pair["coef"]
                self.intercept_[k] = pair["intercept"]
        if self.scale_.shape != self.mean_.shape:
            raise ValueError("array sizes do not match the numbers of labels and features")
        finite = [self.mean_, self.scale_, self.coef_, self.preference_weights_]
        if not all(np.isfinite(a).all() for a in finite) or (self.scale_ <= 0).any():
            raise ValueError("values must be finite numbers and scales positive")

    @classmethod
    def _check_format_version(cls, data: dict[str, Any]) -> None:
        version = data.get("format_version")
        if version not in _READABLE_VERSIONS:
            readable = ", ".join(map(str, _READABLE_VERSIONS))
            raise RankingInputError(
                f"RPCRanker model format_version {version!r} is not supported (this version "
                f"reads {readable})"
            )

    def _ranker_params(self) -> dict[str, Any]:
        """The parameters of the :class:`RPCRanker` that predicts as this model."""
        return self.get_params()

    def _logistic_params(self) -> dict[str, Any]:
        """This model's parameters that every logistic RPC has (all but ``C`` or its search)."""
        return {field.name: getattr(self, field.name) for field in fields(_LogisticRPC)}

    def _check_fitted(self) -> None:
        if not hasattr(self, "coef_"):
            raise RankingInputError(
                f"this {type(self).__name__} is not fitted yet: call fit(X, Y) first"
            )


@ranker_parameters
class RPCRanker(_LogisticRPC):
    """Label ranking by pairwise comparison with ridge logistic base classifiers.

    Each base classifier minimises scikit-learn's ``LogisticRegression(C=C)`` objective
    ``C * sum_s sample_weight_s * log_loss_s + ||coef||^2 / 2`` (intercept not penalised) on
    standardised features, by Newton's method; with ``pair_weight`` the sample weight of pair
    k's classifier is ``sample_weight_s * pair_weight_sk``. Identical feature rows are merged
    into one row carrying their summed weight and the weighted fraction of "i before j" (per
    pair): the same objective, so repeated scenes with different rankings (R planning
    repetitions) make the classifier estimate the preference probability. A pair whose
    outcome never varies in the training data predicts that outcome with probability exactly 1.

    Parameters
    ----------
    C : float, default=1.0
        Inverse ridge (L2) strength of every base classifier, as in scikit-learn.
    voting, preference_weights
        The vote (Eq. 4.2-4.5), as for :class:`PairwiseRanker`.
    tol : float, default=1e-6
        A pair's Newton iteration stops when every component of the gradient of its objective,
        divided by ``C`` times the pair's summed sample weight, is below ``tol``.
    max_iter : int, default=100
        Maximum number of Newton iterations.

    Attributes
    ----------
    mean_, scale_ : ndarray of shape (n_features,)
        Weighted mean and standard deviation of the training features (scale 1 for a
        constant feature); the classifiers see ``(X - mean_) / scale_``.
    coef_ : ndarray of shape (n_pairs, n_features)
        Coefficients on the standardised features, one row per pair (i, j), i < j, in the
        order of ``numpy.triu_indices(n_labels, 1)``.
    intercept_ : ndarray of shape (n_pairs,)
        Intercepts; ``+inf`` (``-inf``) for a pair where label i always (never) came first.
    n_iter_ : int
        Newton iterations of the last fit (of its slowest pair).
    cross_validation_ : dict or None
        How ``C`` was chosen when :class:`RPCRankerCV` fitted the model (kept by save and
        load): the grid ``Cs``, the number of ``folds``, the ``scoring``'s name and the
        ``scores`` per fold and C. None after :meth:`fit`.
    n_features_in_, feature_names_in_, label_names_, preference_weights_
        As for :class:`PairwiseRanker`.
    """

    C: float = 1.0

    _parameter_checks = {"C": (_is_positive, "a positive finite number")}

    def _fit_samples(self, X, Y, weight, groups) -> None:
        with _one_blas_thread():
            self._fit_pairs(_merge(X, Y, weight), C=float(self.C))


#: ``scoring(estimator, X, Y, *, sample_weight, groups) -> float`` of :class:`RPCRankerCV`:
#: the score (higher is better) of a fitted model on the held-out samples of one fold.
Scoring = Callable[..., float]


def mean_tau(estimator: PairwiseRanker, X, Y, *, sample_weight, groups) -> float:
    """The default scoring of :class:`RPCRankerCV`: Kendall's tau (Eq. 4.7) between the
    prediction and each held-out ranking, averaged with the sample weights."""
    return float(np.average(kendall_tau(estimator.predict(X), Y), weights=sample_weight))


def group_folds(groups: ArrayLike, n_folds: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """``(train, test)`` sample indices of ``min(n_folds, n_groups)`` cross-validation folds.

    The k-th group in sorted order is held out in fold ``k % n_folds``: every group is held out
    once, and no group has samples on both sides of a fold.
    """
    names, index = np.unique(np.asarray(groups), return_inverse=True)
    fold = index.ravel() % min(n_folds, len(names))
    return [(np.flatnonzero(fold != f), np.flatnonzero(fold == f)) for f in np.unique(fold)]


@ranker_parameters
class RPCRankerCV(_LogisticRPC):
    """RPC whose ridge strength ``C`` is chosen by cross-validation over groups of samples.

    The scikit-learn pattern of ``LogisticRegressionCV``: for every fold and every ``C`` of
    the grid an :class:`RPCRanker` is fitted on the other folds and scored on the held-out
    one; ``C_`` is the C of the best mean score over the folds (ties: the smaller C, the
    stronger ridge), and the model is refitted with it on all samples. Samples of one group
    (the repetitions and variants of one base scene) never fall on both sides of a fold:
    ``fit``'s ``groups`` (at least two; None: samples with identical features form a group).
    Within a fold, each C's fit starts from the previous C's solution.

    Parameters
    ----------
    Cs : int or sequence of float, default=8
        The grid of C; an integer k stands for k values log-spaced from 1e-3 to 1e2, a range
        suited to sample weights that sum to 1 per scene (``mentalsim.factory.training``).
    cv : int, default=5
        Number of folds (at most the number of groups).
    scoring : callable or None, default=None
        ``scoring(estimator, X, Y, *, sample_weight, groups) -> float`` on the held-out
        samples of a fold; None: :func:`mean_tau`.
    voting, preference_weights, tol, max_iter
        As for :class:`RPCRanker`.

    Attributes
    ----------
    C_ : float
        The chosen C.
    Cs_ : ndarray of shape (n_Cs,)
        The grid, ascending.
    scores_ : ndarray of shape (n_folds, n_Cs)
        Score of each fold and C.
    cross_validation_ : dict
        ``Cs``, ``folds``, the ``scoring``'s name and ``scores``: saved with the model.
    Others as :class:`RPCRanker` (of the refit with ``C_``).
    """

    Cs: int | Sequence[float] = 8
    cv: int = 5
    scoring: Scoring | None = None

    _parameter_checks = {
        "Cs": (_is_grid, "an integer >= 1 or a sequence of positive finite numbers"),
        "cv": (_is_count(2), "an integer >= 2"),
        "scoring": (lambda v: v is None or callable(v), "None or a callable"),
    }

    def _fit_samples(self, X, Y, weight, groups) -> dict[str, Any]:
        """Choose C by cross-validation, then fit on all samples with it; every fold's fit
        weighs its samples and pairs as ``fit``'s arguments say."""
        if groups is None:
            groups = _unique_rows(X)[1]
        folds = group_folds(groups, int(self.cv))
        if len(folds) < 2:
            raise RankingInputError("cross-validation needs samples of at least 2 groups")
        grid = (
            np.logspace(-3, 2, self.Cs)
            if isinstance(self.Cs, numbers.Integral)
            else np.sort(np.asarray(self.Cs, dtype=float))
        )
        scoring = mean_tau if self.scoring is None else self.scoring
        fold_model = RPCRanker(**self._logistic_params())
        fold_model.label_names_ = self.label_names_
        fold_model.feature_names_in_ = self.feature_names_in_
        fold_model.n_features_in_ = self.n_features_in_
        scores = np.empty((len(folds), len(grid)))
        with _one_blas_thread():
            for f, (train, test) in enumerate(folds):
                merged, start = _merge(X[train], Y[train], weight[train]), None
                for k, C in enumerate(grid):
                    start = fold_model._fit_pairs(merged, C=float(C), start=start)
                    scores[f, k] = scoring(
                        fold_model, X[test], Y[test], sample_weight=weight.sample[test],
                        groups=groups[test],
                    )  # fmt: skip
            self.Cs_, self.scores_ = grid, scores
            self.C_ = float(grid[int(np.argmax(scores.mean(axis=0)))])  # the first of a tie
            self._fit_pairs(_merge(X, Y, weight), C=self.C_)
        return {
            "Cs": grid.tolist(),
            "folds": len(folds),
            "scoring": getattr(scoring, "__name__", type(scoring).__name__),
            "scores": scores.tolist(),
        }

    def _ranker_params(self) -> dict[str, Any]:
        return RPCRanker(C=self.C_, **self._logistic_params()).get_params()


def _ranker_class(data: Any) -> type[PairwiseRanker]:
    """The ranker of model file data: named by its ``"base"`` (format version 3), else the
    logistic :class:`RPCRanker`."""
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise RankingInputError(f"not an RPCRanker model: 'format' must be {FORMAT!r}")
    if "base" not in data:  # format versions 1 and 2: logistic base classifiers
        return RPCRanker
    if data["base"] != "boosted_trees":
        raise RankingInputError(
            f"RPCRanker model base {data['base']!r} is not supported (this version "
            "reads 'boosted_trees' and files without a base: logistic)"
        )
    from mentalsim.boosting import BoostedRPCRanker  # it builds on this module

    return BoostedRPCRanker


def _one_blas_thread():
    """Fits run BLAS single-threaded: threaded small products stall when the other core is
    busy (measured: over 10x slower), and the large ones gain only 1.3x from two threads."""
    return threadpool_limits(limits=1, user_api="blas")


def _check_cross_validation(record: Any) -> dict[str, Any] | None:
    if record is None:
        return None
    Cs, scores = np.asarray(record["Cs"], dtype=float), np.asarray(record["scores"], dtype=float)
    if Cs.ndim != 1 or scores.shape != (int(record["folds"]), len(Cs)):
        raise ValueError("'cross_validation' must hold scores of shape (folds, len(Cs))")
    return {
        "Cs": Cs.tolist(),
        "folds": int(record["folds"]),
        "scoring": str(record["scoring"]),
        "scores": scores.tolist(),
    }


def _check_features(X: ArrayLike) -> np.ndarray:
    try:
        X = np.asarray(X, dtype=float)
    except (TypeError, ValueError):
        raise RankingInputError("X must be a rectangular array of numbers") from None
    if X.ndim != 2 or X.shape[0] == 0 or X.shape[1] == 0:
        raise RankingInputError(
            f"X must have shape (n_samples, n_features) with both >= 1, got shape {X.shape}"
        )
    if not np.isfinite(X).all():
        raise RankingInputError("X contains NaN or infinity")
    return X


def _check_sample_weight(sample_weight: ArrayLike | None, n_samples: int) -> np.ndarray:
    if sample_weight is None:
        return np.ones(n_samples)
    weight = np.asarray(sample_weight, dtype=float)
    if weight.shape != (n_samples,):
        raise RankingInputError(
            f"sample_weight must have shape ({n_samples},), got shape {weight.shape}"
        )
    if not np.isfinite(weight).all() or (weight < 0).any() or weight.sum() <= 0:
        raise RankingInputError("sample_weight must be finite, non-negative, with a positive sum")
    return weight


def _check_pair_weight(pair_weight: ArrayLike | None, shape: tuple[int, int]) -> np.ndarray:
    n_samples, n_labels = shape
    n_pairs = n_labels * (n_labels - 1) // 2
    if pair_weight is None:
        return np.ones((n_samples, n_pairs))
    weight = np.asarray(pair_weight, dtype=float)
    if weight.shape != (n_samples, n_pairs):
        raise RankingInputError(
            f"pair_weight must have shape ({n_samples}, {n_pairs}), one column per label pair, "
            f"got shape {weight.shape}"
        )
    if not np.isfinite(weight).all() or (weight < 0).any():
        raise RankingInputError("pair_weight must be finite and non-negative")
    return weight


def _check_names(names: Sequence[str] | None, count: int, what: str) -> list[str] | None:
    if names is None:
        return None
    names = [str(name) for name in names]
    if len(names) != count:
        raise RankingInputError(f"{what} must hold {count} names, got {len(names)}")
    return names


def _unique_rows(X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distinct rows (in order of first appearance) and each row's index among them."""
    X = np.ascontiguousarray(X)
    index: dict[bytes, int] = {}
    group = np.fromiter(
        (index.setdefault(row.tobytes(), len(index)) for row in X), dtype=np.intp, count=len(X)
    )
    first = np.unique(group, return_index=True)[1]
    return X[first], group


@dataclass(frozen=True)
class _Weights:
    """Training weights per sample (standardisation, Eq. 4.5) and per sample and label pair
    (the pair classifiers: the sample weight times the pair weight)."""

    sample: np.ndarray  # (n_samples,)
    pair: np.ndarray  # (n_samples, n_pairs)

    def __getitem__(self, index) -> _Weights:
        return _Weights(self.sample[index], self.pair[index])


@dataclass(frozen=True)
class _Merged:
    """Training samples with identical feature rows merged (the rows of one repeated scene)."""

    rows: np.ndarray  # (n_rows, n_features), distinct
    weight: np.ndarray  # (n_rows, n_pairs), summed weight of each pair's classifier
    fraction: np.ndarray  # (n_rows, n_pairs), its weighted fraction of samples ranking i before j
    always: np.ndarray  # (n_pairs,), label i came first in every sample the pair weighs
    never: np.ndarray  # (n_pairs,), in none of them
    mean: np.ndarray  # (n_features,), standardisation (sample weights)
    scale: np.ndarray
    preference_weights: np.ndarray  # (n_labels, n_labels), Eq. 4.5 (sample weights)


def _merge(X: np.ndarray, Y: np.ndarray, weight: _Weights) -> _Merged:
    first, second = np.triu_indices(Y.shape[1], k=1)
    before = Y[:, first] < Y[:, second]
    rows, group = _unique_rows(X)
    pair_weight = np.column_stack([np.bincount(group, weights=w) for w in weight.pair.T])
    wins = np.column_stack(
        [np.bincount(group, weights=w * b) for w, b in zip(weight.pair.T, before.T, strict=True)]
    )
    fraction = np.divide(wins, pair_weight, out=np.zeros_like(wins), where=pair_weight > 0)
    counted = weight.pair > 0
    always, never = (before | ~counted).all(axis=0), ~(before & counted).any(axis=0)
    if (always & never).any():
        k = int(np.flatnonzero(always & never)[0])
        raise RankingInputError(
            f"pair_weight gives label pair ({first[k]}, {second[k]}) no sample of positive weight"
        )
    mean, scale = _standardisation(rows, np.bincount(group, weights=weight.sample))
    w = preference_weights(ranks_to_order(Y), Y.shape[1], sample_weight=weight.sample)
    return _Merged(rows, pair_weight, fraction, always, never, mean, scale, w)


def _standardisation(rows: np.ndarray, weight: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Weighted mean and standard deviation per column; a constant column gets its value and 1."""
    constant = (rows == rows[0]).all(axis=0)
    mean = np.where(constant, rows[0], weight @ rows / weight.sum())
    std = np.sqrt(weight @ (rows - mean) ** 2 / weight.sum())
    return mean, np.where(constant, 1.0, std)


def _softplus(z: np.ndarray) -> np.ndarray:
    """log(1 + exp(z)) without overflow."""
    return np.maximum(z, 0.0) + np.log1p(np.exp(-np.abs(z)))


def _fit_logistic(
    X: np.ndarray,
    weight: np.ndarray,
    target: np.ndarray,
    *,
    C: float,
    tol: float,
    max_iter: int,
    start: np.ndarray | None = None,
) -> tuple[np.ndarray, int]:
    """Ridge logistic regression for every column of ``target`` at once, by Newton's method.

    Minimises, per column k, ``C sum_u weight_uk CE(target_uk, sigmoid(X_u coef_k + b_k)) +
    ||coef_k||^2 / 2`` divided by ``C sum_u weight_uk``, with CE the cross-entropy against the
    fraction ``target_uk`` in [0, 1] (``weight`` has a column per column of ``target``). Each
    Newton step solves the exact (n_features + 1)-square Hessian of every unconverged column,
    with a backtracking (Armijo) line search per column.
    Returns the parameters, one row ``(coef_k, b_k)`` per column, and the iterations. The
    iteration starts from ``start`` (such rows) or else from the best constant model.
    """
    n_pairs = target.shape[1]
    design = np.column_stack([X, np.ones(len(X))])
    total = weight.sum(axis=0)
    share = weight / total
    ridge = np.repeat(1.0 / (C * total)[:, None], design.shape[1], axis=1)
    ridge[:, -1] = 0.0  # the intercept is not penalised
    diagonal = np.arange(design.shape[1])

    def objective(params: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        z = design @ params.T
        loss = (share * (_softplus(z) - target * z)).sum(axis=0)
        return loss + 0.5 * (ridge * params**2).sum(axis=1), z

    if start is None:
        params = np.zeros((n_pairs, design.shape[1]))
        mean = np.clip((share * target).sum(axis=0), 1e-6, 1 - 1e-6)
        params[:, -1] = np.log(mean / (1 - mean))  # the best constant model
    else:
        params = np.array(start, dtype=float)
    loss, z = objective(params)
    for iteration in range(max_iter):
        p = expit(z)
        gradient = ((p - target) * share).T @ design + ridge * params
        active = np.abs(gradient).max(axis=1) > tol
        if not active.any():
            return params, iteration
        root = np.sqrt(p[:, active] * (1.0 - p[:, active]) * share[:, active])
        hessian = np.empty((len(root.T), len(diagonal), len(diagonal)))
        for k, r in enumerate(root.T):
            scaled = design * r[:, None]
            hessian[k] = scaled.T @ scaled  # numpy makes this one symmetric rank-k update
        hessian[:, diagonal, diagonal] += ridge[active]
        step = np.zeros_like(params)
        step[active] = -np.linalg.solve(hessian, gradient[active][:, :, None])[:, :, 0]
        slope = (gradient * step).sum(axis=1)
        length = np.ones(n_pairs)
        while True:
            new_loss, new_z = objective(params + length[:, None] * step)
            # Armijo's sufficient decrease, with slack for rounding once converged.
            slack = 16 * np.finfo(float).eps * np.abs(loss)
            accepted = new_loss <= loss + 1e-4 * length * slope + slack
            if accepted.all() or length.min() < 1e-10:
                break
            length[~accepted] /= 2.0
        params += length[:, None] * step
        loss, z = new_loss, new_z
    warnings.warn(
        f"RPCRanker: Newton's method did not converge in max_iter={max_iter} iterations",
        ConvergenceWarning,
        stacklevel=3,
    )
    return params, max_iter
