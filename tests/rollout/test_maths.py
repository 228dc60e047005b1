"""Rollout's maths in process: the confidence sequence's anytime coverage, the importance weights
against a direct computation, off-policy learning against the champion's own, and an A/A test of
automatic promotion over 100 seeds."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from service.policies.domain import LivePolicy
from service.rl.learner import LearnerSettings
from service.rollout.confidence import ConfidenceSequence
from service.rollout.offpolicy import ChallengerModel, ControlVariates, LoggedDecision, weight_of
from service.rollout.scoring import Scale, Scoreboard
from tests.rollout.simulation import champion, run


def test_the_sequence_covers_the_mean_at_every_time_at_once() -> None:
    """Over 300 seeds of 1,000 Bernoulli(0.3) terms, the share of runs whose interval misses the mean
    at any time is at most alpha (here 0.1): the bound holds however often it is looked at."""
    alpha, seeds, n, p = 0.1, 300, 1000, 0.3
    missed = 0
    widths = []
    for seed in range(seeds):
        rng = np.random.default_rng(seed)
        cs = ConfidenceSequence(alpha)
        miss = False
        for x in (rng.random(n) < p).astype(float):
            cs.add(float(x))
            lower, upper = cs.bounds()
            miss = miss or not lower <= p <= upper
        missed += miss
        widths.append(upper - lower)
    assert missed <= alpha * seeds, missed
    assert 0.0 < float(np.mean(widths)) < 0.15  # and it is not vacuous: about +-0.06 after 1,000 terms


@pytest.mark.slow  # many sequences over many draws: about 2 s
def test_the_sequence_covers_a_moving_mean_as_its_weighted_average() -> None:
    """With conditional means that drift (a learning policy's value), the interval covers their
    lambda-weighted average at every time, in at least 1 - alpha of the runs."""
    alpha, seeds, n = 0.1, 200, 800
    missed = 0
    for seed in range(seeds):
        rng = np.random.default_rng(1000 + seed)
        cs = ConfidenceSequence(alpha)
        weighted = 0.0
        miss = False
        for t in range(n):
            p = 0.2 + 0.6 * t / n
            before = ConfidenceSequence(**cs.to_json())
            cs.add(float(rng.random() < p))
            weighted += (cs.sum_lambda - before.sum_lambda) * p
            lower, upper = cs.bounds()
            miss = miss or not lower <= weighted / cs.sum_lambda <= upper
        missed += miss
    assert missed <= alpha * seeds, missed


def test_terms_outside_zero_one_are_refused() -> None:
    cs = ConfidenceSequence(0.05)
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        cs.add(1.5)
    with pytest.raises(ValueError, match="alpha"):
        ConfidenceSequence(1.0)


def softmax_floor(z: np.ndarray, allowed: list[int], floor: float) -> np.ndarray:
    """A head's distribution written out: softmax over the allowed actions, then the floor."""
    pr = np.zeros_like(z)
    e = np.exp(z[allowed] - z[allowed].max())
    pr[allowed] = e / e.sum()
    k = len(allowed)
    out = np.zeros_like(z)
    out[allowed] = (1 - k * floor) * pr[allowed] + floor
    return out


def test_importance_weights_match_a_direct_computation() -> None:
    """w = pi(a | x) / mu: two heads, a mask on one, the challenger's floor, and a greedy decision
    (mu = 1), against the softmax and the product written out by hand."""
    rng = np.random.default_rng(7)
    live = champion(LearnerSettings(), features=3, actions=3, bias=False)
    live.heads.append({"name": "b", "actions": ["x", "y"]})
    live = type(live)(**{**live.__dict__, "theta": np.zeros((3, 5)), "heads": live.heads})
    theta = rng.normal(size=(3, 5))
    settings = LearnerSettings(epsilon=0.1)  # floor epsilon / K_max = 0.1 / 3
    model = ChallengerModel(live, settings, 0.02, theta, None)
    floor = max(0.02, 0.1 / 3)
    for mode, mu, allowed in (("sample", 0.25, None), ("greedy", 1.0, [[0, 2], [0, 1]])):
        state = rng.normal(size=3).tolist()
        decision = LoggedDecision("d", state, [2, 1], mu, mode, allowed, 1.0)
        z = np.asarray(state) @ theta
        masks = allowed or [[0, 1, 2], [0, 1]]
        pr_a = softmax_floor(z[:3], masks[0], floor)[2] * softmax_floor(z[3:], masks[1], floor)[1]
        assert weight_of(model, decision) == pytest.approx(pr_a / mu, rel=1e-12)


@pytest.mark.parametrize("kind", ["softmax_regression", "policy_gradient", "article"])
def test_a_challenger_with_the_champions_settings_ends_with_its_theta(kind: str) -> None:
    """Started from the champion's theta with the champion's learner, a challenger gives every
    sampled decision the weight 1 and makes the champion's own updates: after 300 rewards its theta
    is the champion's (to rounding), whichever learner."""
    settings = LearnerSettings(kind=kind)  # type: ignore[arg-type]
    live = champion(settings, theta=np.random.default_rng(3).normal(size=(3, 3)) * 0.1)
    model = ChallengerModel(live, settings, live.min_probability, live.theta, None)

    def reward(rng: np.random.Generator, state: list[float], a: list[int], step: int) -> float:
        return float(rng.random() < (0.8 if a[0] == (state[0] > 0) else 0.3))

    result, board = run(
        live, model, reward, steps=300, seed=5, scale=Scale(0, 1, 10), stop_at_promotion=False
    )
    assert result.weights == pytest.approx([1.0] * 300, abs=1e-9)
    np.testing.assert_allclose(model.theta, live.theta, rtol=1e-9, atol=1e-12)
    assert board.events == 300
    assert not board.eligible(Scale(0, 1, 10), "lower_vs_upper")


@pytest.mark.slow  # a long off-policy stream: about 2 s
def test_importance_weights_unbias_a_challenger_that_acts_otherwise() -> None:
    """A challenger's IPS estimate on a log whose champion acts otherwise: over 40 seeds its mean is
    the challenger's true value, within the spread of the means. The challenger is uniform and
    frozen (theta = 0, the article's rule at a learning rate of 1e-12), so its value is known."""
    scale = Scale(0, 1, 50)
    estimates = []
    for seed in range(40):
        theta = np.array([[2.0, 0.0, -2.0], [0.0, 1.0, 0.0], [0.5, 0.0, 0.0]])
        live = champion(LearnerSettings(kind="article"), theta=theta, learning_rate=1e-12)
        model = ChallengerModel(live, LearnerSettings(kind="article"), 0.0, np.zeros((3, 3)), None)

        def reward(rng: np.random.Generator, state: list[float], a: list[int], step: int) -> float:
            return float(rng.random() < (0.9 if a[0] == 1 else 0.2))

        _, board = run(live, model, reward, steps=300, seed=seed, scale=scale, stop_at_promotion=False)
        estimates.append(board.challenger_summary(scale)["estimate"])
    truth = (0.9 + 0.2 + 0.2) / 3
    spread = float(np.std(estimates)) / math.sqrt(len(estimates))
    assert abs(float(np.mean(estimates)) - truth) < 4 * spread + 1e-3


@pytest.mark.slow  # 30,000 decisions and updates in process: about 10 s
def test_aa_automatic_promotions_stay_under_the_error_rate() -> None:
    """A/A over 100 seeds: every action earns Bernoulli(0.5), so every policy is worth 0.5 and any
    promotion is false. A challenger identical to the champion (same learner, same theta) and one
    with other settings (a learning rate 4x, which acts otherwise) are watched; the rule
    lower_vs_upper at confidence 0.95 must allow a promotion in at most 5% of the seeds."""
    seeds, confidence = 100, 0.95
    scale = Scale(0, 1, 10)
    false_identical = false_other = 0
    for seed in range(seeds):
        for other in (False, True):
            live = champion(LearnerSettings())
            settings = LearnerSettings(learning_rate=2.0) if other else LearnerSettings()
            model = ChallengerModel(live, settings, 0.0, live.theta, None)
            result, _ = run(
                live, model, lambda rng, s, a, i: float(rng.random() < 0.5),
                steps=200 if other else 100, seed=seed, scale=scale, confidence=confidence,
            )  # fmt: skip
            if other:
                false_other += result.promoted_at is not None
            else:
                false_identical += result.promoted_at is not None
    assert false_identical == 0  # the same terms on both sides: its lower bound is never above
    assert false_other <= (1 - confidence) * seeds, false_other


def test_a_better_challenger_is_promoted() -> None:
    """The rule's power on a stream where the champion is stuck on a poor action (frozen, 0.3 on
    the best one) and the challenger learns: promoted within 2,000 events."""
    frozen = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, -0.15, 0.0]])  # bias row: 0.3 on the best
    live = champion(LearnerSettings(kind="article"), theta=frozen, learning_rate=1e-12)
    model = ChallengerModel(live, LearnerSettings(), 0.0, np.zeros((3, 3)), None)
    result, board = run(
        live,
        model,
        lambda rng, s, a, i: 1.0 if a[0] == 1 else -1.0,
        steps=2000,
        seed=0,
        scale=Scale(-1, 1, 10),
    )
    assert result.promoted_at is not None
    scale = Scale(-1, 1, 10)
    assert board.challenger_summary(scale)["lower"] > board.champion_summary(scale)["upper"]


