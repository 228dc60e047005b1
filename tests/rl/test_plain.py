"""The plain-Python path of tiny policies computes the numpy formulas: features, probabilities,
samples from the same stream, pr_a, both gradients and the update."""

from __future__ import annotations

import numpy as np
import pytest

from service.rl.features import FEATURE_MAPS, FeatureMapName, make_feature_map, make_plain_feature_map
from service.rl.policy import (
    SoftmaxLinearPolicy,
    plain_argmax,
    plain_inverse_cdf,
    plain_logits,
    plain_pr_a,
    plain_probabilities,
    plain_weighted_gradient_sum,
)
from service.rl.reinforce import DivergenceError, apply_update, plain_apply_update

HEAD_LAYOUTS = [(3,), (3, 3), (2, 4), (1, 5, 2)]
BATCH = 40


def case(
    head_sizes: tuple[int, ...], n_features: int = 3, seed: int = 0
) -> tuple[SoftmaxLinearPolicy, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    policy = SoftmaxLinearPolicy(head_sizes=head_sizes, n_features=n_features)
    return policy, rng.uniform(-3, 3, size=policy.theta_shape), rng.normal(size=(BATCH, n_features))


def plain_forward(policy: SoftmaxLinearPolicy, theta: np.ndarray, phi: np.ndarray) -> list[list[list[float]]]:
    rows = theta.tolist()
    return [plain_probabilities(plain_logits(rows, p), policy.head_sizes) for p in phi.tolist()]


@pytest.mark.parametrize("bias", [False, True])
@pytest.mark.parametrize("name", FEATURE_MAPS)
def test_plain_feature_maps_give_the_numpy_maps_bits(name: FeatureMapName, bias: bool) -> None:
    states = np.random.default_rng(1).uniform(-300, 300, size=(BATCH, 4))
    states[0, 2:] = states[0, :2]  # on the target: PUCK_DIRECTION_EPSILON keeps it finite
    plain = [make_plain_feature_map(name, bias=bias)(s) for s in states.tolist()]
    assert np.array_equal(np.array(plain), make_feature_map(name, bias=bias)(states))


def test_plain_puck_direction_refuses_a_state_of_the_wrong_length() -> None:
    with pytest.raises(ValueError, match="puck_direction needs states"):
        make_plain_feature_map("puck_direction")([1.0, 2.0, 3.0])


@pytest.mark.parametrize("head_sizes", HEAD_LAYOUTS)
def test_plain_probabilities_and_pr_a_agree_with_numpy(head_sizes: tuple[int, ...]) -> None:
    policy, theta, phi = case(head_sizes)
    numpy_prs = policy.probabilities(theta, phi)
    actions = policy.sample(theta, phi, np.random.default_rng(2))
    numpy_pr_a = policy.pr_a(theta, phi, actions)
    for row, prs in enumerate(plain_forward(policy, theta, phi)):
        for head, pr in enumerate(prs):
            np.testing.assert_allclose(pr, numpy_prs[head][row], rtol=1e-13)
        assert plain_pr_a(prs, actions[row].tolist()) == pytest.approx(numpy_pr_a[row], rel=1e-13)


@pytest.mark.parametrize("head_sizes", HEAD_LAYOUTS)
def test_plain_samples_from_the_same_stream_are_the_numpy_samples(head_sizes: tuple[int, ...]) -> None:
    policy, theta, phi = case(head_sizes)
    want = policy.sample(theta, phi, np.random.default_rng(3))
    random = np.random.default_rng(3).random  # one draw per head per state, in order, as sample
    plain = [[plain_inverse_cdf(pr, random()) for pr in prs] for prs in plain_forward(policy, theta, phi)]
    assert plain == want.tolist()
    greedy = [[plain_argmax(pr) for pr in prs] for prs in plain_forward(policy, theta, phi)]
    assert greedy == policy.sample(theta, phi, np.random.default_rng(3), greedy=True).tolist()


def test_plain_argmax_takes_the_first_of_equal_maxima_as_numpy() -> None:
    assert plain_argmax([0.25, 0.375, 0.375]) == int(np.argmax([0.25, 0.375, 0.375])) == 1


@pytest.mark.parametrize("head_sizes", HEAD_LAYOUTS)
def test_decide_draws_for_greedy_states_too_and_gives_pr_a_of_the_chosen_actions(
    head_sizes: tuple[int, ...],
) -> None:
    policy, theta, phi = case(head_sizes)
    greedy = np.arange(BATCH) % 3 == 0
    prs, actions, pr_a = policy.decide(theta, phi, np.random.default_rng(4), greedy)
    sampled = policy.sample(theta, phi, np.random.default_rng(4))
    argmax = policy.sample(theta, phi, np.random.default_rng(4), greedy=True)
    np.testing.assert_array_equal(actions, np.where(greedy[:, None], argmax, sampled))
    np.testing.assert_array_equal(pr_a, policy.pr_a(theta, phi, actions))
    for mine, want in zip(prs, policy.probabilities(theta, phi), strict=True):
        np.testing.assert_array_equal(mine, want)


@pytest.mark.parametrize("objective", ["probability", "log_probability"])
@pytest.mark.parametrize("head_sizes", HEAD_LAYOUTS)
def test_plain_gradient_sum_and_update_agree_with_numpy(head_sizes: tuple[int, ...], objective: str) -> None:
    policy, theta, phi = case(head_sizes)
    actions = policy.sample(theta, phi, np.random.default_rng(5))
    rewards = np.random.default_rng(6).normal(size=BATCH)
    plain_sum = plain_weighted_gradient_sum(
        theta.tolist(),
        phi.tolist(),
        actions.tolist(),
        rewards.tolist(),
        head_sizes,
        objective,  # type: ignore[arg-type]
    )
    want_sum = policy.weighted_gradient_sum(theta, phi, actions, rewards, objective=objective)  # type: ignore[arg-type]
    np.testing.assert_allclose(plain_sum, want_sum, rtol=1e-11, atol=1e-14)
    plain_theta = plain_apply_update(theta.tolist(), plain_sum, BATCH, 0.3)
    grads = policy.gradient(theta, phi, actions, objective=objective)  # type: ignore[arg-type]
    np.testing.assert_allclose(plain_theta, apply_update(theta, grads, rewards, 0.3), rtol=1e-12, atol=1e-14)


def test_plain_update_refuses_a_non_finite_theta_as_numpy_and_keeps_an_empty_one() -> None:
    theta, step = [[1.0, 2.0]], [[1e308, 0.0]]
    with pytest.raises(DivergenceError):
        plain_apply_update(theta, step, 1, 1e10)
    with pytest.raises(DivergenceError):
        apply_update(np.array(theta), np.array([step]), np.ones(1), 1e10)
    assert plain_apply_update(theta, step, 0, 1e10) == theta
