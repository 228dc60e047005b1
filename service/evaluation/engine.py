"""Offline evaluation of candidate policies on logged decisions: the engine's public interface.

The surface (queue task, routes, CLI) imports only this module. ``evaluate`` reads the log twice
through a chunk factory, keeps state flat in the log's size (O(B + candidates x actions x
features^2)), and returns IPS, self-normalised IPS and doubly robust estimates of each candidate's
mean reward with seeded bootstrap intervals. The formulas, the bootstrap, the reward model and the
warnings are documented in docs/evaluation.md; the maths of the policies is service.rl's.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
CandidateKind = Literal["current", "theta", "policy", "uniform", "logging"]
CandidateMode = Literal["sample", "greedy"]
ESTIMATORS: tuple[str, ...] = ("ips", "snips", "dr")
EMPTY_LOG_WARNING = "no rewarded decisions in the window"


class EvaluationCancelled(Exception):
    """``should_stop`` returned True between two chunks; nothing was returned."""


class EvaluationInputError(ValueError):
    """A candidate or the log cannot be evaluated as given (e.g. a theta of the wrong shape);
    the surface answers 422 and changes nothing."""


class EvaluationLogChanged(RuntimeError):
    """The second pass over the log did not see the rows of the first (the window was not fixed)."""


@dataclass(frozen=True)
class PolicyShape:
    """What the candidates need to score a state: the logged policy's feature map and heads."""

    feature_map: str
    """As stored on the policy ("identity", "puck_direction", ...)."""
    bias: bool
    """Whether the feature map appends a constant 1."""
    state_size: int
    n_features: int
    head_sizes: tuple[int, ...]
    """Actions per head, in head order."""


@dataclass(frozen=True)
class Candidate:
    """A policy to evaluate on the log.

    ``current``/``theta``/``policy`` carry a ``theta`` of the policy's layout
    ``(n_features, sum(head_sizes))``; ``uniform`` is uniform over each head's allowed actions;
    ``logging`` is the policy that made each decision (importance weight 1 on every logged action,
    so all three estimates equal the observed mean; it takes neither ``greedy`` nor a floor).
    ``sample`` evaluates the candidate's softmax distribution (over the stored mask's allowed
    actions); ``greedy`` puts all mass on each head's most probable allowed action (the first of
    equal maxima, as service.rl's greedy decisions). ``min_probability`` m then mixes each head with
    the uniform distribution over its K allowed actions, ``pr' = (1 - K m) pr + m``, as service.rl
    does for decisions (with ``greedy`` that is epsilon-greedy).
    """

    kind: CandidateKind
    mode: CandidateMode = "sample"
    theta: FloatArray | None = None
    """The policy's theta layout (as service.rl uses it); None for uniform and logging."""
    min_probability: float = 0.0
    """Exploration floor applied to this candidate (0 <= m <= 1 / largest head size)."""
    label: str | None = None
    """Echoed in the result, e.g. the other policy's id."""


@dataclass(frozen=True)
class LogChunk:
    """Consecutive logged decisions, in a fixed order (created_at, id) that both passes repeat."""

    states: FloatArray
    """(n, state_size) float64."""
    actions: NDArray[np.int64]
    """(n, H) int64: the chosen action of each head."""
    probability: FloatArray
    """(n,) float64: the logged joint probability of those actions (the one sampled from)."""
    rewards: FloatArray
    """(n,) float64: the reward applied (the client's or the default)."""
    allowed: Sequence[list[list[int]] | None]
    """Per decision, the stored mask: allowed action indices per head (None: all allowed)."""


@dataclass(frozen=True)
class Interval:
    """A point estimate and its 95% bootstrap percentile interval (NaN when undefined)."""

    estimate: float
    low: float
    high: float

    def to_json(self) -> dict[str, float | None] | None:
        if not math.isfinite(self.estimate):
            return None
        return {"estimate": self.estimate, "low": _finite(self.low), "high": _finite(self.high)}


