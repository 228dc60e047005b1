"""The estimators against the textbook formulas, computed here by hand on a small hand-made log:
the candidate's softmax written out with math.exp, the cross-fitted ridge model solved per fold
and action, and the bootstrap replicates from the same Poisson counts."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from service.evaluation.engine import (
    Candidate,
    EvaluationSettings,
    LogChunk,
    PolicyShape,
    evaluate,
)
from service.evaluation.estimators import poisson_counts
from tests.evaluation.synthetic import chunks_of

STATES = np.array([[0.5], [-1.0], [2.0], [0.0], [1.5], [-0.5], [1.0], [-2.0]])
REWARDS = np.array([1.0, 0.0, 2.0, -1.0, 0.5, 3.0, 1.5, -0.5])
SETTINGS = EvaluationSettings(replicates=64, folds=3, ridge=1.0)
SEED = 11

# One head of 3 actions, and two heads of 2 (joint model, and additive with max_joint_actions=1).
LOGS = {
    "one head": (
        (3,),
        np.array([[0], [2], [1], [1], [0], [2], [1], [0]]),
        np.array([0.5, 0.2, 0.3, 0.25, 0.6, 0.1, 0.4, 0.35]),
        np.array([[0.3, -0.2, 0.5], [0.1, 0.0, -0.4]]),
    ),
    "two heads": (
        (2, 2),
        np.array([[0, 1], [1, 1], [1, 0], [0, 0], [0, 1], [1, 0], [1, 1], [0, 0]]),
        np.array([0.2, 0.3, 0.15, 0.4, 0.25, 0.1, 0.3, 0.2]),
        np.array([[0.3, -0.2, 0.5, 0.1], [0.1, 0.0, -0.4, 0.2]]),
    ),
}


def softmax(z: list[float]) -> list[float]:
    e = [math.exp(v - max(z)) for v in z]
    return [v / sum(e) for v in e]


def head_probabilities(theta: np.ndarray, x: float, sizes: tuple[int, ...]) -> list[list[float]]:
    """pi_i(. | x) per head: the softmax of z = [x, 1] @ theta over each head's columns."""
    z = [x * theta[0, j] + theta[1, j] for j in range(theta.shape[1])]
    out, lo = [], 0
    for k in sizes:
        out.append(softmax(z[lo : lo + k]))
        lo += k
    return out


def ridge_models(folds: int, groups: list[int], n_groups: int) -> tuple[list[float], list[list[np.ndarray]]]:
    """Per fold f: rbar over the other folds, and per group the ridge coefficients fitted on the
    other folds' rows of that group, on features [x, 1] and targets r - rbar."""
    rbar, betas = [], []
    for f in range(folds):
        others = [t for t in range(len(REWARDS)) if t % folds != f]
        mean = float(np.mean(REWARDS[others]))
        rbar.append(mean)
        per_group = []
        for g in range(n_groups):
            rows = [t for t in others if groups[t] == g]
            x = np.array([[STATES[t, 0], 1.0] for t in rows]).reshape(-1, 2)
            y = np.array([REWARDS[t] - mean for t in rows])
            per_group.append(np.linalg.solve(x.T @ x + SETTINGS.ridge * np.eye(2), x.T @ y))
        betas.append(per_group)
    return rbar, betas


def textbook(name: str, additive: bool) -> dict[str, np.ndarray]:
    """Per decision: w, and the DR term sum_a pi(a|x) q(x,a) + w (r - q(x, a_t))."""
    sizes, actions, mu, theta = LOGS[name]
    joint_actions = list(itertools.product(*(range(k) for k in sizes)))
    if additive:
        sets = [([int(a[i]) for a in actions], k) for i, k in enumerate(sizes)]
    else:
        sets = [([joint_actions.index(tuple(int(v) for v in a)) for a in actions], len(joint_actions))]
    models = [ridge_models(SETTINGS.folds, groups, n) for groups, n in sets]
    w, dr_terms = [], []
    for t, x in enumerate(STATES[:, 0]):
        f = t % SETTINGS.folds
        prs = head_probabilities(theta, x, sizes)

        def q(a: tuple[int, ...], f: int = f, x: float = x) -> float:
            total = 0.0
            for i, (rbar, betas) in enumerate(models):
                group = a[i] if additive else joint_actions.index(a)
                total += rbar[f] + float(np.dot([x, 1.0], betas[f][group]))
            return total - (len(models) - 1) * models[0][0][f]

        def pi(a: tuple[int, ...], prs: list[list[float]] = prs) -> float:
            return math.prod(prs[i][a_i] for i, a_i in enumerate(a))

        logged = tuple(int(v) for v in actions[t])
        w_t = pi(logged) / mu[t]
        direct = sum(pi(a) * q(a) for a in joint_actions)
        w.append(w_t)
        dr_terms.append(direct + w_t * (REWARDS[t] - q(logged)))
    return {"w": np.array(w), "dr": np.array(dr_terms)}


