"""The reward baseline of online learning: the gradient-bandit rule (Sutton and Barto, section 2.8).

An update weighs each step by ``R_t - b`` instead of ``R_t``; after it, ``b <- b + beta (R_t - b)``
for each reward in order, so ``b`` is an exponential running mean of the rewards. For a batch of
rewards every step uses the ``b`` from before the batch. A baseline changes no expected gradient
(``E[grad log pr_a] = 0``) and cuts its variance, which for 0/1 rewards is most of it.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

BaselineKind = Literal["none", "running_mean"]
BASELINE_KINDS: tuple[BaselineKind, ...] = ("none", "running_mean")


def advantages(rewards: Sequence[float], b: float) -> list[float]:
    """``R_t - b`` per step, with the baseline from before the batch."""
    return [r - b for r in rewards]


def running_mean(b: float, rewards: Sequence[float], rate: float) -> float:
    """``b <- b + rate (R - b)`` for each reward in order."""
    for r in rewards:
        b += rate * (r - b)
    return b