@dataclass(frozen=True)
class EvaluationSettings:
    """The engine's knobs; the defaults are the documented method (docs/evaluation.md)."""

    replicates: int = 200
    """B, the number of Poisson(1) bootstrap replicates."""
    confidence: float = 0.95
    """Coverage of the percentile interval."""
    folds: int = 5
    """K of cross-fitting: a decision's fold is its row index in the log mod K."""
    ridge: float = 1.0
    """lambda of the reward model's ridge regression."""
    max_joint_actions: int = 64
    """Largest product of head sizes for which DR's reward model is one ridge per joint action;
    above it the model is additive over heads."""
    unsupported_probability: float = 1e-6
    """A logged probability under this is "unsupported" when the candidate puts mass on it."""
    unsupported_warning_share: float = 0.05
    """Warn when more than this share of decisions is unsupported."""
    small_ess: float = 100.0
    small_ess_share: float = 0.01
    """Warn when the effective sample size is under ``small_ess`` or under this share of decisions."""


@dataclass(frozen=True)
class CandidateResult:
    candidate: Candidate
    estimates: dict[str, Interval]
    """Keys "ips", "snips", "dr"."""
    effective_sample_size: float
    """(sum w)^2 / sum w^2 over the decisions."""
    max_weight: float
    """The largest importance weight w = pi(a | x) / mu."""
    unsupported_share: float
    """Share of decisions whose logged probability is < 1e-6 while the candidate puts mass on the
    logged action (see docs/evaluation.md: the log stores only the chosen action's probability)."""
    warnings: list[str]

    def to_json(self) -> dict[str, Any]:
        c = self.candidate
        return {
            "kind": c.kind,
            "mode": c.mode,
            "label": c.label,
            "min_probability": c.min_probability,
            "estimates": {name: self.estimates[name].to_json() for name in ESTIMATORS},
            "effective_sample_size": _finite(self.effective_sample_size),
            "max_weight": _finite(self.max_weight),
            "unsupported_share": _finite(self.unsupported_share),
            "warnings": list(self.warnings),
        }


@dataclass(frozen=True)
class EvaluationResult:
    observed_mean: float
    """The mean logged reward (NaN for an empty log)."""
    decisions: int
    candidates: list[CandidateResult]
    """In the order given."""
    settings: EvaluationSettings = field(default_factory=EvaluationSettings)
    seed: int = 0

    def to_json(self) -> dict[str, Any]:
        """The stored/API form: plain JSON types, NaN and infinities as None."""
        s = self.settings
        return {
            "observed_mean": _finite(self.observed_mean),
            "decisions": self.decisions,
            "candidates": [c.to_json() for c in self.candidates],
            "method": {
                "bootstrap": "poisson",
                "replicates": s.replicates,
                "confidence": s.confidence,
                "seed": self.seed,
                "folds": s.folds,
                "ridge": s.ridge,
            },
        }


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def evaluate(
    shape: PolicyShape,
    candidates: Sequence[Candidate],
    chunks: Callable[[], Iterable[LogChunk]],
    *,
    seed: int = 0,
    progress: Callable[[int, int], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
    total: int | None = None,
    settings: EvaluationSettings | None = None,
) -> EvaluationResult:
    """Estimate each candidate's mean reward on the logged decisions.

    ``chunks`` is a factory called once per pass (two passes: the cross-fitted reward model, then
    the estimators); both must yield the same rows in the same order, else EvaluationLogChanged.
    ``progress(done, total)`` is called after every chunk with the decisions processed over both
    passes and ``2 * decisions`` (``2 * total`` if given; 0 while unknown). ``should_stop`` is
    checked before every chunk; when it returns True, EvaluationCancelled is raised. The same
    ``seed`` gives the same result, whatever the chunk sizes. EvaluationInputError: a candidate
    that cannot be scored (theta of the wrong shape or not finite, a bad floor) or a log that does
    not fit the shape (states, actions, masks, probabilities outside (0, 1]).
    """
    raise NotImplementedError("in progress on branch evalengine")


__all__ = [
    "EMPTY_LOG_WARNING",
    "ESTIMATORS",
    "Candidate",
    "CandidateResult",
    "EvaluationCancelled",
    "EvaluationInputError",
    "EvaluationLogChanged",
    "EvaluationResult",
    "EvaluationSettings",
    "Interval",
    "LogChunk",
    "PolicyShape",
    "evaluate",
]
_ = np  # numpy is used by the bodies in progress
