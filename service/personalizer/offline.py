"""Offline evaluation of a loop's logged events: Personalizer's shapes over service/evaluation's engine.

Pure numpy over service/rl, the loop's maths (learning.py) and the engine of service/evaluation (its
cross-fitted reward model, estimators, bootstrap and intervals: docs/evaluation.md). The events
come from a reader (service/personalizer/evaluations.py), read once. A rank event has its own set of
actions with hashed features, so what is made here is each candidate's distribution over an event's
offered actions; what follows is the engine's.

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

Two passes, memory flat in the window's size. Pass 1 reads the events in order, scores every
candidate on a chunk of them (a learner learns as it goes), adds them to the reward model's sums,
and spills the chunk's arrays to disk (service/evaluation/spool.py): per event the model's
features, reward, mu and day, per offered action its group and each candidate's pi. Pass 2 replays
them: the reward model's q, the weights, DR's control variate, the sums, the bootstrap, the days.

DR's reward model is the engine's cross-fitted ridge (service/evaluation/reward_model.py) with one
group per action id, on the event's context features hashed into ``2**context_bits`` columns and a
constant: q for an event of fold f (its index mod 5) is fitted on the other folds only. (Until
2026-12 it was the mean reward of each action id in the other folds, which ignores the context:
see docs/personalizer.md.)
"""

from __future__ import annotations

import contextlib
import math
import tempfile
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta
from functools import partial
from itertools import islice
from typing import Any

import numpy as np
import orjson
from numpy.typing import NDArray

from service.evaluation.engine import ESTIMATORS, EvaluationSettings, intervals
from service.evaluation.estimators import BootstrapSums, PointSums, bootstrap_block, effective_sample_size
from service.evaluation.log import Ticker
from service.evaluation.reward_model import CrossFittedRidge
from service.evaluation.spool import ArraySpool
from service.personalizer import learning
from service.personalizer.durations import format_duration
from service.personalizer.learning import LoopMaths
from service.rl import ranking
from service.rl.hashing import ActionSide, FeatureError, Featurizer, HashedFeatures, SparseRows, flatten
from service.rl.policy import BoolArray, FloatArray, IntArray

SETTINGS = EvaluationSettings()
"""The engine's method (docs/evaluation.md): the folds, the ridge, the replicates, the confidence."""
Z_95 = 1.959963984540054
"""The normal 97.5% quantile: Personalizer's `confidenceInterval` is a 95% half-width."""
SUMMARY_WINDOW = timedelta(days=1)
SUMMARY_WINDOW_TEXT = "P1D"
"""The time buckets of `summary` (Personalizer's PolicyResultSummary list): one per UTC day."""
CHUNK = 1_000
"""Events scored together: a fixed-theta candidate's softmax is one numpy call per action count."""
DAY_SUMS = ("ipsEstimatorNumerator", "ipsEstimatorDenominator", "snipsEstimatorDenominator",
            "nonZeroProbability", "sumOfSquares")  # fmt: skip
"""Per day and candidate: sum w r, n, sum w, events with pi(a) > 0, sum (w r)^2."""
KEPT = 4096
"""Hashed contexts, action sets and their sides of phi kept (each) for those seen last."""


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


Key = tuple[int, tuple[tuple[str, str], ...]]
"""A featurizer's settings (bits, interactions): candidates that share them share phi."""


@dataclass
class _Event:
    """One event of a chunk as pass 1 scores it."""

    event: LoggedEvent
    context: HashedFeatures
    sides: dict[Key, ActionSide]


@dataclass
class _Chunk:
    """Consecutive events, their offered actions laid flat: event i's are ``offsets[i]:offsets[i+1]``."""

    events: list[_Event]
    allowed: BoolArray  # (m,): not excluded
    offsets: IntArray  # (n + 1,)

    @property
    def sizes(self) -> IntArray:
        return np.diff(self.offsets)

    def allowed_of(self, i: int) -> BoolArray:
        return self.allowed[self.offsets[i] : self.offsets[i + 1]]

    @classmethod
    def of(cls, events: list[_Event]) -> _Chunk:
        allowed: list[bool] = []
        for e in events:
            excluded = set(e.event.excluded)
            allowed.extend(str(a["id"]) not in excluded for a in e.event.actions)
        sizes = [len(e.event.actions) for e in events]
        return cls(events, np.array(allowed, dtype=np.bool_), np.concatenate(([0], np.cumsum(sizes))))


