"""``distributions``, ``joint_probability`` and ``mask_from_indices``: the public pieces offline
evaluation scores candidates with, against ``decide`` and ``pr_a`` (one copy of the maths)."""

from __future__ import annotations

import numpy as np
import pytest

from service.rl.policy import SoftmaxLinearPolicy, joint_probability, mask_from_indices

POLICY = SoftmaxLinearPolicy((3, 4), 2)
THETA = np.random.default_rng(5).normal(size=(2, 7))
PHI = np.random.default_rng(6).normal(size=(40, 2))
MASKS = [None if b % 3 == 0 else [[b % 3], [0, 3] if b % 2 else [1, 2, 3]] for b in range(40)]


@pytest.mark.parametrize("masked", [False, True])
@pytest.mark.parametrize("floor", [0.0, 0.05])
def test_distributions_are_the_ones_decide_samples_from(masked: bool, floor: float) -> None:
    allowed = mask_from_indices(POLICY.head_sizes, MASKS) if masked else None
    prs, actions, pr_a = POLICY.decide(
        THETA, PHI, np.random.default_rng(0), np.zeros(40, bool), allowed, floor
    )
    got = POLICY.distributions(THETA, PHI, allowed, floor)
    for g, want in zip(got, prs, strict=True):
        np.testing.assert_array_equal(g, want)
    np.testing.assert_array_equal(joint_probability(got, actions), pr_a)
    np.testing.assert_array_equal(
        joint_probability(got, actions), POLICY.pr_a(THETA, PHI, actions, allowed, floor)
    )


@pytest.mark.parametrize("masked", [False, True])
@pytest.mark.parametrize("floor", [0.0, 0.05])
def test_greedy_distribution_is_epsilon_greedy_around_the_greedy_decision(masked: bool, floor: float) -> None:
    allowed = mask_from_indices(POLICY.head_sizes, MASKS) if masked else None
    _, actions, _ = POLICY.decide(THETA, PHI, np.random.default_rng(0), np.ones(40, bool), allowed, floor)
    got = POLICY.distributions(THETA, PHI, allowed, floor, greedy=True)
    for i, (pr, k) in enumerate(zip(got, POLICY.head_sizes, strict=True)):
        ok = np.ones((40, k), bool) if allowed is None else allowed[:, POLICY.head_slices[i]]
        onehot = np.arange(k)[None, :] == actions[:, i : i + 1]
        n_ok = ok.sum(axis=1, keepdims=True)
        np.testing.assert_allclose(pr, np.where(ok, (1 - n_ok * floor) * onehot + floor, 0.0), rtol=1e-15)


def test_greedy_takes_the_first_of_equal_maxima() -> None:
    policy = SoftmaxLinearPolicy((3,), 1)
    pr = policy.distributions(np.zeros((1, 3)), np.ones((2, 1)), greedy=True)[0]
    np.testing.assert_array_equal(pr, [[1.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    allowed = np.array([[False, True, True], [True, True, True]])
    pr = policy.distributions(np.zeros((1, 3)), np.ones((2, 1)), allowed, greedy=True)[0]
    np.testing.assert_array_equal(pr, [[0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])


def test_mask_from_indices_sets_exactly_the_listed_actions() -> None:
    allowed = mask_from_indices((3, 4), MASKS)
    assert allowed is not None
    for b, mask in enumerate(MASKS):
        want = np.ones(7, bool)
        if mask is not None:
            want[:] = False
            want[mask[0]] = True
            want[[3 + j for j in mask[1]]] = True
        np.testing.assert_array_equal(allowed[b], want)
    assert mask_from_indices((3, 4), [None, None]) is None


@pytest.mark.parametrize("mask", [[[0]], [[0], [4]], [[-1], [0]], [[0], [1], [2]]])
def test_mask_from_indices_refuses_masks_that_do_not_fit_the_heads(mask: list[list[int]]) -> None:
    with pytest.raises(ValueError, match="mask"):
        mask_from_indices((3, 4), [None, mask])
