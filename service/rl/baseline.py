"""Baselines: the running mean of online learning, and the per-update baselines of episodes.

The online baseline is the gradient-bandit rule (Sutton and Barto, section 2.8).

An update weighs each step by ``R_t - b`` instead of ``R_t``; after it, ``b <- b + beta (R_t - b)``
for each reward in order, so ``b`` is an exponential running mean of the rewards. For a batch of
rewards every step uses the ``b`` from before the batch. A baseline changes no expected gradient
(``E[grad log pr_a] = 0``) and cuts its variance, which for 0/1 rewards is most of it.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

import numpy as np
from numpy.typing import NDArray

BaselineKind = Literal["none", "running_mean"]
BASELINE_KINDS: tuple[BaselineKind, ...] = ("none", "running_mean")
UpdateBaseline = Literal["none", "mean", "normalize"]
UPDATE_BASELINES: tuple[UpdateBaseline, ...] = ("none", "mean", "normalize")
NORMALIZE_EPSILON = 1e-8
"""Added to the standard deviation by ``normalize``, so equal returns (std 0) weigh 0, not NaN."""


def advantages(rewards: Sequence[float], b: float) -> list[float]:
    """``R_t - b`` per step, with the baseline from before the batch."""
    return [r - b for r in rewards]


def running_mean(b: float, rewards: Sequence[float], rate: float) -> float:
    """``b <- b + rate (R - b)`` for each reward in order."""
    for r in rewards:
        b += rate * (r - b)
    return b


def update_baseline(
    weights: NDArray[np.float64], valid: NDArray[np.bool_], kind: UpdateBaseline
) -> NDArray[np.float64]:
    """The baseline of one update over the steps where ``valid``: ``none`` keeps the weights,
    ``mean`` subtracts their mean, ``normalize`` standardises them, ``(w - mean) / (std + 1e-8)``
    (the population std); steps outside ``valid`` weigh 0."""
    if kind not in UPDATE_BASELINES:
        raise ValueError(f"baseline must be one of {UPDATE_BASELINES}, got {kind!r}")
    if kind == "none" or not valid.any():
        return weights
    kept = weights[valid]
    centred = np.where(valid, weights - kept.mean(), 0.0)
    if kind == "normalize":
        centred = centred / (kept.std() + NORMALIZE_EPSILON)
    return centred
