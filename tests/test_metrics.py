import numpy as np
import pytest
from scipy.stats import kendalltau

from mentalsim.errors import RankingInputError
from mentalsim.metrics import (
    discordant_pairs,
    kendall_tau,
    order_to_ranks,
    preference_weights,
    ranks_to_order,
    weighted_kendall_tau,
)


def _weights_from_upper(n_labels, upper):
    """w with w[i, j] = upper[(i, j)] for i < j and w[j, i] = 1 - w[i, j]."""
    w = np.zeros((n_labels, n_labels))
    for (i, j), value in upper.items():
        w[i, j], w[j, i] = value, 1.0 - value
    return w


def test_discordant_pairs_counts_pairs_in_inverse_order():
    assert discordant_pairs([1, 2, 3, 4], [1, 2, 3, 4]) == 0
    assert discordant_pairs([1, 2, 3, 4], [2, 1, 4, 3]) == 2
    assert discordant_pairs([1, 2, 3, 4], [4, 3, 2, 1]) == 6


def test_kendall_tau_hand_computed():
    assert kendall_tau([1, 2, 3, 4], [1, 2, 3, 4]) == 1.0
    assert kendall_tau([1, 2, 3, 4], [4, 3, 2, 1]) == -1.0
    assert kendall_tau([1, 2, 3, 4], [2, 1, 3, 4]) == pytest.approx(2 / 3)
    assert kendall_tau([1, 2, 3], [3, 1, 2]) == pytest.approx(-1 / 3)


def test_kendall_tau_agrees_with_scipy_on_random_rankings():
    rng = np.random.default_rng(0)
    for _ in range(20):
        pi, pi_prime = rng.permutation(7) + 1, rng.permutation(7) + 1
        assert kendall_tau(pi, pi_prime) == pytest.approx(kendalltau(pi, pi_prime).statistic)


def test_metrics_work_row_wise_on_stacks_of_rankings():
    pi = np.array([[1, 2, 3], [1, 2, 3]])
    pi_prime = np.array([[1, 2, 3], [3, 2, 1]])
    np.testing.assert_array_equal(discordant_pairs(pi, pi_prime), [0, 3])
    np.testing.assert_allclose(kendall_tau(pi, pi_prime), [1.0, -1.0])
    np.testing.assert_allclose(weighted_kendall_tau(pi, pi_prime, np.full((3, 3), 0.75)), [1, 0])


def test_ranks_and_sequences_convert_both_ways():
    ranks = np.array([3, 1, 4, 2])
    order = ranks_to_order(ranks)
    np.testing.assert_array_equal(order, [1, 3, 0, 2])
    np.testing.assert_array_equal(order_to_ranks(order), ranks)


def test_preference_weights_are_fractions_of_sequences_with_label_i_before_j():
    sequences = [[0, 1, 2], [0, 2, 1], [1, 0, 2], [0, 1, 2]]
    w = preference_weights(sequences, 3)
    expected = np.array([[0, 3 / 4, 4 / 4], [1 / 4, 0, 3 / 4], [0 / 4, 1 / 4, 0]])
    np.testing.assert_allclose(w, expected)
    np.testing.assert_allclose(w + w.T, 1 - np.eye(3))


def test_preference_weights_weight_each_sequence_by_its_sample_weight():
    w = preference_weights([[0, 1], [1, 0]], 2, sample_weight=[3, 1])
    np.testing.assert_allclose(w, [[0, 0.75], [0.25, 0]])


def test_weighted_tau_equals_tau_when_weights_are_certain():
    rng = np.random.default_rng(1)
    n = 6
    for _ in range(20):
        w = _weights_from_upper(
            n, {(i, j): float(rng.integers(2)) for i in range(n) for j in range(i + 1, n)}
        )
        pi, pi_prime = rng.permutation(n) + 1, rng.permutation(n) + 1
        assert weighted_kendall_tau(pi, pi_prime, w) == pytest.approx(kendall_tau(pi, pi_prime))


