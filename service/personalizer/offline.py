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
  progressively: each event by the theta learned from the events before it. Its final theta and
  baseline are kept in the result (`learned`, by candidate name; not shown by the API), so that
  applyFromEvaluation installs what was learned (service/personalizer/apply_evaluation.py).

Two passes, memory flat in the window's size. Pass 1 reads the events in order (the log's rows,
their JSON as texts: service/personalizer/offline_events.py parses and hashes each distinct text,
or context's form, once and lays a chunk's contexts flat), scores every candidate on a chunk of
them (a fixed theta by numpy calls per group of events alike; a learner event by event, learning
as it goes), adds them to the reward model's sums, and spills the chunk's arrays to disk
(service/evaluation/spool.py): per event the model's features, reward, mu and day, per offered
action its group and each candidate's pi. Pass 2 replays them: the reward model's q, the weights,
DR's control variate, the sums, the bootstrap, the days.

DR's reward model is the engine's cross-fitted ridge (service/evaluation/reward_model.py) with one
group per action id, on the event's context features hashed into ``2**context_bits`` columns and a
constant: q for an event of fold f (its index mod 5) is fitted on the other folds only. (Until
2026-12 it was the mean reward of each action id in the other folds, which ignores the context:
see docs/personalizer.md.)
"""

from __future__ import annotations

import contextlib
import gc
import math
import tempfile
import threading
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta
from itertools import islice
from typing import Any

import numpy as np
from numpy.typing import NDArray

from service.evaluation.engine import ESTIMATORS, EvaluationSettings, intervals
from service.evaluation.estimators import BootstrapSums, PointSums, bootstrap_block, effective_sample_size
from service.evaluation.log import Ticker
from service.evaluation.reward_model import CrossFittedRidge
from service.evaluation.spool import ArraySpool
from service.personalizer import learning
from service.personalizer.durations import format_duration
from service.personalizer.learning import LoopMaths
from service.personalizer.offline_events import Chunk, EventReader, EventRows, LoggedEvent, LoggedRow, Sides
from service.rl import ranking
from service.rl.policy import FloatArray, IntArray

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


class Scorer:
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

    def learned(self) -> dict[str, Any]:
        """A learner's final model, as applyFromEvaluation installs it: theta's non-zero weights
        (sparse, as the evaluation request keeps the current model's) and the running baseline."""
        assert self.theta is not None
        nonzero = np.flatnonzero(self.theta)
        return {
            "indices": nonzero.tolist(),
            "values": self.theta[nonzero].tolist(),
            "baseline": self.baseline,
        }

    def key(self) -> Key | None:
        return None if self.maths is None else (self.maths.bits, self.maths.interactions)

    def score(self, chunk: Chunk, sides: Sides | None) -> FloatArray:
        """pi over every offered action of the chunk's events, laid flat as the chunk's; ``sides``:
        the actions' sides of phi of this scorer's featurizer (theta and learner)."""
        kind, sizes = self.spec.kind, chunk.sizes
        if kind == "logging":
            assert chunk.served is not None
            return chunk.served
        if kind == "uniform":
            k_allowed = np.add.reduceat(chunk.allowed, chunk.offsets[:-1])
            out: FloatArray = chunk.allowed / np.repeat(k_allowed, sizes)
            return out
        if kind == "baseline":  # all mass on each event's first action not excluded
            allowed_at = np.flatnonzero(chunk.allowed)
            first = np.zeros(len(chunk.allowed))
            first[allowed_at[np.searchsorted(allowed_at, chunk.offsets[:-1])]] = 1.0
            return first
        assert sides is not None and self.theta is not None and self.maths is not None
        if kind == "theta":  # a fixed theta: the scores of events alike at once, then the softmaxes
            z = np.empty(int(chunk.offsets[-1]))
            for members in chunk.by_shape_and_actions():
                one = int(members[0])  # the group's shape and action set are those of any member
                side = sides.get(
                    chunk.contexts[one].shape, chunk.contexts[one].shape_index, chunk.action_sets[one]
                )
                width = int(chunk.context_offsets[one + 1] - chunk.context_offsets[one])
                at = chunk.context_offsets[members][:, None] + np.arange(width)
                hashes, values = np.take(chunk.context_hashes, at), np.take(chunk.context_values, at)
                rows = self.featurizer.rows_alike(hashes, values, side)
                k = int(sizes[one])
                z[(chunk.offsets[members][:, None] + np.arange(k)).ravel()] = ranking.scores(self.theta, rows)
            return ranking.served_flat(z, chunk.offsets, chunk.allowed, self.maths.exploration)
        pis = []  # a learner: each event by the theta of the events before it
        for i in range(chunk.n):
            lo, hi = int(chunk.offsets[i]), int(chunk.offsets[i + 1])
            context = chunk.contexts[i]
            side = sides.get(context.shape, context.shape_index, chunk.action_sets[i])
            rows = self.featurizer.rows_with(chunk.context_of(i), side)
            allowed = chunk.allowed[lo:hi]
            z = ranking.scores(self.theta, rows)
            pis.append(ranking.served_flat(z, np.array([0, hi - lo]), allowed, self.maths.exploration))
            floor = ranking.shared_floor(self.maths.exploration, int(allowed.sum()))
            with contextlib.suppress(FloatingPointError):  # as the loop does: that event is not learned from
                self.baseline = learning.learn(
                    self.maths, self.theta, self.baseline, rows, allowed, int(chunk.chosen[i]) - lo, floor,
                    float(chunk.rewards[i]),
                )  # fmt: skip
        return np.concatenate(pis)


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


YOUNG_COLLECTIONS_EVERY = 100_000
"""Allocations between the cyclic collector's runs on the youngest generation while an evaluation
runs (CPython's default: 700). An event makes about thirty short-lived containers (its parsed
JSON, its row), none in a cycle, so at the default the collector ran every twenty-odd events: an
evaluation of 100,000 through the worker took 3.4-3.5 s of CPU at the default, 2.6-2.8 s at 7,000,
2.0-2.4 s at 50,000 (runs alternated, 2026-12-24, load 17-21).
Reference counting frees them either way; service/gc_tuning.py does the same for `pgs serve`."""
_collections_lock = threading.Lock()
_collections_users = 0
_collections_before: tuple[int, ...] = ()


@contextlib.contextmanager
def _fewer_young_collections() -> Iterator[None]:
    """The collector's first threshold at YOUNG_COLLECTIONS_EVERY while any evaluation of this
    process runs (process-wide: the first one in raises it, the last one out puts it back)."""
    global _collections_users, _collections_before
    with _collections_lock:
        if _collections_users == 0:
            _collections_before = gc.get_threshold()
            gc.set_threshold(max(YOUNG_COLLECTIONS_EVERY, _collections_before[0]), *_collections_before[1:])
        _collections_users += 1
    try:
        yield
    finally:
        with _collections_lock:
            _collections_users -= 1
            if _collections_users == 0:
                gc.set_threshold(*_collections_before)


@_fewer_young_collections()
def evaluate_events(
    events: Iterable[LoggedEvent] | Iterable[LoggedRow],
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

    ``events`` (all `LoggedEvent`s, or all the log's rows: `LoggedRow`) is read once, in order,
    ``chunk`` at a time; ``progress`` and ``should_stop`` are the engine's (the decisions of both
    passes; EvaluationCancelled between two chunks). The same seed gives the same result whatever
    ``chunk`` (to rounding)."""
    s = settings
    scorers = [Scorer(spec) for spec in specs]
    sides = {k: Sides.of(sc.featurizer) for sc in scorers if (k := sc.key()) is not None}
    reader = EventReader(start, SUMMARY_WINDOW, served=any(spec.kind == "logging" for spec in specs))
    model = CrossFittedRidge((1,), (1 << s.context_bits) + 1, folds=s.folds, ridge=s.ridge, max_joint=1)
    ticker = Ticker(progress, should_stop, None)
    n = skipped = 0
    reward_sum = 0.0
    with tempfile.TemporaryDirectory(prefix="pgs-personalizer-evaluation-") as directory:
        spool = ArraySpool(directory)
        it = iter(events)
        while True:  # pass 1
            ticker.check()
            taken: list[Any] = list(islice(it, chunk))
            if not taken:
                break
            batch = EventRows.of(taken) if isinstance(taken[0], LoggedEvent) else EventRows.of_rows(taken)
            parsed, unread = reader.chunk(batch)
            skipped += unread
            if parsed is not None:
                arrays = _pass_one(parsed, scorers, sides, reader, model, n, s.context_bits)
                spool.write(arrays)
                reward_sum += float(arrays[1].sum())
                n += parsed.n
            ticker.tick(len(batch) - unread)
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
        "learned": {sc.spec.name: sc.learned() for sc in scorers if sc.spec.kind == "learner"},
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
    chunk: Chunk,
    scorers: list[Scorer],
    sides: dict[Key, Sides],
    reader: EventReader,
    model: CrossFittedRidge,
    start: int,
    context_bits: int,
) -> list[NDArray[Any]]:
    """Scores a chunk, adds it to the reward model, and returns what pass 2 reads of it."""
    pi = np.stack([sc.score(chunk, sides[k] if (k := sc.key()) is not None else None) for sc in scorers])
    x = chunk.context_columns(context_bits)
    model.reserve(len(reader.ids))
    model.accumulate(start, x, chunk.groups[chunk.chosen][:, None], chunk.rewards)
    return [x, chunk.rewards, chunk.probability, chunk.day, chunk.offsets, chunk.groups, chunk.chosen, pi]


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
    "CHUNK", "DAY_SUMS", "SUMMARY_WINDOW", "CandidateSpec", "LoggedEvent", "LoggedRow", "evaluate_events",
    "ips_summary",
]  # fmt: skip