def test_a_propensity_that_underflowed_is_clipped_not_divided_by() -> None:
    """A logged probability of 0 (a product of heads that underflowed) gives the weight inf, which
    the clip bounds: the term stays in [0, 1] and the challenger's update uses C."""
    live = champion(LearnerSettings(), bias=False)
    model = ChallengerModel(live, LearnerSettings(), 0.0, np.zeros((2, 3)), None)
    decision = LoggedDecision("d", [1.0, 0.0], [1], 0.0, "sample", None, 1.0)
    assert weight_of(model, decision) == math.inf
    scale = Scale(0, 1, 10)
    board = Scoreboard.new(0.95)
    board.add(scale, weight_of(model, decision), 1.0)
    assert board.challenger.sum_x == 1.0 and board.sum_w == 10.0


CONTROL_VARIATES = {
    "baseline": ControlVariates(baseline_kind="running_mean", baseline_rate=0.2, baseline_value=0.4),
    "natural reward model": ControlVariates(reward_model_kind="linear", reward_model_rate=0.3),
    "doubly robust reward model": ControlVariates(
        reward_model_kind="linear", reward_model_rate=0.5, reward_model_step="doubly_robust"
    ),
}


def with_control(live: LivePolicy, control: ControlVariates) -> LivePolicy:
    """The champion with the article rule's baseline or reward model."""
    return dataclasses.replace(
        live, **{f.name: getattr(control, f.name) for f in dataclasses.fields(control)}
    )


