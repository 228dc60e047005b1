"""LivePolicy: its plain and numpy paths give the same decisions and updates; bad input changes nothing."""

from __future__ import annotations

import copy
from typing import Any

import numpy as np
import pytest

from service.errors import InvalidInput
from service.policies.domain import LivePolicy
from service.rl.features import n_features_for
from service.rl.learner import DenseLearner, LearnerSettings

CASES = [
    ("identity", False, 1, (3,)),  # Hello World
    ("identity", True, 3, (2, 4)),
    ("puck_direction", False, 4, (3, 3)),  # Puck World
    ("puck_direction", True, 4, (3, 3)),
]
N_STATES = 8  # the most the plain path takes


def live_policy(
    feature_map: str, bias: bool, state_size: int, sizes: tuple[int, ...], objective: str
) -> LivePolicy:
    rng = np.random.default_rng(7)
    n_features = n_features_for(feature_map, state_size, bias=bias)  # type: ignore[arg-type]
    heads = [{"name": f"h{i}", "actions": [str(j) for j in range(k)]} for i, k in enumerate(sizes)]
    return LivePolicy(
        id="p", version=0, state_size=state_size, feature_map=feature_map, bias=bias,  # type: ignore[arg-type]
        n_features=n_features, heads=heads, learning_rate=0.3, objective=objective,  # type: ignore[arg-type]
        derivative="analytic", theta=rng.uniform(-2, 2, size=(n_features, sum(sizes))),
    )  # fmt: skip


def numpy_only(policy: LivePolicy) -> LivePolicy:
    twin = copy.deepcopy(policy)
    twin.plain_python = lambda n_states, masks=None: False  # type: ignore[method-assign]
    return twin


@pytest.mark.parametrize("objective", ["probability", "log_probability"])
@pytest.mark.parametrize(("feature_map", "bias", "state_size", "sizes"), CASES)
def test_plain_and_numpy_paths_give_the_same_decisions_and_update(
    feature_map: str, bias: bool, state_size: int, sizes: tuple[int, ...], objective: str
) -> None:
    plain = live_policy(feature_map, bias, state_size, sizes, objective)
    assert plain.plain_python(N_STATES) and not plain.plain_python(N_STATES + 1)
    numpy_twin = numpy_only(plain)
    states = np.random.default_rng(3).uniform(-300, 300, size=(N_STATES, state_size)).tolist()
    greedy = [i % 3 == 0 for i in range(N_STATES)]
    ok, prs, actions, joint = plain.decide(states, greedy, np.random.default_rng(1))
    ok_np, prs_np, actions_np, joint_np = numpy_twin.decide(states, greedy, np.random.default_rng(1))
    assert ok == ok_np == [True] * N_STATES and actions == actions_np
    for row in range(N_STATES):
        for pr, pr_np in zip(prs[row], prs_np[row], strict=True):
            np.testing.assert_allclose(pr, pr_np, rtol=1e-12)
    np.testing.assert_allclose(joint, joint_np, rtol=1e-12)

    rewards = [1.0, -0.5, 2.0]
    plain.apply_rewards(states[:3], actions[:3], rewards)
    numpy_twin.apply_rewards(states[:3], actions[:3], rewards)
    np.testing.assert_allclose(plain.theta, numpy_twin.theta, rtol=1e-12, atol=1e-15)
    assert plain.rows == plain.theta.tolist() and numpy_twin.rows == numpy_twin.theta.tolist()


def test_an_update_that_diverges_is_refused_and_theta_kept_on_both_paths() -> None:
    policy = live_policy("identity", False, 1, (3,), "probability")
    for path in (policy, numpy_only(policy)):
        path.learning_rate = 1e308
        before: Any = path.theta.copy()
        _, _, actions, _ = path.decide([[1.0]], [False], np.random.default_rng(0))
        with pytest.raises(InvalidInput, match="non-finite"):
            path.apply_rewards([[1.0]], actions, [1e6])
        np.testing.assert_array_equal(path.theta, before)


def test_a_state_whose_logits_overflow_is_not_ok_on_both_paths() -> None:
    policy = live_policy("identity", False, 1, (3,), "probability")
    policy.theta = np.array([[10.0, 0.0, 0.0]])  # 10 * 1e308 overflows
    for path in (policy, numpy_only(policy)):
        ok, prs, _, _ = path.decide([[1e308], [1.0]], [False, False], np.random.default_rng(0))
        assert ok == [False, True] and len(prs) == 1


def test_a_reward_for_a_state_with_non_finite_features_is_refused_on_both_paths() -> None:
    # d = target - puck overflows to inf, and inf / inf is NaN
    policy = live_policy("puck_direction", False, 4, (3, 3), "probability")
    for path in (policy, numpy_only(policy)):
        with pytest.raises(InvalidInput, match="not finite"):
            path.apply_rewards([[-1e308, 0.0, 1e308, 0.0]], [[0, 0]], [1.0])


@pytest.mark.parametrize("kind", ["softmax_regression", "policy_gradient"])
def test_a_normalised_update_in_place_is_the_copying_one_and_a_refused_one_changes_nothing(kind: str) -> None:
    """The writer's normalised update changes theta and the learner's state in place, touching only
    what the examples touch (domain.LivePolicy._learner_update): bit for bit what the learner's
    copying update gives, and a refused update puts back every number it had changed."""
    policy = live_policy("identity", True, 3, (2, 4), "probability")
    policy.learner = LearnerSettings(kind=kind)  # type: ignore[arg-type]
    states = [[0.5, 0.0, -1.5], [2.0, 1.0, 0.0], [0.0, 0.0, 0.25]]  # zeros: weights left untouched
    actions, rewards = [[1, 3], [0, 0], [1, 2]], [1.0, -0.5, 2.0]
    learner = DenseLearner(policy.learner, policy.math)
    expected_state = learner.new_state()
    theta = policy.theta
    for n in (1, 3):  # one example (the writer's usual reward), then a batch of them
        phi = policy.features(np.asarray(states[:n]))
        expected = learner.update(theta, expected_state, phi, np.asarray(actions[:n]), rewards[:n])
        policy.apply_rewards(states[:n], actions[:n], rewards[:n])
        assert policy.theta is theta  # in place
        assert np.array_equal(policy.theta, expected) and policy.learner_state == expected_state
    before_theta, before_state = policy.theta.copy(), copy.deepcopy(policy.learner_state)
    with pytest.raises(InvalidInput, match="non-finite"):
        policy.apply_rewards(states[:2], actions[:2], [1.0, 1e308])  # the second example overflows
    assert np.array_equal(policy.theta, before_theta) and policy.learner_state == before_state


def test_a_refused_first_normalised_update_leaves_no_learner_state() -> None:
    policy = live_policy("identity", True, 3, (2, 4), "probability")
    policy.learner = LearnerSettings()
    before = policy.theta.copy()
    with pytest.raises(InvalidInput, match="non-finite"):
        policy.apply_rewards([[1.0, 2.0, 3.0]], [[0, 1]], [1e308])
    assert policy.learner_state is None and np.array_equal(policy.theta, before)
