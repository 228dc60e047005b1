"""Offline evaluation of a loop's logged events: the candidates, their weights, the estimates.

Pure numpy over service/rl and the loop's maths (learning.py); the estimators and the bootstrap are
service/evaluation's (IPS, SNIPS, DR, the seeded Poisson bootstrap, its percentile intervals). The
policy-gradient engine of service/evaluation reads fixed-size states and heads; a rank event has
its own set of actions with hashed features, so the per-event distributions are made here.

For event t (actions offered, excluded ones, the served action a_t, its probability mu_t, the reward
r_t that was learned from), a candidate gives pi_t over the offered actions and w_t = pi_t(a_t) / mu_t.
Candidates (`kind`):
* `logging`: the distribution that was served (the event's `ranking`): w = 1, the observed mean;
* `baseline`: the application's first action not excluded, with probability 1;
* `uniform`: uniform over the allowed actions;
* `theta`: softmax of ``z_a = theta . phi(context, a)`` with a fixed theta (the loop's at the
  evaluation's creation), floored by epsilon / K as it is served;
* `learner`: a policy learned from theta = 0 over the window, in time order, by the loop's rule
  with its own settings (a policy's VW arguments: service/personalizer/vw_arguments.py), scored
  progressively: each event by the theta learned from the events before it.
DR's reward model is cross-fitted per action id: q(a) for an event of fold f (its index mod 5) is
the mean reward logged for action a in the other folds (their overall mean where a never appears).
"""

from __future__ import annotations

import contextlib
import math
from collections import defaultdict
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from datetime import datetime, timedelta
from typing import Any

import numpy as np

from service.db import iso_z
from service.evaluation.estimators import (
    BootstrapSums,
    bootstrap_block,
    dr,
    ips,
    percentile_interval,
    snips,
)
from service.personalizer import learning
from service.personalizer.durations import format_duration
from service.personalizer.learning import LoopMaths
from service.rl import ranking
from service.rl.hashing import FeatureError, SparseRows
from service.rl.policy import BoolArray, FloatArray

FOLDS = 5
REPLICATES = 200
CONFIDENCE = 0.95
Z_95 = 1.959963984540054
SUMMARY_WINDOW = timedelta(days=1)
SUMMARY_WINDOW_TEXT = "P1D"
"""The time buckets of `summary` (Personalizer's PolicyResultSummary list): one per UTC day."""


@dataclass(frozen=True)
class LoggedEvent:
    created_at: datetime
    context: list[dict[str, Any]]
    actions: list[dict[str, Any]]
    excluded: list[str]
    ranking: list[dict[str, Any]]
    chosen: int
    probability: float
    reward: float

    def allowed(self) -> BoolArray:
        excluded = set(self.excluded)
        return np.array([str(a["id"]) not in excluded for a in self.actions])

    def served(self) -> FloatArray:
        by_id = {str(r["id"]): float(r["probability"]) for r in self.ranking}
        return np.array([by_id.get(str(a["id"]), 0.0) for a in self.actions])


@dataclass(frozen=True)
class CandidateSpec:
    """One policy to score, as stored in the evaluation's request (`to_json`/`from_json`)."""

    name: str
    arguments: str
    source: str  # Personalizer's policySource: Online, Baseline, Random, Custom, OfflineExperimentation
    kind: str  # logging, baseline, uniform, theta, learner
    settings: dict[str, Any] = field(default_factory=dict)
    """theta and learner: bits, interactions, epsilon; learner also learning_rate, objective,
    baseline_kind, baseline_rate."""
    theta: dict[str, list[Any]] | None = None  # theta: its non-zero weights {indices, values}

    def to_json(self) -> dict[str, Any]:
        return {
            "name": self.name, "arguments": self.arguments, "source": self.source,
            "kind": self.kind, "settings": self.settings, "theta": self.theta,
        }  # fmt: skip

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> CandidateSpec:
        return cls(
            name=data["name"], arguments=data["arguments"], source=data["source"],
            kind=data["kind"], settings=dict(data.get("settings") or {}), theta=data.get("theta"),
        )  # fmt: skip

    def maths(self) -> LoopMaths:
        s = self.settings
        return LoopMaths(
            bits=int(s["bits"]),
            interactions=tuple((str(c), str(a)) for c, a in s["interactions"]),
            learning_rate=float(s.get("learning_rate", 0.5)),
            objective="log_probability" if s.get("objective") == "log_probability" else "probability",
            baseline_kind=str(s.get("baseline_kind", "none")),
            baseline_rate=float(s.get("baseline_rate", 0.05)),
            exploration_percentage=100.0 * float(s["epsilon"]),
        )


