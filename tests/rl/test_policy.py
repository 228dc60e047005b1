"""Softmax-linear policy: probabilities, sampling, joint probability and gradients."""

from __future__ import annotations

import math

import numpy as np
import pytest

from service.rl.policy import SoftmaxLinearPolicy, stable_softmax

HEAD_LAYOUTS = [(3,), (3, 3), (2, 4, 3)]


def chi_square_p_value(observed: np.ndarray, expected: np.ndarray) -> float:
    """Upper tail of the chi-square distribution (closed forms for integer dof; no scipy needed)."""
    x = float(np.sum((observed - expected) ** 2 / expected))
    k = len(observed) - 1
    if k % 2 == 0:
        return math.exp(-x / 2) * sum((x / 2) ** i / math.factorial(i) for i in range(k // 2))
    tail, term = math.erfc(math.sqrt(x / 2)), math.sqrt(x)
    density = math.exp(-x / 2) / math.sqrt(2 * math.pi)
    for r in range(1, (k - 1) // 2 + 1):
        tail += 2 * density * term
        term *= x / (2 * r + 1)
    return tail


def random_case(
    head_sizes: tuple[int, ...], n_features: int, batch: int, seed: int
) -> tuple[SoftmaxLinearPolicy, np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    policy = SoftmaxLinearPolicy(head_sizes=head_sizes, n_features=n_features)
    theta = rng.normal(size=policy.theta_shape)
    phi = rng.normal(size=(batch, n_features))
    actions = np.stack([rng.integers(0, k, size=batch) for k in head_sizes], axis=-1)
    return policy, theta, phi, actions


@pytest.mark.parametrize("objective", ["probability", "log_probability"])
@pytest.mark.parametrize("head_sizes", HEAD_LAYOUTS)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_analytic_gradient_agrees_with_finite_difference_for_batches(
    objective: str, head_sizes: tuple[int, ...], seed: int
) -> None:
    policy, theta, phi, actions = random_case(head_sizes, n_features=3, batch=7, seed=seed)
    analytic = policy.gradient(theta, phi, actions, objective=objective)  # type: ignore[arg-type]
    numeric = policy.gradient(theta, phi, actions, objective=objective, derivative="finite_difference")  # type: ignore[arg-type]
    assert analytic.shape == (7, 3, policy.n_outputs)
    assert np.max(np.abs(analytic - numeric)) < 1e-6


@pytest.mark.parametrize("objective", ["probability", "log_probability"])
def test_single_state_gradient_is_the_batch_row(objective: str) -> None:
    policy, theta, phi, actions = random_case((3, 3), n_features=2, batch=5, seed=4)
    batch = policy.gradient(theta, phi, actions, objective=objective)  # type: ignore[arg-type]
    for b in range(5):
        one = policy.gradient(theta, phi[b], actions[b], objective=objective)  # type: ignore[arg-type]
        assert one.shape == (2, 6)
        np.testing.assert_allclose(one, batch[b], rtol=0, atol=1e-15)


def test_weighted_gradient_sum_equals_the_sum_of_per_state_gradients() -> None:
    policy, theta, phi, actions = random_case((3, 3), n_features=2, batch=9, seed=5)
    w = np.random.default_rng(0).normal(size=9)
    for objective in ("probability", "log_probability"):
        expected = np.einsum("t,tfo->fo", w, policy.gradient(theta, phi, actions, objective=objective))
        got = policy.weighted_gradient_sum(theta, phi, actions, w, objective=objective)
        np.testing.assert_allclose(got, expected, atol=1e-14)


def test_probability_gradient_is_pr_a_times_log_probability_gradient() -> None:
    policy, theta, phi, actions = random_case((2, 4, 3), n_features=3, batch=4, seed=6)
    g = policy.gradient(theta, phi, actions)
    g_log = policy.gradient(theta, phi, actions, objective="log_probability")
    pr_a = np.asarray(policy.pr_a(theta, phi, actions))
    np.testing.assert_allclose(g, pr_a[:, None, None] * g_log, atol=1e-15)


def test_softmax_rows_sum_to_one_and_stay_finite_at_extreme_logits() -> None:
    z = np.array([[1e4, -1e4, 0.0], [-1e4, -1e4, -1e4], [1e4, 1e4, 1e4 - 1.0], [0.0, 0.0, 0.0]])
    p = stable_softmax(z)
    assert np.all(np.isfinite(p))
    np.testing.assert_allclose(p.sum(axis=-1), 1.0, atol=1e-15)
    np.testing.assert_allclose(p[0], [1.0, 0.0, 0.0])
    np.testing.assert_allclose(p[1], [1 / 3, 1 / 3, 1 / 3])


def test_policy_probabilities_are_finite_for_huge_theta() -> None:
    policy = SoftmaxLinearPolicy(head_sizes=(3, 3), n_features=2)
    theta = np.array([[1e4, -1e4, 0.0, 5e3, 1e4, -1e4], [-1e4, 1e4, 1.0, 0.0, 0.0, 1e4]])
    phi = np.array([[1.0, 0.5], [-1.0, 1.0], [0.0, 0.0]])
    prs = policy.probabilities(theta, phi)
    for pr in prs:
        assert np.all(np.isfinite(pr))
        np.testing.assert_allclose(pr.sum(axis=-1), 1.0, atol=1e-15)
    g = policy.gradient(theta, phi, np.zeros((3, 2), dtype=np.int64), objective="log_probability")
    assert np.all(np.isfinite(g))


def test_probabilities_of_one_state_and_of_a_batch_have_the_documented_shapes() -> None:
    policy, theta, phi, _ = random_case((2, 4, 3), n_features=3, batch=5, seed=7)
    assert [p.shape for p in policy.probabilities(theta, phi)] == [(5, 2), (5, 4), (5, 3)]
    assert [p.shape for p in policy.probabilities(theta, phi[0])] == [(2,), (4,), (3,)]
    assert policy.sample(theta, phi, np.random.default_rng(0)).shape == (5, 3)
    assert policy.sample(theta, phi[0], np.random.default_rng(0)).shape == (3,)


def test_joint_probability_is_the_product_of_head_probabilities() -> None:
    policy, theta, phi, actions = random_case((2, 4, 3), n_features=3, batch=6, seed=8)
    prs = policy.probabilities(theta, phi)
    expected = np.prod([prs[i][np.arange(6), actions[:, i]] for i in range(3)], axis=0)
    np.testing.assert_allclose(policy.pr_a(theta, phi, actions), expected)
    assert isinstance(policy.pr_a(theta, phi[0], actions[0]), float)
    assert policy.pr_a(theta, phi[0], actions[0]) == pytest.approx(expected[0])


def test_sampling_frequencies_match_the_probabilities_chi_square() -> None:
    policy = SoftmaxLinearPolicy(head_sizes=(3, 4), n_features=2)
    theta = np.array([[0.3, -0.7, 1.1, 0.2, -0.4, 0.9, 0.0], [0.5, 0.1, -0.2, -1.0, 0.6, 0.3, 0.8]])
    phi_one = np.array([0.8, -0.6])
    n = 20_000
    samples = policy.sample(theta, np.tile(phi_one, (n, 1)), np.random.default_rng(12345))
    for head, pr in enumerate(policy.probabilities(theta, phi_one)):
        observed = np.bincount(samples[:, head], minlength=len(pr))
        assert chi_square_p_value(observed, n * pr) > 0.01, (head, observed, n * pr)


def test_chi_square_helper_matches_known_quantiles() -> None:
    # 95% quantiles of chi-square with 1..4 degrees of freedom
    for dof, q in [(1, 3.841459), (2, 5.991465), (3, 7.814728), (4, 9.487729)]:
        expected = np.full(dof + 1, 100.0)
        observed = expected.copy()
        observed[0] += math.sqrt(q * 100 / (1 + 1 / dof))
        observed[1:] -= (observed[0] - 100) / dof
        assert chi_square_p_value(observed, expected) == pytest.approx(0.05, abs=1e-5)


def test_a_batch_of_one_consumes_the_random_stream_like_one_state() -> None:
    policy, theta, phi, _ = random_case((3, 3), n_features=2, batch=1, seed=9)
    a, b = np.random.default_rng(3), np.random.default_rng(3)
    for _ in range(50):
        np.testing.assert_array_equal(policy.sample(theta, phi, a)[0], policy.sample(theta, phi[0], b))
    assert a.random() == b.random()


def test_inverse_cdf_uses_one_uniform_per_head_in_head_order() -> None:
    policy = SoftmaxLinearPolicy(head_sizes=(3, 3), n_features=1)
    theta = np.zeros((1, 6))  # uniform: boundaries at 1/3 and 2/3
    rng = np.random.default_rng(0)
    u = np.random.default_rng(0).random(2)
    expected = np.minimum((u * 3).astype(int), 2)
    np.testing.assert_array_equal(policy.sample(theta, np.ones(1), rng), expected)


def test_greedy_takes_the_most_probable_action_and_draws_nothing() -> None:
    policy = SoftmaxLinearPolicy(head_sizes=(3, 2), n_features=1)
    theta = np.array([[0.1, 2.0, -1.0, -3.0, 0.5]])
    rng = np.random.default_rng(0)
    state = rng.bit_generator.state
    np.testing.assert_array_equal(policy.sample(theta, np.ones(1), rng, greedy=True), [1, 1])
    assert rng.bit_generator.state == state


def test_wrong_shapes_and_options_are_refused() -> None:
    policy = SoftmaxLinearPolicy(head_sizes=(3,), n_features=2)
    with pytest.raises(ValueError, match="theta"):
        policy.probabilities(np.zeros((3, 3)), np.zeros(2))
    with pytest.raises(ValueError, match="phi"):
        policy.probabilities(np.zeros((2, 3)), np.zeros(3))
    with pytest.raises(ValueError, match="out of range"):
        policy.pr_a(np.zeros((2, 3)), np.zeros(2), np.array([3]))
    with pytest.raises(ValueError, match="objective"):
        policy.gradient(np.zeros((2, 3)), np.zeros(2), np.array([0]), objective="nope")  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        SoftmaxLinearPolicy(head_sizes=(), n_features=2)