class _Scorer:
    """A candidate's pi over each event's offered actions, in time order (learners learn as they go)."""

    def __init__(self, spec: CandidateSpec) -> None:
        self.spec = spec
        self.maths = spec.maths() if spec.kind in ("theta", "learner") else None
        self.theta: FloatArray | None = None
        self.baseline = 0.0
        if self.maths is not None:
            self.featurizer = self.maths.featurizer
            self.theta = np.zeros(1 << self.maths.bits)
            if spec.kind == "theta" and spec.theta is not None:
                self.theta[np.asarray(spec.theta["indices"], dtype=np.int64)] = spec.theta["values"]

    def key(self) -> Key | None:
        return None if self.maths is None else (self.maths.bits, self.maths.interactions)

    def score(self, chunk: _Chunk) -> FloatArray:
        """pi over every offered action of the chunk's events, laid flat as the chunk's."""
        kind, sizes = self.spec.kind, chunk.sizes
        if kind == "logging":
            return np.concatenate([e.event.served() for e in chunk.events])
        if kind == "uniform":
            k_allowed = np.add.reduceat(chunk.allowed, chunk.offsets[:-1])
            out: FloatArray = chunk.allowed / np.repeat(k_allowed, sizes)
            return out
        if kind == "baseline":  # all mass on each event's first action not excluded
            allowed_at = np.flatnonzero(chunk.allowed)
            first = np.zeros(len(chunk.allowed))
            first[allowed_at[np.searchsorted(allowed_at, chunk.offsets[:-1])]] = 1.0
            return first
        if kind == "theta":  # a fixed theta: the chunk's scores and softmaxes at once
            z = ranking.scores(self.theta, self._rows(chunk.events))  # type: ignore[arg-type]
            return self._softmax(z, chunk)
        pis = []  # a learner: each event by the theta of the events before it
        for i, e in enumerate(chunk.events):
            one = _Chunk([e], chunk.allowed_of(i), np.array([0, sizes[i]]))
            pis.append(self._softmax(ranking.scores(self.theta, self._rows([e])), one))  # type: ignore[arg-type]
            self._learn(e, one.allowed)
        return np.concatenate(pis)

    def _rows(self, events: Sequence[_Event]) -> SparseRows:
        key = self.key()
        assert key is not None
        if len(events) == 1:
            return self.featurizer.rows_with(events[0].context, events[0].sides[key])
        return self.featurizer.rows_many([e.context for e in events], [e.sides[key] for e in events])

    def _softmax(self, z: FloatArray, chunk: _Chunk) -> FloatArray:
        """The served distribution (ranking.served_flat) of the scores ``z`` of the chunk's events."""
        assert self.maths is not None
        return ranking.served_flat(z, chunk.offsets, chunk.allowed, self.maths.exploration_percentage / 100.0)

    def _learn(self, e: _Event, allowed: BoolArray) -> None:
        assert self.maths is not None and self.theta is not None
        floor = self.maths.exploration_percentage / 100.0 / int(allowed.sum())
        ev = e.event
        with contextlib.suppress(FloatingPointError):  # as the loop does: that event is not learned from
            self.baseline = learning.learn(
                self.maths, self.theta, self.baseline, self._rows([e]), allowed, ev.chosen, floor, ev.reward
            )


class _Hashed:
    """Hashed contexts, action sets and the actions' side of phi per featurizer, kept for the ones
    seen last (KEPT): an application offers the same actions again and again, and often the same
    contexts, and hashing them is most of an event's time. FeatureError: unreadable features."""

    def __init__(self, keys: Iterable[Key]) -> None:
        self.featurizers = {k: Featurizer(bits=k[0], interactions=k[1]) for k in keys}
        self.kept: dict[tuple[Any, ...], Any] = {}

    def _get(self, key: tuple[Any, ...], make: Callable[[], Any]) -> Any:
        found = self.kept.get(key)
        if found is None:
            if len(self.kept) >= KEPT:
                self.kept.clear()
            found = self.kept[key] = make()
        return found

    def event(self, e: LoggedEvent) -> _Event:
        context: HashedFeatures = self._get(
            ("c", orjson.dumps(e.context)), lambda: HashedFeatures.of(flatten(e.context))
        )
        text = orjson.dumps(e.actions)
        actions = self._get(
            ("a", text), lambda: [HashedFeatures.of(flatten(a["features"])) for a in e.actions]
        )
        ids = [str(a["id"]) for a in e.actions]
        sides = {
            key: self._get(
                ("s", key, text, context.shape), partial(f.action_side, context.shape, actions, ids)
            )
            for key, f in self.featurizers.items()
        }
        return _Event(e, context, sides)