@pytest.mark.parametrize(
    ("name", "additive"), [("one head", False), ("two heads", False), ("two heads", True)]
)
def test_ips_snips_dr_ess_and_intervals_are_the_textbook_formulas(name: str, additive: bool) -> None:
    sizes, actions, mu, theta = LOGS[name]
    shape = PolicyShape("identity", True, 1, 2, sizes)
    log = LogChunk(STATES, actions, mu, REWARDS, [None] * len(REWARDS))
    settings = EvaluationSettings(
        replicates=SETTINGS.replicates, folds=SETTINGS.folds, ridge=SETTINGS.ridge,
        max_joint_actions=1 if additive else 64,
    )  # fmt: skip
    result = evaluate(
        shape, [Candidate("theta", theta=theta)], chunks_of(log, 3), seed=SEED, settings=settings
    )
    got = result.candidates[0]
    hand = textbook(name, additive)
    w, r, n = hand["w"], REWARDS, len(REWARDS)

    ips, snips, dr = np.sum(w * r) / n, np.sum(w * r) / np.sum(w), np.mean(hand["dr"])
    assert got.estimates["ips"].estimate == pytest.approx(ips, rel=1e-12)
    assert got.estimates["snips"].estimate == pytest.approx(snips, rel=1e-12)
    assert got.estimates["dr"].estimate == pytest.approx(dr, rel=1e-10)
    assert got.effective_sample_size == pytest.approx(np.sum(w) ** 2 / np.sum(w**2), rel=1e-12)
    assert got.max_weight == pytest.approx(np.max(w), rel=1e-12)
    assert got.unsupported_share == 0.0
    assert result.observed_mean == pytest.approx(np.mean(r), rel=1e-12)

    # Replicate b weighs decision t by its Poisson count c_tb; the interval is the 2.5/97.5 percentiles.
    c = poisson_counts(SEED, 0, n, SETTINGS.replicates).astype(float)  # (n, B)
    replicates = {
        "ips": (c.T @ (w * r)) / c.sum(axis=0),
        "snips": (c.T @ (w * r)) / (c.T @ w),
        "dr": (c.T @ hand["dr"]) / c.sum(axis=0),
    }
    for key, reps in replicates.items():
        low, high = np.percentile(reps[np.isfinite(reps)], [2.5, 97.5])
        assert got.estimates[key].low == pytest.approx(low, rel=1e-10)
        assert got.estimates[key].high == pytest.approx(high, rel=1e-10)
        assert got.estimates[key].low <= got.estimates[key].high


def test_poisson_counts_have_mean_and_variance_one_and_depend_only_on_the_seed_and_row() -> None:
    c = poisson_counts(3, 0, 20_000, 100).astype(float)
    assert c.mean() == pytest.approx(1.0, abs=0.005)
    assert c.var() == pytest.approx(1.0, abs=0.01)
    frequencies = np.bincount(c.astype(int).ravel(), minlength=5)[:5] / c.size
    expected = [math.exp(-1) / math.factorial(k) for k in range(5)]
    np.testing.assert_allclose(frequencies, expected, atol=0.003)
    np.testing.assert_array_equal(poisson_counts(3, 137, 5, 100), c[137:142].astype(np.uint8))
    np.testing.assert_array_equal(poisson_counts(3, 0, 1, 7), poisson_counts(3, 0, 1, 100)[:, :7])
    assert not np.array_equal(poisson_counts(4, 0, 50, 100), c[:50])
