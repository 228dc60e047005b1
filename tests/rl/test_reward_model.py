"""The reward model's maths (service/rl/reward_model.py) against direct computations in the test:
NLMS written out, the steps from their definitions, gradients by central differences, the natural
step through the softmax's Fisher matrix, and the doubly robust step's expectation."""

from __future__ import annotations

import numpy as np
import pytest

from service.policies.domain import LivePolicy
from service.rl.policy import SoftmaxLinearPolicy
from service.rl.reward_model import expected_reward_gradient, fit, natural_step, predict

SIZES = (3, 4)  # two heads
POLICY = SoftmaxLinearPolicy(SIZES, 5)
H = 1e-6


def draw(seed: int, batch: int = 6) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    theta = rng.normal(size=POLICY.theta_shape)
    weights = rng.normal(size=POLICY.theta_shape)
    phi = rng.normal(size=(batch, POLICY.n_features))
    actions = np.stack([rng.integers(k, size=batch) for k in SIZES], axis=1)
    return theta, weights, phi, actions


def softmax(z: np.ndarray, ok: np.ndarray | None = None) -> np.ndarray:
    ok = np.ones_like(z, dtype=bool) if ok is None else ok
    e = np.where(ok, np.exp(z - z[ok].max()), 0.0)
    out: np.ndarray = e / e.sum()
    return out


def floored(theta: np.ndarray, phi: np.ndarray, ok: np.ndarray, floor: float) -> list[np.ndarray]:
    """pr'_i of one state: each head's softmax over its allowed actions, mixed with their uniform."""
    z, out, lo = phi @ theta, [], 0
    for k in SIZES:
        okh = ok[lo : lo + k]
        out.append(np.where(okh, (1 - okh.sum() * floor) * softmax(z[lo : lo + k], okh) + floor, 0.0))
        lo += k
    return out


def test_predict_is_the_sum_over_heads_of_each_chosen_columns_linear_prediction() -> None:
    _, weights, phi, actions = draw(0)
    want = [p @ weights[:, a[0]] + p @ weights[:, 3 + a[1]] for p, a in zip(phi, actions, strict=True)]
    np.testing.assert_allclose(predict(weights, phi, actions, POLICY.head_slices), want, rtol=1e-12)


def test_fit_is_nlms_reward_by_reward_in_order() -> None:
    _, weights, phi, actions = draw(1)
    phi[2] = 0.0  # teaches nothing: skipped
    rewards = [1.0, 0.0, 5.0, -2.0, 1.0, 0.5]
    want = weights.copy()
    for p, a, r in zip(phi, actions, rewards, strict=True):
        if not p.any():
            continue
        error = r - (p @ want[:, a[0]] + p @ want[:, 3 + a[1]])
        for column in (a[0], 3 + a[1]):
            want[:, column] += 0.3 * error * p / (2 * (p @ p))
    got = fit(weights, phi, actions, rewards, POLICY.head_slices, 0.3)
    np.testing.assert_allclose(got, want, rtol=1e-12)
    assert not np.shares_memory(got, weights)


def test_fit_moves_the_prediction_the_rate_of_the_way_whatever_the_features_scale() -> None:
    _, weights, phi, actions = draw(2, batch=1)
    for scale in (1e-3, 1.0, 1e4):
        before = predict(weights, scale * phi, actions, POLICY.head_slices)[0]
        after = predict(fit(weights, scale * phi, actions, [3.0], POLICY.head_slices, 0.25), scale * phi,
                        actions, POLICY.head_slices)[0]  # fmt: skip
        assert after - before == pytest.approx(0.25 * (3.0 - before), rel=1e-9)