def test_weighted_tau_is_one_when_every_weight_is_one_half():
    rng = np.random.default_rng(2)
    for _ in range(10):
        pi, pi_prime = rng.permutation(5) + 1, rng.permutation(5) + 1
        assert weighted_kendall_tau(pi, pi_prime, np.full((5, 5), 0.5)) == 1.0


def test_weighted_tau_moves_linearly_from_one_to_tau_as_weights_grow_from_half_to_one():
    # Fig. 10: tau_w = 1 - (1 - tau) (2 p - 1) when every preference has weight p.
    pi, pi_prime = [1, 2, 3, 4], [2, 1, 4, 3]
    tau = kendall_tau(pi, pi_prime)
    for p in (0.5, 0.6, 0.75, 0.9, 1.0):
        w = _weights_from_upper(4, {(i, j): p for i in range(4) for j in range(i + 1, 4)})
        assert weighted_kendall_tau(pi, pi_prime, w) == pytest.approx(1 - (1 - tau) * (2 * p - 1))


def test_weighted_tau_reproduces_the_paper_values_of_section_6_2_5():
    # Four labels; the first-ranked sequence 0 -> 1 -> 2 -> 3 and weights chosen so that three
    # sequences with tau = 0.333 get the paper's tau_w = 0.387, 0.562 and 0.556.
    w = _weights_from_upper(
        4,
        {(0, 1): 0.98, (0, 2): 0.866, (0, 3): 0.9, (1, 2): 0.8, (1, 3): 0.857, (2, 3): 0.939},
    )
    first_ranked = order_to_ranks([0, 1, 2, 3])
    for sequence, tau_w in (([1, 0, 3, 2], 0.387), ([0, 2, 3, 1], 0.562), ([2, 0, 1, 3], 0.556)):
        ranks = order_to_ranks(sequence)
        assert round(kendall_tau(first_ranked, ranks), 3) == 0.333
        assert round(weighted_kendall_tau(first_ranked, ranks, w), 3) == tau_w


@pytest.mark.parametrize(
    ("pi", "pi_prime", "message"),
    [
        ([1, 2, 2], [1, 2, 3], "permutation of 1..3"),
        ([0, 1, 2], [1, 2, 3], "permutation of 1..3"),
        ([1, 2.5, 3], [1, 2, 3], "whole numbers"),
        ([1, np.nan, 3], [1, 2, 3], "NaN"),
        ([1, 2, 3], [1, 2], "ranks 3 labels but pi_prime ranks 2"),
        ([1], [1], "n_labels >= 2"),
        (["a", "b"], [1, 2], "rectangular array of numbers"),
    ],
)
def test_invalid_rankings_are_rejected_with_a_clear_message(pi, pi_prime, message):
    with pytest.raises(RankingInputError, match=message):
        kendall_tau(pi, pi_prime)


@pytest.mark.parametrize(
    ("sequences", "n_labels", "message"),
    [
        ([[0, 1, 1]], 3, "permutation of 0..2"),
        ([[1, 2, 3]], 3, "permutation of 0..2"),
        ([[0, 1, 2]], 4, r"shape \(m, 4\)"),
        ([[0, 1], [0, 1, 2]], 3, "rectangular"),
        ([[0]], 1, "n_labels must be an integer >= 2"),
    ],
)
def test_preference_weights_reject_invalid_sequences(sequences, n_labels, message):
    with pytest.raises(RankingInputError, match=message):
        preference_weights(sequences, n_labels)


@pytest.mark.parametrize(
    ("w", "message"),
    [(np.full((2, 2), 0.5), r"shape \(\.\.\., 3, 3\)"), (np.full((3, 3), 1.5), r"in \[0, 1\]")],
)
def test_weighted_tau_rejects_invalid_weights(w, message):
    with pytest.raises(RankingInputError, match=message):
        weighted_kendall_tau([1, 2, 3], [3, 2, 1], w)
