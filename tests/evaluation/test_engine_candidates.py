"""The candidates: the logging policy reproduces the observed mean exactly, greedy candidates on a
uniform log, masks, exploration floors and multi-head joint probabilities, each checked against
weights computed here from the logits."""

from __future__ import annotations

import numpy as np
import pytest

from service.evaluation.engine import Candidate, EvaluationSettings, LogChunk, PolicyShape, evaluate
from tests.evaluation.synthetic import chunks_of, world

SHAPE = PolicyShape("identity", True, 2, 3, (4,))


def uniform_log(rng: np.random.Generator, n: int, sizes: tuple[int, ...] = (4,)) -> LogChunk:
    """Every head uniform over its actions: mu = prod 1 / k_i."""
    states = rng.normal(size=(n, 2))
    actions = np.stack([rng.integers(0, k, n) for k in sizes], axis=1)
    rewards = states[:, 0] * (actions[:, 0] == 1) + rng.normal(size=n)
    return LogChunk(states, actions, np.full(n, 1.0 / np.prod(sizes)), rewards, [None] * n)


def logits(theta: np.ndarray, states: np.ndarray) -> np.ndarray:
    return np.concatenate([states, np.ones((len(states), 1))], axis=1) @ theta


def softmax(z: np.ndarray, allowed: np.ndarray | None = None) -> np.ndarray:
    z = np.where(allowed, z, -np.inf) if allowed is not None else z
    e = np.exp(z - z.max(axis=1, keepdims=True))
    return e / e.sum(axis=1, keepdims=True)


def ips_of(pi_logged: np.ndarray, log: LogChunk) -> float:
    return float(np.mean(pi_logged / log.probability * log.rewards))


@pytest.mark.parametrize("heads", [(3,), (2, 3)])
@pytest.mark.parametrize("chunk", [1, 7, 500])
def test_the_logging_candidate_reproduces_the_observed_mean_exactly(
    heads: tuple[int, ...], chunk: int
) -> None:
    w = world(heads, seed=3)
    log = w.log(
        np.random.default_rng(0), 500, np.random.default_rng(1).normal(size=w.policy.theta_shape), 0.02
    )
    result = evaluate(w.shape, [Candidate("logging")], chunks_of(log, chunk), seed=5)
    got = result.candidates[0]
    assert got.estimates["ips"].estimate == result.observed_mean
    assert got.estimates["snips"].estimate == result.observed_mean
    assert got.estimates["dr"].estimate == result.observed_mean
    assert result.observed_mean == pytest.approx(float(np.mean(log.rewards)), rel=1e-12)
    assert (got.effective_sample_size, got.max_weight, got.unsupported_share) == (500.0, 1.0, 0.0)
    assert got.warnings == []
    # every replicate of all three is the same resampled mean, so the intervals agree too
    assert got.estimates["ips"].low == got.estimates["dr"].low == got.estimates["snips"].low


def test_a_greedy_candidate_on_a_uniform_log_weighs_k_on_its_argmax_and_0_elsewhere() -> None:
    rng = np.random.default_rng(4)
    log = uniform_log(rng, 400)
    theta = rng.normal(size=(3, 4))
    theta[:, 3] = theta[:, 2]  # actions 2 and 3 tie: greedy takes the first of equal maxima
    result = evaluate(SHAPE, [Candidate("theta", "greedy", theta)], chunks_of(log, 64))
    argmax = np.argmax(logits(theta, log.states), axis=1)
    assert not (argmax == 3).any()
    chosen = log.actions[:, 0] == argmax
    got = result.candidates[0]
    assert got.estimates["ips"].estimate == pytest.approx(np.mean(4.0 * chosen * log.rewards), rel=1e-12)
    assert got.estimates["snips"].estimate == pytest.approx(log.rewards[chosen].mean(), rel=1e-12)
    assert got.max_weight == 4.0
    assert got.effective_sample_size == pytest.approx(chosen.sum(), rel=1e-12)  # (4m)^2 / (16m)


def test_masks_renormalise_the_candidate_over_the_allowed_actions() -> None:
    rng = np.random.default_rng(6)
    n = 300
    states = rng.normal(size=(n, 2))
    masks: list[list[list[int]] | None] = []
    actions, mu = np.zeros((n, 1), np.int64), np.zeros(n)
    for t in range(n):
        allowed = sorted(rng.choice(4, size=int(rng.integers(1, 5)), replace=False).tolist())
        masks.append(None if len(allowed) == 4 and t % 2 else [allowed])
        actions[t, 0] = rng.choice(allowed)
        mu[t] = 1.0 / len(allowed)  # the logging policy: uniform over the allowed actions
    log = LogChunk(states, actions, mu, rng.normal(size=n), masks)
    theta = rng.normal(size=(3, 4))
    result = evaluate(SHAPE, [Candidate("theta", theta=theta), Candidate("uniform")], chunks_of(log, 50))

    allowed = np.array([[True] * 4 if m is None else [j in m[0] for j in range(4)] for m in masks])
    pi = softmax(logits(theta, states), allowed)
    assert (pi[~allowed] == 0).all()
    picked = pi[np.arange(n), actions[:, 0]]
    assert result.candidates[0].estimates["ips"].estimate == pytest.approx(ips_of(picked, log), rel=1e-12)
    # uniform over the allowed actions is exactly the logging policy here: every weight is 1
    uniform = result.candidates[1]
    assert uniform.max_weight == pytest.approx(1.0, rel=1e-15)
    assert uniform.estimates["ips"].estimate == pytest.approx(float(np.mean(log.rewards)), rel=1e-12)


