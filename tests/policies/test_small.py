"""The plain-Python maths of tiny policies agrees with service.rl's numpy, to rounding."""

from __future__ import annotations

import copy
from typing import Any

import numpy as np
import pytest

from service.errors import InvalidInput
from service.policies.domain import LivePolicy
from service.rl.features import make_feature_map, n_features_for
from service.rl.policy import SoftmaxLinearPolicy

CASES = [
    ("identity", False, 1, (3,)),  # Hello World
    ("identity", True, 3, (2, 4)),
    ("puck_direction", False, 4, (3, 3)),  # Puck World
    ("puck_direction", True, 4, (3, 3)),
]


def _policy(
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


def _states(state_size: int, n: int) -> list[list[float]]:
    return np.random.default_rng(3).uniform(-300, 300, size=(n, state_size)).tolist()


@pytest.mark.parametrize("objective", ["probability", "log_probability"])
@pytest.mark.parametrize(("feature_map", "bias", "state_size", "sizes"), CASES)
def test_decisions_and_updates_agree_with_numpy(
    feature_map: str, bias: bool, state_size: int, sizes: tuple[int, ...], objective: str
) -> None:
    policy = _policy(feature_map, bias, state_size, sizes, objective)
    assert policy.plain_python
    states = _states(state_size, 12)
    greedy = [i % 3 == 0 for i in range(12)]
    ok, prs, actions, joint = policy.decide(states, greedy, np.random.default_rng(1))
    math_ = SoftmaxLinearPolicy(sizes, policy.n_features)
    phi = make_feature_map(feature_map, bias=bias)(np.asarray(states))  # type: ignore[arg-type]
    expected = math_.probabilities(policy.theta, phi)
    u = np.random.default_rng(1).random((12, len(sizes)))
    for row in range(12):
        assert ok[row]
        for head, pr in enumerate(prs[row]):
            np.testing.assert_allclose(pr, expected[head][row], rtol=1e-12)
            cdf_action = int(np.sum(np.cumsum(expected[head][row])[:-1] <= u[row, head]))
            want = int(np.argmax(expected[head][row])) if greedy[row] else cdf_action
            assert actions[row][head] == want
        assert joint[row] == pytest.approx(np.prod([prs[row][h][a] for h, a in enumerate(actions[row])]))

    rewards = [1.0, -0.5, 2.0][: len(states[:3])]
    numpy_twin = copy.deepcopy(policy)
    policy.apply_rewards(states[:3], actions[:3], rewards)
    want_theta = numpy_twin.reward_update(
        np.asarray(states[:3]), np.asarray(actions[:3]), np.asarray(rewards)
    )
    np.testing.assert_allclose(policy.theta, want_theta, rtol=1e-12, atol=1e-15)
    assert policy.rows == policy.theta.tolist()


def test_an_update_that_diverges_is_refused_and_theta_kept() -> None:
    policy = _policy("identity", False, 1, (3,), "probability")
    policy.learning_rate = 1e308
    before: Any = policy.theta.copy()
    _, _, actions, _ = policy.decide([[1.0]], [False], np.random.default_rng(0))
    with pytest.raises(InvalidInput, match="non-finite"):
        policy.apply_rewards([[1.0]], actions, [1e6])
    np.testing.assert_array_equal(policy.theta, before)


def test_a_state_whose_logits_overflow_is_not_ok() -> None:
    policy = _policy("identity", False, 1, (3,), "probability")
    policy.theta = np.array([[10.0, 0.0, 0.0]])  # 10 * 1e308 overflows
    ok, prs, _, _ = policy.decide([[1e308], [1.0]], [False, False], np.random.default_rng(0))
    assert ok == [False, True] and len(prs) == 1
