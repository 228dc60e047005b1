"""The normalised adaptive learners (service/rl/learner.py): the step against a direct computation,
scale invariance, exploration that stays, and the state's round trips."""

from __future__ import annotations

import math

import numpy as np
import pytest

from service.rl.learner import (
    DenseLearner,
    LearnerSettings,
    LearnerState,
    regression_step,
    sparse_regression_update,
)
from service.rl.policy import SoftmaxLinearPolicy

POLICY = SoftmaxLinearPolicy((3, 4), 3)
ALLOWED = np.array(
    [[1, 1, 0, 1, 1, 1, 1], [0, 1, 1, 1, 0, 0, 1], [1, 1, 1, 0, 1, 1, 0], [1, 1, 1, 1, 1, 1, 1]], dtype=bool
)


def stream(n: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    phi = rng.normal(size=(n, 3)) * np.array([1.0, 0.01, 300.0])
    phi[::5, 1] = 0.0  # some features absent: their weights are not touched
    actions = np.stack([rng.integers(0, 3, n), rng.integers(0, 4, n)], axis=1)
    rewards = rng.uniform(-1, 1, n)
    return phi, actions, rewards


class Direct:
    """The module's steps 1-4 written out weight by weight, in loops."""

    def __init__(self, n_features: int, n_outputs: int) -> None:
        self.s = [[0.0] * n_outputs for _ in range(n_features)]
        self.g = [[0.0] * n_outputs for _ in range(n_features)]
        self.n_sum = 0.0
        self.t = 0.0

    def touch(self, theta: np.ndarray, cells: list[tuple[int, int]], x: dict[int, float]) -> None:
        for f, o in cells:
            if abs(x[f]) > self.s[f][o]:
                if self.s[f][o] > 0:
                    theta[f, o] *= self.s[f][o] / abs(x[f])
                self.s[f][o] = abs(x[f])
        self.n_sum += sum((x[f] / self.s[f][o]) ** 2 for f, o in cells)
        self.t += 1

    def rate(self, f: int, o: int) -> float:
        if self.g[f][o] == 0:
            return 0.0
        return math.sqrt(self.t / self.n_sum) / (math.sqrt(self.g[f][o]) * self.s[f][o])


def direct_regression(phi, actions, rewards, eta: float, lam: float) -> np.ndarray:
    theta = np.zeros((3, 7))
    d_ = Direct(3, 7)
    for x_row, a, r in zip(phi, actions, rewards, strict=True):
        x = {f: float(v) for f, v in enumerate(x_row) if v != 0}
        cols = [int(a[0]), 3 + int(a[1])]
        cells = [(f, c) for f in x for c in cols]
        d_.touch(theta, cells, x)
        p = sum(theta[f, c] / lam * x[f] for f, c in cells)
        d = p - r
        for f, c in cells:
            d_.g[f][c] += (d * x[f]) ** 2
        k = sum(eta * d_.rate(f, c) * x[f] ** 2 for f, c in cells)
        for f, c in cells:
            theta[f, c] -= lam * (1 - math.exp(-k)) / k * d * eta * d_.rate(f, c) * x[f]
    return theta


def direct_policy_gradient(phi, actions, rewards, allowed, eta: float, beta: float, eps: float) -> np.ndarray:
    theta = np.zeros((3, 7))
    d_ = Direct(3, 7)
    b = 0.0
    floor = eps / 4
    for x_row, a, r, ok in zip(phi, actions, rewards, allowed, strict=True):
        x = {f: float(v) for f, v in enumerate(x_row) if v != 0}
        z = x_row @ theta
        dz = np.zeros(7)
        for lo, hi, a_i in ((0, 3, a[0]), (3, 7, a[1])):
            m = ok[lo:hi]
            e = np.where(m, np.exp(z[lo:hi] - z[lo:hi][m].max()), 0.0)
            pr = e / e.sum()
            k = m.sum()
            floored = (1 - k * floor) * pr[a_i] + floor
            c = (1 - k * floor) * pr[a_i] / floored  # d log pr'_a / d z = c (onehot - pr)
            dz[lo:hi] = np.where(m, c * ((np.arange(hi - lo) == a_i) - pr), 0.0)
        cells = [(f, o) for f in x for o in range(7)]
        grads = {(f, o): (r - b) * x[f] * dz[o] for f, o in cells}
        d_.touch(theta, cells, x)
        for cell in cells:
            d_.g[cell[0]][cell[1]] += grads[cell] ** 2
        for f, o in cells:
            theta[f, o] += eta * d_.rate(f, o) * grads[(f, o)]
        b += beta * (r - b)
    return theta


def run(settings: LearnerSettings, phi, actions, rewards, allowed=None):
    learner = DenseLearner(settings, POLICY)
    state = learner.new_state()
    theta = POLICY.zeros()
    for i in range(phi.shape[0]):
        mask = None if allowed is None else allowed[i : i + 1]
        theta = learner.update(theta, state, phi[i : i + 1], actions[i : i + 1], rewards[i : i + 1], mask)
    return theta, state


def test_regression_step_matches_the_direct_computation_over_several_heads():
    phi, actions, rewards = stream(40, 1)
    settings = LearnerSettings(kind="softmax_regression", learning_rate=0.7, temperature=4.0)
    theta, _ = run(settings, phi, actions, rewards)
    np.testing.assert_allclose(
        theta, direct_regression(phi, actions, rewards, 0.7, 4.0), rtol=1e-10, atol=1e-12
    )


def test_policy_gradient_step_matches_the_direct_computation_with_masks_and_floor():
    phi, actions, rewards = stream(40, 2)
    allowed = ALLOWED[np.arange(40) % 4]
    # actions must be allowed: move each to its head's first allowed one where it is not
    for i in range(40):
        for h, (lo, hi) in enumerate(((0, 3), (3, 7))):
            if not allowed[i, lo + actions[i, h]]:
                actions[i, h] = int(np.flatnonzero(allowed[i, lo:hi])[0])
    settings = LearnerSettings(kind="policy_gradient", learning_rate=0.3, epsilon=0.2, baseline_rate=0.05)
    theta, state = run(settings, phi, actions, rewards, allowed)
    expected = direct_policy_gradient(phi, actions, rewards, allowed, 0.3, 0.05, 0.2)
    np.testing.assert_allclose(theta, expected, rtol=1e-10, atol=1e-12)
    assert state.count == 40


def test_a_batch_is_its_examples_one_by_one():
    phi, actions, rewards = stream(12, 3)
    settings = LearnerSettings()
    one_by_one, state_a = run(settings, phi, actions, rewards)
    learner = DenseLearner(settings, POLICY)
    state_b = learner.new_state()
    batch = learner.update(POLICY.zeros(), state_b, phi, actions, rewards)
    np.testing.assert_array_equal(batch, one_by_one)
    assert state_a == state_b


@pytest.mark.parametrize("kind", ["softmax_regression", "policy_gradient"])
def test_rescaled_features_give_the_same_decisions(kind):
    """The same stream with every feature multiplied by its own factor (10^-3 .. 10^3), the same
    actions taken and rewards given: the same probabilities at every step, within rounding."""
    phi, actions, rewards = stream(200, 4)
    factors = np.array([1e-3, 1e3, 7.5])
    settings = LearnerSettings(kind=kind)
    learners = [DenseLearner(settings, POLICY) for _ in range(2)]
    states = [learner.new_state() for learner in learners]
    thetas = [POLICY.zeros(), POLICY.zeros()]
    for i in range(phi.shape[0]):
        rows = [phi[i : i + 1], phi[i : i + 1] * factors]
        prs = [POLICY.probabilities(t, r) for t, r in zip(thetas, rows, strict=True)]
        for a, b in zip(prs[0], prs[1], strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12)
        for j in range(2):
            thetas[j] = learners[j].update(
                thetas[j], states[j], rows[j], actions[i : i + 1], rewards[i : i + 1]
            )
    np.testing.assert_allclose(thetas[0], thetas[1] * factors[:, None], rtol=1e-9, atol=1e-12)


def test_rescaled_rewards_give_the_same_policy_gradient_decisions():
    phi, actions, rewards = stream(100, 5)
    settings = LearnerSettings(kind="policy_gradient")
    a, _ = run(settings, phi, actions, rewards)
    b, _ = run(settings, phi, actions, rewards * 1000.0)
    np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12)