@pytest.mark.parametrize("masked", [False, True])
def test_the_natural_step_is_the_advantage_and_solves_the_fisher_system(masked: bool) -> None:
    theta, weights, phi, _ = draw(3)
    allowed = np.ones((phi.shape[0], POLICY.n_outputs), dtype=bool)
    if masked:
        allowed[:, [1, 3, 6]] = False
    prs = POLICY.probabilities(theta, phi, allowed)
    q = phi @ weights
    dz = natural_step(q, prs, POLICY.head_slices, allowed)
    for t in range(phi.shape[0]):
        for pr, s in zip(prs, POLICY.head_slices, strict=True):
            p, qh, ok = pr[t], q[t, s], allowed[t, s]
            np.testing.assert_allclose(dz[t, s], np.where(ok, qh - p @ qh, 0.0), rtol=1e-12, atol=1e-15)
            # F dz = grad_z (p . q): the natural gradient of the model's expected reward
            fisher = np.diag(p) - np.outer(p, p)
            grad = np.zeros(len(p))
            for j in range(len(p)):
                if not ok[j]:
                    continue
                zp, zm = (phi[t] @ theta)[s].copy(), (phi[t] @ theta)[s].copy()
                zp[j] += H
                zm[j] -= H
                grad[j] = (softmax(zp, ok) @ qh - softmax(zm, ok) @ qh) / (2 * H)
            np.testing.assert_allclose(fisher @ dz[t, s], grad, atol=1e-8)


@pytest.mark.parametrize(("masked", "floor"), [(False, 0.0), (False, 0.05), (True, 0.1)])
def test_the_expected_reward_gradient_matches_central_differences(masked: bool, floor: float) -> None:
    theta, weights, phi, _ = draw(4)
    allowed = np.ones((phi.shape[0], POLICY.n_outputs), dtype=bool)
    if masked:
        allowed[:, [0, 5]] = False
    q = phi @ weights
    dz = expected_reward_gradient(
        q, POLICY.probabilities(theta, phi, allowed), POLICY.head_slices, allowed, floor
    )
    for t in range(phi.shape[0]):

        def expected(th: np.ndarray) -> float:
            prs = floored(th, phi[t], allowed[t], floor)  # noqa: B023 - used at once, in this loop
            return float(sum(p @ q[t, s] for p, s in zip(prs, POLICY.head_slices, strict=True)))  # noqa: B023

        grad = np.zeros_like(theta)
        for r in range(theta.shape[0]):
            for c in range(theta.shape[1]):
                plus, minus = theta.copy(), theta.copy()
                plus[r, c] += H
                minus[r, c] -= H
                grad[r, c] = (expected(plus) - expected(minus)) / (2 * H)
        np.testing.assert_allclose(np.outer(phi[t], dz[t]), grad, atol=1e-7)


def test_the_doubly_robust_step_is_unbiased_whatever_the_model() -> None:
    """Its expectation over the policy's actions (summed exactly, one head) is grad_z pr . r for the
    true expected rewards r, however wrong the model qhat is."""
    policy = SoftmaxLinearPolicy((5,), 3)
    rng = np.random.default_rng(5)
    theta, weights, phi = rng.normal(size=(3, 5)), rng.normal(size=(3, 5)), rng.normal(size=(1, 3))
    true = rng.uniform(size=5)
    pr = policy.probabilities(theta, phi)
    q = phi @ weights
    mean = np.zeros(5)
    for a in range(5):
        action = np.array([[a]])
        residual = true[a] - predict(weights, phi, action, policy.head_slices)[0]
        dz = expected_reward_gradient(q, pr, policy.head_slices)[0]
        dz += residual * policy.logit_gradient(theta, phi, action, "log_probability")[0]
        mean += pr[0][0, a] * dz
    p = pr[0][0]
    np.testing.assert_allclose(mean, p * (true - p @ true), rtol=1e-10, atol=1e-14)


def live(step: str, floor: float = 0.0) -> LivePolicy:
    rng = np.random.default_rng(6)
    heads = [{"name": f"h{i}", "actions": [str(j) for j in range(k)]} for i, k in enumerate(SIZES)]
    return LivePolicy(
        id="p", version=0, state_size=4, feature_map="identity", bias=True, n_features=5, heads=heads,
        learning_rate=0.2, objective="log_probability", derivative="analytic",
        theta=rng.normal(size=(5, 7)), min_probability=floor, reward_model_kind="linear",
        reward_model_rate=0.5, reward_model_step=step, reward_model_weights=rng.normal(size=(5, 7)),
    )  # fmt: skip