class _Scorer:
    """A candidate's pi over each event's offered actions, in time order (learners learn as they go)."""

    def __init__(self, spec: CandidateSpec) -> None:
        self.spec = spec
        self.maths = spec.maths() if spec.kind in ("theta", "learner") else None
        self.theta: FloatArray | None = None
        self.baseline = 0.0
        if self.maths is not None:
            self.theta = np.zeros(1 << self.maths.bits)
            if spec.kind == "theta" and spec.theta is not None:
                self.theta[np.asarray(spec.theta["indices"], dtype=np.int64)] = spec.theta["values"]

    def key(self) -> tuple[int, tuple[tuple[str, str], ...]] | None:
        return None if self.maths is None else (self.maths.bits, self.maths.interactions)

    def pi(self, event: LoggedEvent, allowed: BoolArray, rows: SparseRows | None) -> FloatArray:
        k = int(allowed.sum())
        if self.spec.kind == "logging":
            return event.served()
        if self.spec.kind == "baseline":
            out = np.zeros(len(event.actions))
            out[int(np.flatnonzero(allowed)[0])] = 1.0
            return out
        if self.spec.kind == "uniform":
            return allowed / k
        assert self.maths is not None and self.theta is not None and rows is not None
        floor = self.maths.exploration_percentage / 100.0 / k
        z = ranking.scores(self.theta, rows)
        # The served distribution's formula (its probabilities do not depend on the generator).
        return ranking.rank(z, _RNG, allowed=allowed, min_probability=floor).probabilities

    def learn(self, event: LoggedEvent, allowed: BoolArray, rows: SparseRows | None) -> None:
        if self.spec.kind != "learner":
            return
        assert self.maths is not None and self.theta is not None and rows is not None
        floor = self.maths.exploration_percentage / 100.0 / int(allowed.sum())
        with contextlib.suppress(FloatingPointError):  # as the loop does: that event is not learned from
            self.baseline = learning.learn(
                self.maths, self.theta, self.baseline, rows, allowed, event.chosen, floor, event.reward
            )


_RNG = np.random.default_rng(0)


@dataclass
class _Columns:
    """Per candidate, per event: pi(a_t), and pi over the offered actions (for DR)."""

    pi_logged: list[float] = field(default_factory=list)
    pi: list[FloatArray] = field(default_factory=list)


def evaluate_events(
    events: Iterable[LoggedEvent],
    specs: Sequence[CandidateSpec],
    *,
    seed: int,
    start: datetime,
    end: datetime,
) -> dict[str, Any]:
    """The `policyResults` of each candidate (Personalizer's fields and our estimates) and totals."""
    scorers = [_Scorer(s) for s in specs]
    columns = [_Columns() for _ in specs]
    times: list[datetime] = []
    mu: list[float] = []
    rewards: list[float] = []
    chosen_ids: list[str] = []
    offered: list[list[str]] = []
    skipped = 0
    for event in events:
        allowed = event.allowed()
        rows_by_key: dict[Any, SparseRows] = {}
        try:
            for scorer in scorers:
                key = scorer.key()
                if key is not None and key not in rows_by_key:
                    assert scorer.maths is not None
                    rows_by_key[key] = learning.rows_of(scorer.maths, event.context, event.actions)
        except FeatureError:
            skipped += 1
            continue
        for scorer, col in zip(scorers, columns, strict=True):
            rows = rows_by_key.get(scorer.key())
            pi = scorer.pi(event, allowed, rows)
            col.pi.append(pi)
            col.pi_logged.append(float(pi[event.chosen]))
            scorer.learn(event, allowed, rows)
        times.append(event.created_at)
        mu.append(event.probability)
        rewards.append(event.reward)
        ids = [str(a["id"]) for a in event.actions]
        offered.append(ids)
        chosen_ids.append(ids[event.chosen])
    n = len(mu)
    r = np.asarray(rewards, dtype=np.float64)
    m = np.asarray(mu, dtype=np.float64)
    q = _cross_fitted_q(chosen_ids, r)
    q_offered = [np.array([q(t, a) for a in ids]) for t, ids in enumerate(offered)]  # q(x_t, a) per action
    q_logged = np.array([q(t, a) for t, a in enumerate(chosen_ids)])
    values = np.zeros((n, 3 * len(specs)))
    results = []
    for j, (spec, col) in enumerate(zip(specs, columns, strict=True)):
        w = np.asarray(col.pi_logged, dtype=np.float64) / m if n else np.zeros(0)
        direct = np.array([float(p @ q_offered[t]) for t, p in enumerate(col.pi)])
        cv = direct - w * q_logged if n else np.zeros(0)
        values[:, 3 * j], values[:, 3 * j + 1], values[:, 3 * j + 2] = w * r, w, cv
        results.append((spec, w, cv, col))
    boot = BootstrapSums(REPLICATES, 3 * len(specs), bootstrap_block(max(n, 1)))
    boot.add(seed, 0, values)
    policy_results = [
        _policy_result(spec, w, cv, col, r, times, boot, j, start, end)
        for j, (spec, w, cv, col) in enumerate(results)
    ]
    return {
        "events": n,
        "skippedEvents": skipped,
        "observedMean": float(r.mean()) if n else None,
        "policyResults": policy_results,
        "method": {
            "estimators": ["ips", "snips", "dr"],
            "bootstrap": "poisson",
            "replicates": REPLICATES,
            "confidence": CONFIDENCE,
            "seed": seed,
            "rewardModel": f"per-action mean reward, cross-fitted over {FOLDS} folds",
            "summaryWindow": SUMMARY_WINDOW_TEXT,
        },
    }


