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
from typing import Any

import numpy as np
from numpy.typing import NDArray

from service.evaluation.candidates import CandidateError, checked_theta, distributions
from service.evaluation.estimators import (
    BootstrapSums,
    PointSums,
    bootstrap_block,
    dr,
    effective_sample_size,
    ips,
    percentile_interval,
    snips,
)
from service.evaluation.inputs import (
    Candidate,
    CandidateKind,
    CandidateMode,
    EvaluationCancelled,
    EvaluationInputError,
    EvaluationLogChanged,
    EvaluationSettings,
    LogChunk,
    PolicyShape,
)
from service.evaluation.log import LogReader, Rows, Ticker
from service.evaluation.reward_model import CrossFittedRidge
from service.rl.policy import SoftmaxLinearPolicy, joint_probability

FloatArray = NDArray[np.float64]
ESTIMATORS: tuple[str, ...] = ("ips", "snips", "dr")
EMPTY_LOG_WARNING = "no rewarded decisions in the window"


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
    bootstrap_unit: int = 1
    """Consecutive decisions sharing one bootstrap count (1 up to 32,768 decisions)."""
    reward_model: str = "joint"
    """DR's model: "joint" (one ridge per joint action) or "additive" (per head)."""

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
                "bootstrap_unit": self.bootstrap_unit,
                "reward_model": self.reward_model,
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
    s = settings or EvaluationSettings()
    log = LogReader(shape)
    scored = [_scored(log.policy, c) for c in candidates]
    model = CrossFittedRidge(
        shape.head_sizes, shape.n_features + (0 if shape.bias else 1),
        folds=s.folds, ridge=s.ridge, max_joint=s.max_joint_actions,
    )  # fmt: skip
    ticker = Ticker(progress, should_stop, total)

    n = 0  # pass 1: the reward model's sums
    for rows in log.read(chunks(), ticker, masks=False):
        model.accumulate(n, rows.x, rows.actions, rows.rewards)
        n += rows.n
    if n == 0:
        return _empty(candidates, s, seed)
    model.fit()
    ticker.known(n)

    sums = [PointSums() for _ in scored]  # pass 2: the estimators
    boot = BootstrapSums(s.replicates, 3 * len(scored), bootstrap_block(n))
    start = 0
    reward_sum = 0.0  # in the pass of the estimators: the logging candidate's IPS is this sum, bit for bit
    for rows in log.read(chunks(), ticker):
        if start + rows.n > n:
            raise EvaluationLogChanged(f"the second pass read more than the first pass's {n} decisions")
        q, rbar = model.predict(start, rows.x)
        groups = model.groups(rows.actions)
        values = np.empty((rows.n, 3 * len(scored)))
        for j, (candidate, theta) in enumerate(scored):
            w, cv, unsupported = _weights_and_control(
                log.policy, candidate, theta, rows, model, q, rbar, groups, s.unsupported_probability
            )
            wr = w * rows.rewards
            sums[j].add(w, wr, cv, unsupported)
            values[:, 3 * j], values[:, 3 * j + 1], values[:, 3 * j + 2] = wr, w, cv
        boot.add(seed, start, values)
        reward_sum += float(rows.rewards.sum())
        start += rows.n
    if start != n:
        raise EvaluationLogChanged(f"the second pass read {start} decisions, the first {n}")
    results = [_result(c, sums[j], boot, j, s) for j, (c, _) in enumerate(scored)]
    kind = "joint" if model.joint else "additive"
    return EvaluationResult(reward_sum / n, n, results, s, seed, boot.block, kind)


def _scored(policy: SoftmaxLinearPolicy, c: Candidate) -> tuple[Candidate, FloatArray | None]:
    try:
        return c, checked_theta(policy, c.kind, c.mode, c.theta, c.min_probability)
    except CandidateError as exc:
        raise EvaluationInputError(f"candidate {c.label or c.kind}: {exc}") from None


