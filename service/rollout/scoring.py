"""A challenger's score and its champion's, over the same decisions, as rewards arrive.

Every rewarded decision ``t`` of the log (state ``x_t``, logged actions ``a_t``, propensity ``mu_t``:
the probability they were taken with, 1 for a greedy decision; reward ``r_t``) gives:

* the challenger the importance-weighted term ``w_t (r_t - low)`` with ``w_t = min(pi_t / mu_t, C)``,
  ``pi_t`` the challenger's probability of ``a_t`` before it learns from ``t`` (progressive
  validation), ``C`` the clip (``PGS_ROLLOUT_WEIGHT_CLIP``);
* the champion the term ``r_t - low``: it made the decision, so its weight is 1.

Both are scaled into [0, 1] (``[low, high]`` is the policy's reward range; a reward outside it is
cut into it and counted) and fed to a confidence sequence each (service/rollout/confidence.py).
Only sampled decisions are scored: a greedy decision tells how the champion's greedy policy did,
not its sampling one, whose value is what a promotion compares (greedy ones still teach the
challengers, with ``mu = 1``).

The clip's side: ``E[min(w, C) (r - low)] <= E[w (r - low)] = V(pi) - low`` because ``r - low >= 0``,
so clipping can only lower the challenger's estimate and its bounds: a promotion allowed by a
clipped lower bound is allowed by the unclipped one too, and the error rate stays what the rule
says. What clipping buys is a term range of ``C (high - low)`` instead of ``(high - low) / mu_min``,
which with the empirical-Bernstein sequence's variance adaptation keeps the interval narrow.

Levels: each sequence is two-sided at ``alpha = 1 - confidence``, so each of its sides errs with
probability at most ``alpha / 2``, and the rule "challenger's lower bound above the champion's upper
bound" errs (promotes a challenger that is not better) with probability at most ``alpha``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from service.rollout.confidence import ConfidenceSequence


@dataclass(frozen=True)
class Scale:
    """The reward range ``[low, high]`` the bounds assume, and the weight clip ``C``."""

    low: float
    high: float
    clip: float

    def __post_init__(self) -> None:
        if not self.high > self.low:
            raise ValueError(f"the reward range's high ({self.high}) must be above its low ({self.low})")
        if not self.clip >= 1.0:
            raise ValueError(f"the weight clip must be at least 1, got {self.clip}")

    def cut(self, reward: float) -> float:
        return min(max(reward, self.low), self.high)

    def challenger_term(self, weight: float, reward: float) -> float:
        return min(weight, self.clip) * (self.cut(reward) - self.low) / (self.clip * (self.high - self.low))

    def champion_term(self, reward: float) -> float:
        return (self.cut(reward) - self.low) / (self.high - self.low)

    def challenger_value(self, x: float) -> float:
        """A challenger term's mean in reward units, cut to the range (no policy earns above it)."""
        return min(self.low + self.clip * (self.high - self.low) * x, self.high)

    def champion_value(self, x: float) -> float:
        return self.low + (self.high - self.low) * x


@dataclass
class Scoreboard:
    """The two confidence sequences and the challenger's effective sample size."""

    challenger: ConfidenceSequence
    champion: ConfidenceSequence
    sum_w: float = 0.0
    sum_w2: float = 0.0
    out_of_range: int = 0

    @classmethod
    def new(cls, confidence: float) -> Scoreboard:
        alpha = 1.0 - confidence
        return cls(ConfidenceSequence(alpha), ConfidenceSequence(alpha))

    @property
    def events(self) -> int:
        return self.challenger.t

    def add(self, scale: Scale, weight: float, reward: float) -> None:
        """One sampled, rewarded decision: the challenger's weight on it and its reward."""
        clipped = min(weight, scale.clip)
        self.challenger.add(scale.challenger_term(weight, reward))
        self.champion.add(scale.champion_term(reward))
        self.sum_w += clipped
        self.sum_w2 += clipped * clipped
        self.out_of_range += not scale.low <= reward <= scale.high

    def challenger_summary(self, scale: Scale) -> dict[str, Any]:
        lower, upper = self.challenger.bounds()
        mean = self.challenger.mean
        return {
            "estimate": None if mean is None else scale.challenger_value(mean),
            "lower": scale.challenger_value(lower),
            "upper": scale.challenger_value(upper),
            "effective_sample_size": self.sum_w**2 / self.sum_w2 if self.sum_w2 > 0 else 0.0,
            "events": self.events,
        }

    def champion_summary(self, scale: Scale) -> dict[str, Any]:
        lower, upper = self.champion.bounds()
        mean = self.champion.mean
        return {
            "estimate": None if mean is None else scale.champion_value(mean),
            "lower": scale.champion_value(lower),
            "upper": scale.champion_value(upper),
            "effective_sample_size": float(self.events),
            "events": self.events,
        }

    def eligible(self, scale: Scale, rule: str) -> bool:
        """Whether the challenger may be promoted: its lower bound above the champion's upper
        bound (``lower_vs_upper``) or above its lower bound (``lower_vs_lower``, Personalizer's)."""
        if self.events == 0:
            return False
        lower = self.challenger_summary(scale)["lower"]
        champion = self.champion_summary(scale)
        return bool(lower > (champion["upper"] if rule == "lower_vs_upper" else champion["lower"]))

    def to_json(self) -> dict[str, Any]:
        return {
            "challenger": self.challenger.to_json(),
            "champion": self.champion.to_json(),
            "sum_w": self.sum_w,
            "sum_w2": self.sum_w2,
            "out_of_range": self.out_of_range,
        }

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> Scoreboard:
        return cls(
            ConfidenceSequence.from_json(data["challenger"]),
            ConfidenceSequence.from_json(data["champion"]),
            data["sum_w"],
            data["sum_w2"],
            data["out_of_range"],
        )