@pytest.mark.parametrize("case", list(CONTROL_VARIATES))
def test_a_challenger_with_the_champions_control_variate_ends_with_its_b_and_w(case: str) -> None:
    """The article rule with a baseline or a reward model: a challenger with the champion's settings,
    theta, b and W gives every decision the weight 1 and ends with the champion's theta, b and W."""
    control = CONTROL_VARIATES[case]
    live = with_control(
        champion(LearnerSettings(kind="article"), theta=np.random.default_rng(3).normal(size=(3, 3)) * 0.1),
        control,
    )
    model = ChallengerModel(live, live.learner, live.min_probability, live.theta, None, control)

    def reward(rng: np.random.Generator, state: list[float], a: list[int], step: int) -> float:
        return float(rng.random() < (0.8 if a[0] == (state[0] > 0) else 0.3))

    result, _ = run(live, model, reward, steps=300, seed=5, scale=Scale(0, 1, 10), stop_at_promotion=False)
    assert result.weights == pytest.approx([1.0] * 300, abs=1e-9)
    np.testing.assert_allclose(model.theta, live.theta, rtol=1e-9, atol=1e-12)
    assert model.baseline_value == pytest.approx(live.baseline_value, rel=1e-9, abs=1e-12)
    if control.reward_model_kind == "none":
        assert model.reward_model_weights is None and live.baseline_value != 0.4  # b moved
    else:
        assert model.reward_model_weights is not None and live.reward_model_weights is not None
        np.testing.assert_allclose(
            model.reward_model_weights, live.reward_model_weights, rtol=1e-9, atol=1e-12
        )


def test_the_weight_scales_the_actions_step_not_the_baseline_nor_the_model() -> None:
    """Off-policy, ``min(w, C)`` weighs what depends on the action taken: the article's
    ``w (r - b) grad pr_a`` (against a direct computation: the rule without a baseline, given the
    reward ``w (r - b)``) and the doubly robust step's correction (theta is affine in w); b's running
    mean, W's fit and the natural step take the reward unweighted."""
    theta = np.random.default_rng(1).normal(size=(3, 3)) * 0.3
    decision = LoggedDecision("d", [0.5, -1.0], [2], 0.3, "sample", None, 1.0)
    live = champion(LearnerSettings(kind="article"), theta=theta)

    def learned(control: ControlVariates, weight: float) -> ChallengerModel:
        model = ChallengerModel(live, live.learner, 0.0, theta, None, control)
        assert model.learn(decision, weight)
        return model

    b = CONTROL_VARIATES["baseline"]
    plain = dataclasses.replace(live, theta=theta.copy())
    plain.apply_rewards([decision.state], [decision.actions], [2.5 * (1.0 - 0.4)])
    model = learned(b, 2.5)
    np.testing.assert_allclose(model.theta, plain.theta, rtol=1e-12)
    assert model.baseline_value == pytest.approx(0.4 + 0.2 * (1.0 - 0.4), rel=1e-12)  # unweighted
    natural = [learned(CONTROL_VARIATES["natural reward model"], w) for w in (0.0, 0.5, 3.0)]
    for other in natural[1:]:
        np.testing.assert_array_equal(other.theta, natural[0].theta)
        np.testing.assert_array_equal(other.reward_model_weights, natural[0].reward_model_weights)
    robust = [learned(CONTROL_VARIATES["doubly robust reward model"], w) for w in (0.0, 1.0, 3.0)]
    np.testing.assert_allclose(
        robust[2].theta - robust[0].theta, 3.0 * (robust[1].theta - robust[0].theta), rtol=1e-9, atol=1e-15
    )
    assert not np.allclose(robust[1].theta, robust[0].theta)  # the correction moved it
    np.testing.assert_array_equal(robust[2].reward_model_weights, robust[0].reward_model_weights)