def _cross_fitted_q(chosen_ids: list[str], r: FloatArray) -> Callable[[int, str], float]:
    """q(t, a): the mean reward of action a logged outside event t's fold."""
    sums: dict[tuple[int, str], list[float]] = defaultdict(lambda: [0.0, 0.0])
    fold_sums = np.zeros((FOLDS, 2))
    for t, a in enumerate(chosen_ids):
        s = sums[(t % FOLDS, a)]
        s[0] += float(r[t])
        s[1] += 1.0
        fold_sums[t % FOLDS] += (float(r[t]), 1.0)
    totals: dict[str, list[float]] = defaultdict(lambda: [0.0, 0.0])
    for (_, a), (total, count) in sums.items():
        totals[a][0] += total
        totals[a][1] += count
    all_sum, all_count = fold_sums.sum(axis=0)

    def q(t: int, action_id: str) -> float:
        f = t % FOLDS
        own = sums.get((f, action_id), [0.0, 0.0])
        total, count = totals.get(action_id, [0.0, 0.0])
        if count - own[1] > 0:
            return (total - own[0]) / (count - own[1])
        rest = all_count - fold_sums[f][1]
        return float((all_sum - fold_sums[f][0]) / rest) if rest > 0 else 0.0

    return q


def _summary(w: FloatArray, r: FloatArray, pi_logged: FloatArray) -> dict[str, Any]:
    n = int(w.shape[0])
    wr = w * r
    numerator, squares = float(wr.sum()), float(np.dot(wr, wr))
    spread = max(0.0, squares / n - (numerator / n) ** 2) if n else math.nan
    return {
        "ipsEstimatorNumerator": numerator,
        "ipsEstimatorDenominator": float(n),
        "snipsEstimatorDenominator": float(w.sum()),
        "nonZeroProbability": float(np.count_nonzero(pi_logged > 0.0)),
        "sumOfSquares": squares,
        "confidenceInterval": Z_95 * math.sqrt(spread / n) if n else None,
        "averageReward": numerator / n if n else None,
    }


def _policy_result(
    spec: CandidateSpec,
    w: FloatArray,
    cv: FloatArray,
    col: _Columns,
    r: FloatArray,
    times: list[datetime],
    boot: BootstrapSums,
    j: int,
    start: datetime,
    end: datetime,
) -> dict[str, Any]:
    pi_logged = np.asarray(col.pi_logged, dtype=np.float64)
    buckets: dict[int, list[int]] = defaultdict(list)
    for t, when in enumerate(times):
        buckets[int((when - start) / SUMMARY_WINDOW)].append(t)
    summary = [
        {
            "timeStamp": iso_z(start + b * SUMMARY_WINDOW),
            "aggregateTimeWindow": SUMMARY_WINDOW_TEXT,
            **_summary(w[idx], r[idx], pi_logged[idx]),
        }
        for b, idx in sorted(buckets.items())
    ]
    n = float(w.shape[0])
    wr_b, w_b, cv_b = boot.sums[:, 3 * j], boot.sums[:, 3 * j + 1], boot.sums[:, 3 * j + 2]
    point = {
        "ips": ips(float((w * r).sum()), n),
        "snips": snips(float((w * r).sum()), float(w.sum())),
        "dr": dr(float((w * r).sum()), float(cv.sum()), n),
    }
    reps = {"ips": ips(wr_b, boot.counts), "snips": snips(wr_b, w_b), "dr": dr(wr_b, cv_b, boot.counts)}
    estimates = {}
    for name in ("ips", "snips", "dr"):
        estimate = float(point[name])
        low, high = percentile_interval(np.asarray(reps[name]), CONFIDENCE)
        estimates[name] = (
            {"estimate": estimate, "low": _finite(low), "high": _finite(high)}
            if math.isfinite(estimate)
            else None
        )
    ess = float(w.sum() ** 2 / np.dot(w, w)) if n and np.dot(w, w) > 0 else None
    return {
        "name": spec.name,
        "arguments": spec.arguments,
        "policySource": spec.source,
        "summary": summary,
        "totalSummary": {
            "timeStamp": iso_z(end),
            "aggregateTimeWindow": format_duration(max(0.0, (end - start).total_seconds())),
            **_summary(w, r, pi_logged),
        },
        "estimates": estimates,
        "effectiveSampleSize": ess,
        "maxWeight": float(w.max()) if n else None,
    }


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None