@pytest.mark.parametrize(
    ("step", "floor"), [("natural", 0.0), ("doubly_robust", 0.0), ("doubly_robust", 0.05)]
)
def test_a_live_policy_steps_from_the_model_before_the_batch_then_fits_it(step: str, floor: float) -> None:
    """theta += alpha * mean_t phi_t^T dz_t, dz by central differences of the step's objective in z
    (doubly robust: J + (R - qhat) log pr'_a; natural: the Fisher solve checked above), W by NLMS."""
    policy = live(step, floor)
    theta, weights = policy.theta.copy(), policy.reward_model_weights.copy()  # type: ignore[union-attr]
    rng = np.random.default_rng(8)
    states = rng.normal(size=(3, 4)).tolist()
    actions = [[0, 3], [2, 1], [0, 3]]
    rewards = [1.0, 0.0, 2.0]
    policy.apply_rewards(states, actions, rewards, [None, [[0, 2], [0, 1, 3]], None])
    allowed = np.ones((3, 7), dtype=bool)
    allowed[1, [1, 5]] = False
    step_sum = np.zeros_like(theta)
    for t, (state, a, r) in enumerate(zip(states, actions, rewards, strict=True)):
        phi = np.append(state, 1.0)
        q = phi @ weights
        if step == "natural":
            dz = np.concatenate([
                np.where(allowed[t, s], q[s] - p @ q[s], 0.0)
                for p, s in zip(floored(theta, phi, allowed[t], 0.0), POLICY.head_slices, strict=True)
            ])  # fmt: skip
        else:
            qhat = q[a[0]] + q[3 + a[1]]

            def objective(z: np.ndarray) -> float:
                th = np.zeros((5, 7))
                th[4] = z  # phi[4] = 1: z = phi @ th only through the bias row
                prs = floored(th, np.eye(5)[4], allowed[t], floor)  # noqa: B023
                value = sum(p @ q[s] for p, s in zip(prs, POLICY.head_slices, strict=True))  # noqa: B023
                return float(value + (r - qhat) * np.log(prs[0][a[0]] * prs[1][a[1]]))  # noqa: B023

            z, dz = phi @ theta, np.zeros(7)
            for j in range(7):
                zp, zm = z.copy(), z.copy()
                zp[j] += H
                zm[j] -= H
                dz[j] = (objective(zp) - objective(zm)) / (2 * H)
        step_sum += np.outer(phi, dz)
    np.testing.assert_allclose(policy.theta, theta + 0.2 * step_sum / 3, atol=1e-7)
    phis = np.hstack([np.asarray(states), np.ones((3, 1))])
    want = fit(weights, phis, np.asarray(actions), rewards, POLICY.head_slices, 0.5)
    np.testing.assert_allclose(policy.reward_model_weights, want, rtol=1e-12)  # type: ignore[arg-type]


def test_a_live_policy_without_weights_starts_the_model_at_zeros() -> None:
    policy = live("natural")
    policy.reward_model_weights = None
    theta = policy.theta.copy()
    policy.apply_rewards([[1.0, 0.0, 0.0, 0.0]], [[1, 2]], [1.0])
    np.testing.assert_array_equal(policy.theta, theta)  # every prediction was 0: no advantage
    want = np.zeros((5, 7))
    want[[0, 4], 1] = want[[0, 4], 5] = 0.5 * 1.0 / (2 * 2)  # NLMS from zeros, |phi|^2 = 2
    np.testing.assert_allclose(policy.reward_model_weights, want, rtol=1e-12)  # type: ignore[arg-type]
    assert not policy.plain_python(1)  # the plain twins do not know the model