@pytest.mark.parametrize("mode", ["sample", "greedy"])
def test_the_exploration_floor_mixes_each_head_with_uniform_over_its_allowed_actions(mode: str) -> None:
    rng = np.random.default_rng(7)
    log = uniform_log(rng, 300)
    masks = [None if t % 3 else [[0, 2, 3]] for t in range(300)]
    log = LogChunk(
        log.states, np.where(log.actions == 1, 0, log.actions), log.probability, log.rewards, masks
    )
    theta, m = rng.normal(size=(3, 4)), 0.05
    result = evaluate(SHAPE, [Candidate("theta", mode, theta, min_probability=m)], chunks_of(log, 128))  # type: ignore[arg-type]

    allowed = np.array([[True] * 4 if mask is None else [True, False, True, True] for mask in masks])
    pr = softmax(logits(theta, log.states), allowed)
    if mode == "greedy":
        pr = (np.arange(4) == np.argmax(pr, axis=1)[:, None]).astype(float)
    k = allowed.sum(axis=1, keepdims=True)
    floored = np.where(allowed, (1 - k * m) * pr + m, 0.0)  # pr' = (1 - K m) pr + m
    picked = floored[np.arange(300), log.actions[:, 0]]
    assert picked.min() >= m - 1e-15
    assert result.candidates[0].estimates["ips"].estimate == pytest.approx(ips_of(picked, log), rel=1e-12)


def test_several_heads_use_the_joint_probability_the_product_over_heads() -> None:
    rng = np.random.default_rng(8)
    sizes = (2, 3)
    log = uniform_log(rng, 400, sizes)
    theta = rng.normal(size=(3, 5))
    z = logits(theta, log.states)
    pi = (
        softmax(z[:, :2])[np.arange(400), log.actions[:, 0]]
        * softmax(z[:, 2:])[np.arange(400), log.actions[:, 1]]
    )
    shape = PolicyShape("identity", True, 2, 3, sizes)
    for max_joint in (64, 1):  # the joint reward model and the additive one: IPS does not depend on it
        settings = EvaluationSettings(max_joint_actions=max_joint)
        result = evaluate(shape, [Candidate("theta", theta=theta)], chunks_of(log, 99), settings=settings)
        assert result.candidates[0].estimates["ips"].estimate == pytest.approx(ips_of(pi, log), rel=1e-12)
        assert result.candidates[0].max_weight == pytest.approx(np.max(pi / log.probability), rel=1e-12)


def test_dr_with_the_additive_model_is_close_to_the_joint_one_on_an_additive_world() -> None:
    rng = np.random.default_rng(9)
    log = uniform_log(rng, 3000, (2, 3))
    log = LogChunk(log.states, log.actions, log.probability, log.actions[:, 0] - 0.5 * log.actions[:, 1]
                   + rng.normal(0, 0.1, 3000), log.allowed)  # fmt: skip
    theta = rng.normal(size=(3, 5))
    shape = PolicyShape("identity", True, 2, 3, (2, 3))
    joint, additive = (
        evaluate(shape, [Candidate("theta", theta=theta)], chunks_of(log, 1000), settings=settings)
        .candidates[0]
        .estimates["dr"]
        for settings in (EvaluationSettings(max_joint_actions=64), EvaluationSettings(max_joint_actions=1))
    )
    assert additive.estimate == pytest.approx(joint.estimate, abs=0.01)
    assert additive.high - additive.low == pytest.approx(joint.high - joint.low, rel=0.2)


def test_the_logging_candidate_is_exact_even_when_the_passes_chunk_the_log_differently() -> None:
    w = world((3,), seed=4)
    log = w.log(np.random.default_rng(2), 997, np.zeros(w.policy.theta_shape), 0.0)
    sizes = iter([13, 250])

    def factory():  # type: ignore[no-untyped-def]
        return chunks_of(log, next(sizes))()

    result = evaluate(w.shape, [Candidate("logging")], factory)
    assert {e.estimate for e in result.candidates[0].estimates.values()} == {result.observed_mean}
