"""The article's maths for tiny policies, in plain Python floats.

`service.rl` computes with numpy, which is right for anything of size; but a decision or
a reward of a Hello World policy (1 feature, 3 actions) is a handful of multiplications, and
there numpy's fixed cost per call (about 20 calls per batch of decisions, 25 per reward) was
most of the writer's time. `LivePolicy` uses these functions for policies of at most
`SMALL_PARAMETERS` parameters with the analytic derivative; they compute the same formulas in
the same order as `service.rl.policy.SoftmaxLinearPolicy` (tests/policies/test_small.py
compares them), so both paths agree to rounding.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

SMALL_PARAMETERS = 64
"""Largest theta (features x outputs) computed here rather than with numpy."""
SMALL_BATCH = 64
"""Most states of one batch of decisions computed here; numpy is faster beyond."""
PUCK_DIRECTION_EPSILON = 0.1  # as service.rl.features

Rows = list[list[float]]


def features(feature_map: str, bias: bool, state: Sequence[float]) -> list[float]:
    """phi(state): identity, or puck_direction [dx, dy] / (sqrt(dx^2 + dy^2) + 0.1); then a 1 if bias."""
    if feature_map == "puck_direction":
        dx, dy = state[2] - state[0], state[3] - state[1]
        mag = math.sqrt(dx * dx + dy * dy) + PUCK_DIRECTION_EPSILON
        phi = [dx / mag, dy / mag]
    else:
        phi = [float(x) for x in state]
    if bias:
        phi.append(1.0)
    return phi


def logits(theta: Rows, phi: list[float]) -> list[float]:
    """z = phi @ theta."""
    z = [0.0] * len(theta[0])
    for p, row in zip(phi, theta, strict=True):
        for j, t in enumerate(row):
            z[j] += p * t
    return z


def softmax_heads(z: list[float], head_sizes: Sequence[int]) -> list[list[float]]:
    """One stable softmax per head's slice of z."""
    prs, lo = [], 0
    for k in head_sizes:
        head = z[lo : lo + k]
        m = max(head)
        e = [math.exp(v - m) for v in head]
        total = e[0]
        for v in e[1:]:
            total += v
        prs.append([v / total for v in e])
        lo += k
    return prs


def inverse_cdf(pr: list[float], u: float) -> int:
    """The first action whose cumulative probability exceeds u (the last takes what is left)."""
    cdf = pr[0]
    count = int(cdf <= u)
    for p in pr[1:-1]:
        cdf += p
        count += cdf <= u
    return count


def argmax(pr: list[float]) -> int:
    return max(range(len(pr)), key=pr.__getitem__)  # the first of equal maxima, as numpy's


def joint(prs: list[list[float]], actions: Sequence[int]) -> float:
    """pr_a = prod_i pr_i[a_i]."""
    pr_a = prs[0][actions[0]]
    for pr, a in zip(prs[1:], actions[1:], strict=True):
        pr_a *= pr[a]
    return pr_a


def finite(values: list[float]) -> bool:
    return all(math.isfinite(v) for v in values)


def gradient_step(
    theta: Rows,
    phis: list[list[float]],
    actions: list[list[int]],
    rewards: list[float],
    head_sizes: Sequence[int],
    *,
    log_probability: bool,
) -> Rows:
    """mean_t(R_t * grad pr_{a_t}), grad pr_a = pr_a * phi^T (onehot(a) - pr) per head (without
    the pr_a factor for the log_probability objective)."""
    n_features, n_outputs = len(theta), len(theta[0])
    step = [[0.0] * n_outputs for _ in range(n_features)]
    for phi, a, reward in zip(phis, actions, rewards, strict=True):
        prs = softmax_heads(logits(theta, phi), head_sizes)
        dz: list[float] = []
        for pr, a_i in zip(prs, a, strict=True):
            dz.extend((1.0 if j == a_i else 0.0) - p for j, p in enumerate(pr))
        if not log_probability:
            pr_a = joint(prs, a)
            dz = [v * pr_a for v in dz]
        for p, row in zip(phi, step, strict=True):
            for j, v in enumerate(dz):
                row[j] += reward * (p * v)
    t = len(rewards)
    return [[v / t for v in row] for row in step]