def _weights_and_control(
    policy: SoftmaxLinearPolicy,
    c: Candidate,
    theta: FloatArray | None,
    rows: Rows,
    model: CrossFittedRidge,
    q: list[FloatArray],
    rbar: FloatArray,
    groups: list[NDArray[np.int64]],
    unsupported_below: float,
) -> tuple[FloatArray, FloatArray, int]:
    """Per decision: the importance weight ``w = pi(a|x) / mu``, DR's control variate
    ``c = sum_a pi(a|x) q(x, a) - w q(x, a_logged)``, and the number of unsupported decisions."""
    if theta is None:  # the logging policy: pi = mu on the logged action, so w = 1 and c = 0 exactly
        return np.ones(rows.n), np.zeros(rows.n), 0
    try:
        prs = distributions(policy, theta, rows.phi, rows.allowed, c.mode == "greedy", c.min_probability)
    except CandidateError as exc:
        raise EvaluationInputError(f"candidate {c.label or c.kind}: {exc}") from None
    pi = joint_probability(prs, rows.actions)
    w = pi / rows.probability
    direct, logged = model.direct_and_logged(q, rbar, prs, groups)
    unsupported = int(np.count_nonzero((pi > 0.0) & (rows.probability < unsupported_below)))
    return w, direct - w * logged, unsupported


def _result(
    c: Candidate, p: PointSums, boot: BootstrapSums, j: int, s: EvaluationSettings
) -> CandidateResult:
    ess = effective_sample_size(p)
    share = p.unsupported / p.n
    estimates = intervals(p, boot, j, s.confidence)
    return CandidateResult(c, estimates, ess, p.max_w, share, candidate_warnings(p, ess, share, s))


def intervals(p: PointSums, boot: BootstrapSums, j: int, confidence: float) -> dict[str, Interval]:
    """Candidate ``j``'s IPS, SNIPS and DR with their bootstrap intervals, from its sums and the
    bootstrap's columns ``3j, 3j + 1, 3j + 2`` (``w r``, ``w``, ``c``): for /v1 and Personalizer alike."""
    wr_b, w_b, cv_b = boot.sums[:, 3 * j], boot.sums[:, 3 * j + 1], boot.sums[:, 3 * j + 2]
    n = float(p.n)
    point = {"ips": ips(p.wr, n), "snips": snips(p.wr, p.w), "dr": dr(p.wr, p.cv, n)}
    reps = {"ips": ips(wr_b, boot.counts), "snips": snips(wr_b, w_b), "dr": dr(wr_b, cv_b, boot.counts)}
    return {
        name: Interval(float(point[name]), *percentile_interval(np.asarray(reps[name]), confidence))
        for name in ESTIMATORS
    }


def candidate_warnings(p: PointSums, ess: float, share: float, s: EvaluationSettings) -> list[str]:
    """What a reader of the estimates must know (thresholds: EvaluationSettings)."""
    out = []
    if share > s.unsupported_warning_share:
        out.append(
            f"{share:.1%} of the decisions are unsupported: the candidate puts mass on a logged action "
            f"whose logged probability is under {s.unsupported_probability:g}; the importance weights "
            "there are huge, and IPS, SNIPS and DR are unreliable"
        )
    if p.w == 0.0:
        out.append(
            "the candidate puts no mass on any logged action: SNIPS is undefined, IPS is 0 and DR is "
            "the reward model's prediction alone"
        )
    elif ess < s.small_ess or ess < s.small_ess_share * p.n:
        out.append(
            f"small effective sample size: {ess:.1f} of {p.n} decisions ({ess / p.n:.2%}); the candidate "
            "is far from the logging policy, and the intervals are wide and may miss the true value"
        )
    return out


def _empty(candidates: Sequence[Candidate], s: EvaluationSettings, seed: int) -> EvaluationResult:
    nothing = Interval(math.nan, math.nan, math.nan)
    results = [
        CandidateResult(
            c, dict.fromkeys(ESTIMATORS, nothing), math.nan, math.nan, math.nan, [EMPTY_LOG_WARNING]
        )
        for c in candidates
    ]
    return EvaluationResult(math.nan, 0, results, s, seed)


__all__ = [
    "EMPTY_LOG_WARNING",
    "ESTIMATORS",
    "Candidate",
    "CandidateKind",
    "CandidateMode",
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
    "intervals",
]
