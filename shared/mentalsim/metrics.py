"""Ranking losses and similarities: discordant pairs, Kendall's tau and the preference-weighted
tau_w (Section 4.5, Eq. 4.5-4.10).

Two representations of the same ranking of ``n`` labels appear in this package:

- a **ranking** (rank vector) ``pi`` of length ``n``: ``pi[j]`` is the position of label ``j``,
  1 = first. This is the format of the label-ranking data sets and of
  :meth:`mentalsim.ranking.RPCRanker.predict`. The metrics take rankings, as Eq. 4.6-4.10
  compare positions ``pi(i) < pi(j)``.
- a **sequence** (order) of length ``n``: the label indices in order, first removed first.
  This is what the planner produces; :func:`preference_weights` takes sequences.

:func:`ranks_to_order` and :func:`order_to_ranks` convert between the two. Every function
accepts one ranking of shape ``(n,)`` or a stack of shape ``(..., n)`` and then works row-wise.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from mentalsim.errors import RankingInputError


def _as_integer_array(values: ArrayLike, name: str) -> np.ndarray:
    try:
        array = np.asarray(values, dtype=float)
    except (TypeError, ValueError):
        raise RankingInputError(f"{name} must be a rectangular array of numbers") from None
    if array.ndim == 0 or array.shape[-1] < 2:
        raise RankingInputError(
            f"{name} must have shape (..., n_labels) with n_labels >= 2, got shape {array.shape}"
        )
    if not np.isfinite(array).all():
        raise RankingInputError(f"{name} contains NaN or infinity")
    if (array != np.round(array)).any():
        raise RankingInputError(f"{name} must hold whole numbers")
    return array.astype(np.int64)


def _check_permutations(array: np.ndarray, start: int, name: str, what: str) -> None:
    n = array.shape[-1]
    rows = array.reshape(-1, n)
    valid = (np.sort(rows, axis=1) == np.arange(start, start + n)).all(axis=1)
    if not valid.all():
        bad = int(np.flatnonzero(~valid)[0])
        raise RankingInputError(
            f"{name} row {bad} is {rows[bad].tolist()}: {what} must be a permutation of "
            f"{start}..{start + n - 1}"
        )


def check_ranks(ranks: ArrayLike, *, name: str = "ranks") -> np.ndarray:
    """Validate rankings and return them as integers.

    Parameters
    ----------
    ranks : array-like of shape (n_labels,) or (..., n_labels)
        Rank vectors, each a permutation of 1..n_labels.
    name : str, default="ranks"
        How error messages call the argument.

    Returns
    -------
    ranks : ndarray of int64, same shape

    Raises
    ------
    RankingInputError
        If a value is not a whole number or a row is not a permutation of 1..n_labels.
    """
    array = _as_integer_array(ranks, name)
    _check_permutations(array, 1, name, "a ranking")
    return array


def ranks_to_order(ranks: ArrayLike) -> np.ndarray:
    """Convert rankings to sequences: ``order[..., k]`` is the label at position ``k + 1``.

    Parameters
    ----------
    ranks : array-like of shape (n_labels,) or (..., n_labels)
        Rank vectors, permutations of 1..n_labels.

    Returns
    -------
    order : ndarray of int64, same shape, permutations of 0..n_labels-1
    """
    return np.argsort(check_ranks(ranks), axis=-1)


def order_to_ranks(order: ArrayLike) -> np.ndarray:
    """Convert sequences to rankings: ``ranks[..., order[..., k]] = k + 1``.

    Parameters
    ----------
    order : array-like of shape (n_labels,) or (..., n_labels)
        Label indices in order, first first; permutations of 0..n_labels-1.

    Returns
    -------
    ranks : ndarray of int64, same shape, permutations of 1..n_labels
    """
    array = _as_integer_array(order, "sequence")
    _check_permutations(array, 0, "sequence", "a sequence")
    return np.argsort(array, axis=-1) + 1


def _discordant(pi: ArrayLike, pi_prime: ArrayLike) -> tuple[np.ndarray, int]:
    """Boolean (..., n_pairs): pair (i, j), i < j, ordered differently (Eq. 4.6); n_labels."""
    pi = check_ranks(pi, name="pi")
    pi_prime = check_ranks(pi_prime, name="pi_prime")
    if pi.shape[-1] != pi_prime.shape[-1]:
        raise RankingInputError(
            f"pi ranks {pi.shape[-1]} labels but pi_prime ranks {pi_prime.shape[-1]}"
        )
    n_labels = pi.shape[-1]
    i, j = np.triu_indices(n_labels, k=1)
    return (pi[..., i] - pi[..., j]) * (pi_prime[..., i] - pi_prime[..., j]) < 0, n_labels


def _tau(loss: np.ndarray, n_labels: int) -> np.float64 | np.ndarray:
    """``1 - 4 loss / (n (n - 1))``: tau (Eq. 4.7) or tau_w (Eq. 4.8) from the loss summed over
    the label pairs; a scalar for one ranking."""
    return (1.0 - 4.0 * loss / (n_labels * (n_labels - 1)))[()]


def discordant_pairs(pi: ArrayLike, pi_prime: ArrayLike) -> np.int64 | np.ndarray:
    """Number of label pairs the two rankings order differently, l(pi, pi') of Eq. 4.6.

    Parameters
    ----------
    pi, pi_prime : array-like of shape (n_labels,) or (..., n_labels)
        Rankings (rank vectors, 1 = first); stacks broadcast against each other.

    Returns
    -------
    count : int or ndarray of int, shape ``(...)``
    """
    return _discordant(pi, pi_prime)[0].sum(axis=-1)[()]


def kendall_tau(pi: ArrayLike, pi_prime: ArrayLike) -> np.float64 | np.ndarray:
    """Kendall's tau, Eq. 4.7: ``1 - 4 l(pi, pi') / (n (n - 1))``, in [-1, 1], of the rankings
    :func:`discordant_pairs` takes: a float, or an ndarray of shape ``(...)`` for stacks.
    """
    discordant, n_labels = _discordant(pi, pi_prime)
    return _tau(discordant.sum(axis=-1), n_labels)


def preference_weights(
    sequences: ArrayLike, n_labels: int, *, sample_weight: ArrayLike | None = None
) -> np.ndarray:
    """Preference weights of Eq. 4.5 from a set of sequences.

    ``w[i, j]`` is the fraction of sequences in which label ``i`` comes before label ``j``,
    so ``w[i, j] + w[j, i] = 1`` off the diagonal; the diagonal is 0.

    Parameters
    ----------
    sequences : array-like of shape (m, n_labels)
        Sequences (orders of label indices, first removed first), each a permutation of
        0..n_labels-1, e.g. the m planning repetitions of one scene.
    n_labels : int
        Number of labels.
    sample_weight : array-like of shape (m,), default=None
        Non-negative weight per sequence; fractions are then weighted fractions.

    Returns
    -------
    w : ndarray of shape (n_labels, n_labels)
    """
    if isinstance(n_labels, bool) or not isinstance(n_labels, int | np.integer) or n_labels < 2:
        raise RankingInputError(f"n_labels must be an integer >= 2, got {n_labels!r}")
    ranks = order_to_ranks(sequences)
    if ranks.ndim != 2 or ranks.shape[1] != n_labels:
        raise RankingInputError(
            f"sequences must have shape (m, {n_labels}), got shape {ranks.shape}"
        )
    if sample_weight is None:
        weights = np.ones(len(ranks))
    else:
        weights = np.asarray(sample_weight, dtype=float)
        if weights.shape != (len(ranks),) or not np.isfinite(weights).all():
            raise RankingInputError(
                f"sample_weight must hold {len(ranks)} finite numbers, got shape {weights.shape}"
            )
        if (weights < 0).any() or weights.sum() <= 0:
            raise RankingInputError("sample_weight must be non-negative with a positive sum")
    before = ranks[:, :, None] < ranks[:, None, :]
    return np.tensordot(weights, before, axes=1) / weights.sum()


def weighted_kendall_tau(
    pi: ArrayLike, pi_prime: ArrayLike, w: ArrayLike
) -> np.float64 | np.ndarray:
    """Preference-weighted Kendall's tau, Eq. 4.8-4.10 with the corrected pair weight.

    ``tau_w = 1 - 4 l_w / (n (n - 1))`` with ``l_w`` the sum of ``d_ij`` over the discordant
    pairs and ``d_ij = 2 (max(w_ij, w_ji) - 0.5)``.

    Eq. 4.10 as printed reads ``d_ij = max(w_ij, w_ji) - 0.5``. That contradicts the paper's
    Fig. 10 (tau_w moves from 1 to tau as the weights go from 0.5 to 1) and the values of
    Section 6.2.5 (tau = 0.333 with tau_w = 0.387 for four labels, where the printed formula
    cannot go below 2/3). The factor 2 restores both: tau_w = tau when every weight is 0 or 1,
    and tau_w = 1 when every weight is 0.5.

    Parameters
    ----------
    pi, pi_prime : array-like of shape (n_labels,) or (..., n_labels)
        Rankings (rank vectors, 1 = first); stacks broadcast against each other.
    w : array-like of shape (n_labels, n_labels) or (..., n_labels, n_labels)
        Preference weights in [0, 1] (:func:`preference_weights`); a stack gives each
        ranking its own weights.

    Returns
    -------
    tau_w : float or ndarray of float, shape ``(...)``
    """
    discordant, n_labels = _discordant(pi, pi_prime)
    w = np.asarray(w, dtype=float)
    if w.ndim < 2 or w.shape[-2:] != (n_labels, n_labels):
        raise RankingInputError(
            f"w must have shape (..., {n_labels}, {n_labels}), got shape {w.shape}"
        )
    if not np.isfinite(w).all() or (w < 0).any() or (w > 1).any():
        raise RankingInputError("w must hold preference weights in [0, 1]")
    i, j = np.triu_indices(n_labels, k=1)
    d = 2.0 * (np.maximum(w[..., i, j], w[..., j, i]) - 0.5)
    return _tau((discordant * d).sum(axis=-1), n_labels)