def test_a_regression_step_never_overshoots_its_target():
    """The invariant form: a huge rate moves the prediction to the reward, not past it."""
    settings = LearnerSettings(kind="softmax_regression", learning_rate=1e6, temperature=1.0)
    learner = DenseLearner(settings, POLICY)
    state = learner.new_state()
    phi = np.array([[2.0, -3.0, 0.5]])
    theta = learner.update(POLICY.zeros(), state, phi, np.array([[1, 2]]), [0.8])
    prediction = float(phi[0] @ (theta[:, 1] + theta[:, 5]))
    assert 0.0 < prediction <= 0.8
    assert prediction == pytest.approx(0.8, rel=1e-9)


def test_the_floor_keeps_every_action_after_a_long_one_sided_stream():
    """Exploration cannot collapse: whatever the rewards, every action keeps epsilon / K_max."""
    settings = LearnerSettings(kind="policy_gradient", epsilon=0.05)
    learner = DenseLearner(settings, POLICY)
    state = learner.new_state()
    theta = POLICY.zeros()
    phi = np.ones((1, 3))
    for _ in range(500):
        theta = learner.update(theta, state, phi, np.array([[0, 0]]), [1.0])
    prs = POLICY.distributions(theta, phi, min_probability=learner.min_probability)
    assert prs[0][0, 0] > 0.8  # it learned to prefer the rewarded action...
    assert prs[0].min() >= 0.05 / 4 and prs[1].min() >= 0.05 / 4  # ...and keeps the others