@dataclass
class _Days:
    """Per UTC day from the window's start, each candidate's DAY_SUMS (only days with events)."""

    candidates: int
    sums: dict[int, FloatArray] = field(default_factory=dict)

    def add(self, day: IntArray, columns: FloatArray) -> None:
        """``columns`` ``(candidates, n, len(DAY_SUMS))`` of events on ``day`` ``(n,)``."""
        for d in np.unique(day):
            rows = day == d
            into = self.sums.setdefault(int(d), np.zeros((self.candidates, len(DAY_SUMS))))
            into += columns[:, rows].sum(axis=1)


def evaluate_events(
    events: Iterable[LoggedEvent],
    specs: Sequence[CandidateSpec],
    *,
    seed: int,
    start: datetime,
    end: datetime,
    chunk: int = CHUNK,
    settings: EvaluationSettings = SETTINGS,
    progress: Callable[[int, int], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
) -> dict[str, Any]:
    """The `policyResults` of each candidate (Personalizer's fields and our estimates) and totals.

    ``events`` is read once, in order; ``progress`` and ``should_stop`` are the engine's (the
    decisions of both passes; EvaluationCancelled between two chunks). The same seed gives the same
    result whatever ``chunk``."""
    s = settings
    scorers = [_Scorer(spec) for spec in specs]
    hashed = _Hashed({k for sc in scorers if (k := sc.key()) is not None})
    model = CrossFittedRidge((1,), (1 << s.context_bits) + 1, folds=s.folds, ridge=s.ridge, max_joint=1)
    ids: dict[str, int] = {}
    ticker = Ticker(progress, should_stop, None)
    n = skipped = 0
    reward_sum = 0.0
    with tempfile.TemporaryDirectory(prefix="pgs-personalizer-evaluation-") as directory:
        spool = ArraySpool(directory)
        it = iter(events)
        while True:  # pass 1
            ticker.check()
            batch = list(islice(it, chunk))
            if not batch:
                break
            kept: list[_Event] = []
            for ev in batch:
                try:
                    kept.append(hashed.event(ev))
                except FeatureError:
                    skipped += 1
            if kept:
                arrays = _pass_one(kept, scorers, ids, model, n, start, s.context_bits)
                spool.write(arrays)
                reward_sum += float(arrays[1].sum())
                n += len(kept)
            ticker.tick(len(kept))
        ticker.known(n)
        boot = BootstrapSums(s.replicates, 3 * len(specs), bootstrap_block(max(n, 1)))
        point = [PointSums() for _ in specs]
        days = _Days(len(specs))
        if n:
            model.fit()
        done = 0
        for arrays in spool.replay():  # pass 2
            ticker.check()
            done += _pass_two(arrays, model, done, seed, boot, point, days)
            ticker.tick(int(arrays[1].shape[0]))
    policy_results = [
        _policy_result(
            spec, point[j], boot, j, {d: v[j] for d, v in sorted(days.sums.items())}, start, end, s
        )
        for j, spec in enumerate(specs)
    ]
    return {
        "events": n,
        "skippedEvents": skipped,
        "observedMean": reward_sum / n if n else None,
        "policyResults": policy_results,
        "method": {
            "estimators": list(ESTIMATORS),
            "bootstrap": "poisson",
            "replicates": s.replicates,
            "confidence": s.confidence,
            "seed": seed,
            "rewardModel": (
                f"ridge (lambda {s.ridge:g}) per action id on the context's features hashed into "
                f"{1 << s.context_bits} columns, cross-fitted over {s.folds} folds"
            ),
            "summaryWindow": SUMMARY_WINDOW_TEXT,
        },
    }


def _pass_one(
    kept: list[_Event],
    scorers: list[_Scorer],
    ids: dict[str, int],
    model: CrossFittedRidge,
    start: int,
    window_start: datetime,
    context_bits: int,
) -> list[NDArray[Any]]:
    """Scores a chunk, adds it to the reward model, and returns what pass 2 reads of it."""
    chunk = _Chunk.of(kept)
    pi = np.stack([scorer.score(chunk) for scorer in scorers])
    evs = [e.event for e in kept]
    groups = np.array([ids.setdefault(str(a["id"]), len(ids)) for ev in evs for a in ev.actions], np.int64)
    chosen = chunk.offsets[:-1] + np.array([ev.chosen for ev in evs], dtype=np.int64)
    rewards = np.array([ev.reward for ev in evs], dtype=np.float64)
    mu = np.array([ev.probability for ev in evs], dtype=np.float64)
    day = np.array([(ev.created_at - window_start) // SUMMARY_WINDOW for ev in evs], dtype=np.int64)
    x = _context_columns([e.context for e in kept], context_bits)
    model.reserve(len(ids))
    model.accumulate(start, x, groups[chosen][:, None], rewards)
    return [x, rewards, mu, day, chunk.offsets, groups, chosen, pi]


def _context_columns(contexts: Sequence[HashedFeatures], bits: int) -> FloatArray:
    """The reward model's features: each context's hashed features summed into ``2**bits`` columns
    (their hashes' low bits), then a constant 1 (the ridge's intercept: the last column)."""
    width = 1 << bits
    rows = [np.full(sum(h.shape[0] for h in c.hashes), i) for i, c in enumerate(contexts)]
    hashes = [h for c in contexts for h in c.hashes]
    values = [v for c in contexts for v in c.values]
    x = np.ones((len(contexts), width + 1))
    if hashes:
        column = (np.concatenate(hashes) & np.uint64(width - 1)).astype(np.int64)
        cells = np.concatenate(rows).astype(np.int64) * width + column
        x[:, :width] = np.bincount(cells, np.concatenate(values), len(contexts) * width).reshape(-1, width)
    else:
        x[:, :width] = 0.0
    return x


def _pass_two(
    arrays: list[NDArray[Any]],
    model: CrossFittedRidge,
    start: int,
    seed: int,
    boot: BootstrapSums,
    point: list[PointSums],
    days: _Days,
) -> int:
    """Adds a spilled chunk to the estimators' sums; its number of events."""
    x, rewards, mu, day, offsets, groups, chosen, pi = arrays
    n = int(rewards.shape[0])
    q = model.predict_pairs(start, x, np.repeat(np.arange(n), np.diff(offsets)), groups)
    q_logged = q[chosen]
    values = np.empty((n, 3 * len(point)))
    day_columns = np.empty((len(point), n, len(DAY_SUMS)))
    for j, sums in enumerate(point):
        pi_logged = pi[j][chosen]
        w = pi_logged / mu
        wr = w * rewards
        cv = np.add.reduceat(pi[j] * q, offsets[:-1]) - w * q_logged  # sum_a pi(a) q(x, a) - w q(x, a_t)
        sums.add(w, wr, cv, 0)
        values[:, 3 * j], values[:, 3 * j + 1], values[:, 3 * j + 2] = wr, w, cv
        day_columns[j] = np.column_stack([wr, np.ones(n), w, pi_logged > 0.0, wr * wr])
    boot.add(seed, start, values)
    days.add(day, day_columns)
    return n


def ips_summary(sums: FloatArray) -> dict[str, Any]:
    """Personalizer's PolicyResultSummary fields from DAY_SUMS (of one day, or added over several):
    IPS and its normal approximation's 95% half-width, ``1.96 sqrt((sum (w r)^2 / n - IPS^2) / n)``."""
    numerator, n, snips_denominator, nonzero, squares = (float(v) for v in sums)
    spread = max(0.0, squares / n - (numerator / n) ** 2) if n else math.nan
    return {
        "ipsEstimatorNumerator": numerator,
        "ipsEstimatorDenominator": n,
        "snipsEstimatorDenominator": snips_denominator,
        "nonZeroProbability": nonzero,
        "sumOfSquares": squares,
        "confidenceInterval": Z_95 * math.sqrt(spread / n) if n else None,
        "averageReward": numerator / n if n else None,
    }


def _iso(value: datetime) -> str:
    return value.astimezone(UTC).isoformat().replace("+00:00", "Z")


def _policy_result(
    spec: CandidateSpec,
    p: PointSums,
    boot: BootstrapSums,
    j: int,
    days: dict[int, FloatArray],
    start: datetime,
    end: datetime,
    s: EvaluationSettings,
) -> dict[str, Any]:
    summary = [
        {
            "timeStamp": _iso(start + d * SUMMARY_WINDOW),
            "aggregateTimeWindow": SUMMARY_WINDOW_TEXT,
            **ips_summary(v),
        }
        for d, v in days.items()
    ]
    total = np.sum(list(days.values()), axis=0) if days else np.zeros(len(DAY_SUMS))
    ess = effective_sample_size(p)
    return {
        "name": spec.name,
        "arguments": spec.arguments,
        "policySource": spec.source,
        "summary": summary,
        "totalSummary": {
            "timeStamp": _iso(end),
            "aggregateTimeWindow": format_duration(max(0.0, (end - start).total_seconds())),
            **ips_summary(total),
        },
        "estimates": {name: i.to_json() for name, i in intervals(p, boot, j, s.confidence).items()},
        "effectiveSampleSize": ess if math.isfinite(ess) else None,
        "maxWeight": p.max_w if p.n else None,
    }


__all__ = [
    "CHUNK", "DAY_SUMS", "SUMMARY_WINDOW", "CandidateSpec", "LoggedEvent", "evaluate_events", "ips_summary",
]  # fmt: skip
