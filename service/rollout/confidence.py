"""An anytime-valid confidence sequence for the mean of bounded terms: predictable plug-in
empirical Bernstein (PrPl-EB), Waudby-Smith & Ramdas (2023), "Estimating means of bounded random
variables by betting", JRSS B, Theorem 2. Pure Python: its state is six sums.

For terms ``X_1, X_2, ... in [0, 1]`` with conditional means ``mu_i = E[X_i | past]``:

    mu_hat_t     = (1/2 + sum_{i<=t} X_i) / (t + 1)
    sigma2_hat_t = (1/4 + sum_{i<=t} (X_i - mu_hat_i)^2) / (t + 1)
    lambda_t     = min(sqrt(2 log(2/alpha) / (sigma2_hat_{t-1} t log(1 + t))), 1/2)   (predictable)
    v_i          = 4 (X_i - mu_hat_{i-1})^2,    psi(l) = (-log(1 - l) - l) / 4
    C_t          = sum lambda_i X_i / sum lambda_i  +-  (log(2/alpha) + sum v_i psi(lambda_i)) / sum lambda_i

``P(exists t: mu~_t not in C_t) <= alpha`` with ``mu~_t = sum lambda_i mu_i / sum lambda_i``: the
bound holds at every t at once, however often it is looked at and whenever one stops. Each side is
a nonnegative supermartingale's Ville bound at alpha/2 (``exp(sum lambda_i (X_i - mu_i) - v_i
psi(lambda_i))``, Fan et al.'s inequality), which needs only bounded terms and a predictable
lambda, not equal means: with a learning policy, the conditional means move, and ``mu~_t`` is their
lambda-weighted average (the plain mean when they do not move).

Why not VW's ``cs`` (VowpalWabbit/estimators, vw's confidence_sequence): that is the betting
sequence of the same paper, tighter, but its bounds are roots of a product over every past term,
found numerically; this one is closed-form, its state is fixed-size sums that a database row keeps,
and its validity is one inequality that tests/rollout/test_confidence.py checks by simulation.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

LAMBDA_MAX = 0.5
"""``c`` of the paper: the largest bet, 1/2 (or 3/4) recommended; 1/2 keeps psi small."""


@dataclass
class ConfidenceSequence:
    """PrPl-EB over terms in [0, 1] at level ``alpha`` (two-sided)."""

    alpha: float
    t: int = 0
    sum_x: float = 0.0
    sum_sq: float = 0.0  # sum_i (X_i - mu_hat_i)^2
    sum_lambda: float = 0.0
    sum_lambda_x: float = 0.0
    sum_penalty: float = 0.0  # sum_i v_i psi(lambda_i)

    def __post_init__(self) -> None:
        if not 0.0 < self.alpha < 1.0:
            raise ValueError(f"alpha must be in (0, 1), got {self.alpha!r}")

    def add(self, x: float) -> None:
        if not 0.0 <= x <= 1.0:
            raise ValueError(f"a term must be in [0, 1], got {x!r}")
        mu_prev = (0.5 + self.sum_x) / (self.t + 1)
        var_prev = (0.25 + self.sum_sq) / (self.t + 1)
        t = self.t + 1
        log_term = math.log(2.0 / self.alpha)
        lam = min(math.sqrt(2.0 * log_term / (var_prev * t * math.log(1.0 + t))), LAMBDA_MAX)
        v = 4.0 * (x - mu_prev) ** 2
        self.sum_penalty += v * (-math.log1p(-lam) - lam) / 4.0
        self.sum_lambda += lam
        self.sum_lambda_x += lam * x
        self.t = t
        self.sum_x += x
        self.sum_sq += (x - (0.5 + self.sum_x) / (t + 1)) ** 2

    @property
    def mean(self) -> float | None:
        return None if self.t == 0 else self.sum_x / self.t

    def bounds(self) -> tuple[float, float]:
        """``C_t`` cut to [0, 1] (the terms' range); (0, 1) before any term."""
        if self.t == 0:
            return 0.0, 1.0
        center = self.sum_lambda_x / self.sum_lambda
        radius = (math.log(2.0 / self.alpha) + self.sum_penalty) / self.sum_lambda
        return max(0.0, center - radius), min(1.0, center + radius)

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> ConfidenceSequence:
        return cls(**data)