def test_sparse_update_is_the_dense_one_on_one_column():
    """Rank-and-reward's hashed update equals the dense learner's on the same weights."""
    settings = LearnerSettings(kind="softmax_regression")
    rng = np.random.default_rng(6)
    theta_sparse = np.zeros(6)
    state_sparse = LearnerState.zeros(6)
    theta_dense = np.zeros(6)
    state_dense = LearnerState.zeros(6)
    for _ in range(30):
        idx = rng.choice(6, size=3, replace=False)
        values = rng.normal(size=3) * 100
        reward = float(rng.uniform())
        # the same features given as two halves of one index: they add up
        halves = np.concatenate([values, values]) / 2
        sparse_regression_update(
            settings, theta_sparse, state_sparse, np.concatenate([idx, idx]), halves, reward
        )
        order = np.argsort(idx)
        regression_step(
            state_dense,
            theta_dense,
            idx[order],
            values[order],
            reward,
            settings.learning_rate,
            settings.temperature,
        )
    np.testing.assert_allclose(theta_sparse, theta_dense, rtol=1e-12)
    assert state_sparse == state_dense


def test_state_round_trips_through_json_and_bytes():
    phi, actions, rewards = stream(20, 7)
    _, state = run(LearnerSettings(kind="policy_gradient"), phi, actions, rewards)
    n = state.size
    assert LearnerState.from_dict(state.to_dict(), n) == state
    assert LearnerState.from_bytes(state.to_bytes(), n) == state
    again = LearnerState.from_dict(state.to_dict(), n)
    assert np.array_equal(again.scale, state.scale) and np.array_equal(again.g2, state.g2)


@pytest.mark.parametrize(
    "change",
    [
        {"scale": [1.0]},
        {"g2": [-1.0] * 21},
        {"count": float("nan")},
        {"format": "other/9"},
        {"norm_sum": -1.0},
    ],
)
def test_a_bad_state_is_refused(change):
    state = LearnerState.zeros(21).to_dict()
    state.update(change)
    with pytest.raises(ValueError):
        LearnerState.from_dict(state, 21)


@pytest.mark.parametrize(
    "bad",
    [
        {"kind": "vw"},
        {"learning_rate": 0.0},
        {"learning_rate": float("inf")},
        {"temperature": -1.0},
        {"epsilon": 1.5},
        {"baseline_rate": 0.0},
    ],
)
def test_bad_settings_are_refused(bad):
    with pytest.raises(ValueError):
        LearnerSettings(**bad)


@pytest.mark.parametrize("kind", ["softmax_regression", "policy_gradient"])
def test_a_state_by_output_learns_the_same_numbers_as_one_in_c_order(kind: str) -> None:
    """`DenseLearner(by_output=True)` keeps the scales and accumulators an output's weights
    together (a large policy's live state, as stored): theta and every number of the state come out
    as the C-order learner's, bit for bit, only placed by output."""
    n_features, sizes = 7, (4, 3)
    policy = SoftmaxLinearPolicy(sizes, n_features)
    settings = LearnerSettings(kind=kind)
    in_c, by_output = DenseLearner(settings, policy), DenseLearner(settings, policy, by_output=True)
    rng = np.random.default_rng(11)
    theta_c = rng.normal(size=policy.theta_shape)
    theta_o = theta_c.copy()
    state_c, state_o = in_c.new_state(), by_output.new_state()

    def as_by_output(values: np.ndarray) -> np.ndarray:
        return values.reshape(policy.theta_shape).T.reshape(-1)

    for _ in range(12):
        batch = int(rng.integers(1, 4))
        phi = rng.normal(size=(batch, n_features)) * (rng.random((batch, n_features)) > 0.3)
        actions = np.stack([rng.integers(0, k, size=batch) for k in sizes], axis=1)
        rewards = rng.normal(size=batch).tolist()
        theta_c = in_c.update(theta_c, state_c, phi, actions, rewards, in_place=True)
        theta_o = by_output.update(theta_o, state_o, phi, actions, rewards, in_place=True)
        assert theta_o.tobytes() == theta_c.tobytes()
        assert as_by_output(state_c.scale).tobytes() == state_o.scale.tobytes()
        assert as_by_output(state_c.g2).tobytes() == state_o.g2.tobytes()
        assert (state_o.norm_sum, state_o.count, state_o.baseline) == (
            state_c.norm_sum, state_c.count, state_c.baseline
        )
    # Where each weight of theta (C order) sits in the state by output.
    place = np.argsort(as_by_output(np.arange(theta_c.size)))
    touched = in_c.touched(phi, actions)
    assert np.array_equal(by_output.state_index(touched), place[touched])
