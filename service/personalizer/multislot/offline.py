"""Offline evaluation of multi-slot logs: the first slot, and every slot.

An evaluation's window may hold multi-slot events (personalizer_slot_events). They are reported
beside the single-slot `policyResults`, under `multiSlot`, two ways, for the same candidates:

* `firstSlot`: each event's first slot as a single-slot event (its context, its features and its
  id as context features, its excluded actions, the distribution it was served from, its reward),
  scored by the single-slot adapter (service/personalizer/offline.py: IPS, SNIPS and DR with its
  reward model and bootstrap intervals, Personalizer's summaries). That is what Personalizer's
  preview evaluated. A candidate that scores with theta scores the slot's context through the
  single-slot feature map, which does not cross the slot's id into the interactions: the estimate
  is right for that policy, which is not quite the multi-slot one that served.
* `allSlots`: the per-slot estimator of conditional contextual bandits (the slates' cumulative
  one): with ``w_{t,j} = pi_j(a_{t,j}) / mu_{t,j}`` the candidate's probability of the logged
  action of slot ``j`` (among the actions that slot was sampled from: not excluded for it, not
  taken by the logged slots before it) over the logged one, and ``W_{t,j} = prod_{i <= j} w_{t,i}``,
  a candidate's value is the sum over slots ``sum_j (1/n) sum_t W_{t,j} r_{t,j}`` (IPS) or
  ``sum_j sum_t W_{t,j} r_{t,j} / sum_t W_{t,j}`` (SNIPS), each slot weighted by the slots before
  it, since a slot's reward was earned after those choices; intervals are the engine's Poisson
  bootstrap (service/evaluation/estimators.py) over events. Candidates score each slot with the
  multi-slot feature map (sampling.py). A learner learns as the loop would: each slot of each event
  in time order, after being scored.

Both read the window once, in chunks, with memory flat in its size (as the single-slot adapter):
a chunk of CHUNK events is scored for `allSlots` (a fixed theta's distributions of all the chunk's
slots in one numpy call per shape, a learner slot by slot) and its weights ``W`` and rewards are
spilled to disk (service/evaluation/spool.py); its first slots go on to the single-slot adapter,
which reads them as they come. Once the window is read, its size fixes the bootstrap's unit
(`bootstrap_block`), and the spilled chunks are replayed into the sums and the bootstrap. (Until
2026-12-25 the whole window was held in memory, and an evaluation read only its first 100,000
multi-slot events.)
"""

from __future__ import annotations

import contextlib
import math
import tempfile
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from datetime import datetime
from itertools import islice
from typing import Any

import numpy as np

from service.evaluation.engine import EvaluationSettings, Interval
from service.evaluation.estimators import BootstrapSums, bootstrap_block, ips, percentile_interval, snips
from service.evaluation.spool import ArraySpool
from service.personalizer import learning
from service.personalizer.multislot import sampling
from service.personalizer.offline import (
    CHUNK,
    SETTINGS,
    CandidateSpec,
    Key,
    LoggedEvent,
    Scorer,
    evaluate_events,
)
from service.rl import ranking
from service.rl.hashing import FeatureError, HashedFeatures, SparseRows, flatten
from service.rl.policy import FloatArray

ESTIMATORS = ("ips", "snips")


@dataclass(frozen=True)
class LoggedSlotEvent:
    """A multi-slot event whose every filled slot was learned from: as logged, with its rewards."""

    created_at: datetime
    context: list[dict[str, Any]]
    actions: list[dict[str, Any]]
    slots: list[dict[str, Any]]  # as logged (sampling.SlotServed.stored and the request's slot)
    rewards: list[float | None]  # each slot's applied reward (None: an empty slot)

    def first_slot(self) -> LoggedEvent | None:
        slot, reward = self.slots[0], self.rewards[0]
        if slot["chosen"] is None or reward is None:
            return None
        ids = [str(a["id"]) for a in self.actions]
        return LoggedEvent(
            created_at=self.created_at,
            context=[*self.context, *slot["features"], {sampling.SLOT_NAMESPACE: {"id": slot["id"]}}],
            actions=self.actions,
            excluded=list(slot["excluded"]),
            ranking=[{"id": i, "probability": p} for i, p in zip(ids, slot["probabilities"], strict=True)],
            chosen=int(slot["chosen"]),
            probability=float(slot["probability"]),
            reward=float(reward),
        )


@dataclass
class _Slots:
    """The filled slots of a chunk's readable events, laid flat in time order (event, then slot):
    slot ``s``'s actions are ``offsets[s]:offsets[s + 1]`` of ``allowed``."""

    events: list[tuple[HashedFeatures, list[HashedFeatures], list[str]]]  # each readable event's
    read: list[int]  # the readable events' indices among the chunk's
    slots: list[tuple[int, dict[str, Any]]]  # (its event, the slot as logged)
    position: list[int]
    offsets: list[int]
    allowed: list[bool]
    chosen: list[int]  # among the event's actions
    mu: list[float]
    reward: list[float]
    baseline: list[float]  # 1.0 where the logged action is the slot's baseline

    def rows(self, featurizer: Any) -> list[SparseRows]:
        """phi of each slot by ``featurizer`` (the multi-slot map of a candidate's settings)."""
        return [sampling.slot_rows(featurizer, *self.events[e], slot) for e, slot in self.slots]


def _slots_of(events: Sequence[LoggedSlotEvent]) -> _Slots:
    """The filled slots of the events whose features can be read (an event with a FeatureError is
    skipped)."""
    out = _Slots([], [], [], [], [0], [], [], [], [], [])
    for i, event in enumerate(events):
        try:
            hashed = (
                HashedFeatures.of(flatten(event.context)),
                [HashedFeatures.of(flatten(a["features"])) for a in event.actions],
                [str(a["id"]) for a in event.actions],
            )
        except FeatureError:
            continue
        e = len(out.events)
        out.events.append(hashed)
        out.read.append(i)
        ids = hashed[2]
        for position, (slot, reward) in enumerate(zip(event.slots, event.rewards, strict=True)):
            if slot["chosen"] is None or reward is None:
                continue
            chosen = int(slot["chosen"])
            out.slots.append((e, slot))
            out.position.append(position)
            out.offsets.append(out.offsets[-1] + len(ids))
            out.allowed.extend(sampling.allowed_mask(slot, len(ids)).tolist())
            out.chosen.append(chosen)
            out.mu.append(float(slot["probability"]))
            out.reward.append(float(reward))
            out.baseline.append(1.0 if ids[chosen] == slot["baseline"] else 0.0)
    return out


class _SlotScorer(Scorer):
    """A candidate's probability of each logged slot's action, slot by slot in time order: the
    single-slot scorer's state (theta, a learner's baseline) with the multi-slot feature map."""

    def __init__(self, spec: CandidateSpec) -> None:
        super().__init__(spec)
        if self.maths is not None:
            self.featurizer = sampling.slot_featurizer(self.maths)

    def probabilities(self, slots: _Slots, rows: list[SparseRows] | None) -> FloatArray:
        """``pi_j(a_{t,j})`` of each filled slot (``rows``: their phi, for theta and learner),
        learning after each slot when a learner."""
        kind = self.spec.kind
        if not slots.mu:
            return np.zeros(0)
        if kind == "logging":
            return np.array(slots.mu)
        if kind == "baseline":
            return np.array(slots.baseline)
        offsets, allowed = np.array(slots.offsets, dtype=np.int64), np.array(slots.allowed, dtype=np.bool_)
        if kind == "uniform":
            return 1.0 / np.add.reduceat(allowed, offsets[:-1]).astype(np.float64)
        assert rows is not None and self.maths is not None and self.theta is not None
        chosen = offsets[:-1] + np.array(slots.chosen, dtype=np.int64)
        if kind == "theta":  # a fixed theta: every slot's distribution at once
            z = np.concatenate([ranking.scores(self.theta, r) for r in rows]) if rows else np.zeros(0)
            return ranking.served_flat(z, offsets, allowed, self.maths.exploration)[chosen]
        out = np.empty(len(rows))
        for s, r in enumerate(rows):
            lo, hi = int(offsets[s]), int(offsets[s + 1])
            mask = allowed[lo:hi]
            served = ranking.served_flat(ranking.scores(self.theta, r), np.array([0, hi - lo]), mask,
                                         self.maths.exploration)  # fmt: skip
            out[s] = served[slots.chosen[s]]
            floor = ranking.shared_floor(self.maths.exploration, int(mask.sum()))
            with contextlib.suppress(FloatingPointError):  # as the loop does: not learned from
                self.baseline = learning.learn(
                    self.maths, self.theta, self.baseline, r, mask, slots.chosen[s], floor, slots.reward[s]
                )
        return out


class _AllSlots:
    """`allSlots` over a stream of events: pass 1 (`first_slots`) scores and spills each chunk,
    pass 2 (`report`) replays them into the sums and the bootstrap."""

    def __init__(self, specs: Sequence[CandidateSpec], spool: ArraySpool) -> None:
        self.specs, self.spool = specs, spool
        self.scorers = [_SlotScorer(spec) for spec in specs]
        self.events = self.kept = self.positions = 0
        self.reward_total = 0.0

    def first_slots(self, events: Iterable[LoggedSlotEvent], chunk: int) -> Iterator[LoggedEvent]:
        """Pass 1, a chunk at a time; yields the first slots of the events read, in order."""
        it = iter(events)
        while taken := list(islice(it, chunk)):
            self._score(taken)
            yield from (f for e in taken if (f := e.first_slot()) is not None)

    def _score(self, taken: list[LoggedSlotEvent]) -> None:
        self.events += len(taken)
        slots = _slots_of(taken)
        # The readable events' rewards only: observedMean divides by their number (until 2026-12-25
        # the skipped events' rewards were in the sum too).
        for i in slots.read:
            self.reward_total += sum(r for r in taken[i].rewards if r is not None)
        kept = len(slots.events)
        width = max(len(e.slots) for e in taken)  # of every event read, readable or not (as before)
        self.positions = max(self.positions, width)
        shared: dict[Key, list[SparseRows]] = {}
        w = np.zeros((kept, len(self.scorers), width))  # 0: an empty slot, and after the last
        rewards = np.zeros((kept, width))
        at = (np.array([e for e, _ in slots.slots], dtype=np.int64), np.array(slots.position, dtype=np.int64))
        rewards[at] = slots.reward
        mu = np.array(slots.mu)
        for j, scorer in enumerate(self.scorers):
            key = scorer.key()
            if key is not None and key not in shared:
                shared[key] = slots.rows(scorer.featurizer)
            w[at[0], j, at[1]] = scorer.probabilities(slots, None if key is None else shared[key]) / mu
        self.kept += kept
        self.spool.write([np.cumprod(w, axis=2), rewards])  # W_{t,j}: the slots before weigh in

    def report(self, seed: int, settings: EvaluationSettings) -> dict[str, Any]:
        """Pass 2 and the `allSlots` answer."""
        specs, n, positions = self.specs, self.kept, self.positions
        columns = 2 * positions
        boot = BootstrapSums(settings.replicates, columns * len(specs), bootstrap_block(max(self.events, 1)))
        sums = np.zeros((len(specs), columns))
        start = 0
        for w, rewards in self.spool.replay():
            values = np.zeros((w.shape[0], len(specs), columns))
            width = w.shape[2]
            values[:, :, 0 : 2 * width : 2] = w * rewards[:, None, :]
            values[:, :, 1 : 2 * width : 2] = w
            for row in values:  # event by event, as the sums have always been added
                sums += row
            boot.add(seed, start, values.reshape(w.shape[0], len(specs) * columns))
            start += w.shape[0]
        results = []
        for j, spec in enumerate(specs):
            wr, w_sums = sums[j, 0::2], sums[j, 1::2]
            rep = boot.sums[:, j * columns : (j + 1) * columns]
            point = {"ips": _total(ips, wr, float(n)), "snips": _total(snips, wr, w_sums)}
            reps: dict[str, FloatArray] = {  # per replicate, summed over the slots its events reached
                "ips": np.nansum(np.asarray(ips(rep[:, 0::2], boot.counts[:, None])), axis=1),
                "snips": np.nansum(np.asarray(snips(rep[:, 0::2], rep[:, 1::2])), axis=1),
            }
            nothing = (math.nan, math.nan)
            estimates = {
                name: Interval(
                    point[name], *(percentile_interval(reps[name], settings.confidence) if n else nothing)
                ).to_json()
                for name in ESTIMATORS
            }
            results.append({
                "name": spec.name, "policySource": spec.source, "estimates": estimates,
                "perSlot": [float(ips(wr[p], float(n))) if n else None for p in range(positions)],
            })  # fmt: skip
        return {
            "events": n,
            "skippedEvents": self.events - n,
            "slots": positions,
            "observedMean": float(self.reward_total / n) if n else None,
            "policyResults": results,
            "method": {
                "estimators": list(ESTIMATORS),
                "weights": "per slot, the product of the candidate-to-logged ratios of that slot and the "
                "slots before it",
                "bootstrap": "poisson",
                "replicates": settings.replicates,
                "confidence": settings.confidence,
                "seed": seed,
            },
        }


def evaluate_slot_events(
    events: Iterable[LoggedSlotEvent],
    specs: Sequence[CandidateSpec],
    *,
    seed: int,
    start: datetime,
    end: datetime,
    chunk: int = CHUNK,
    settings: EvaluationSettings = SETTINGS,
) -> dict[str, Any]:
    """`multiSlot` of an evaluation: `firstSlot` (the single-slot adapter's `policyResults` of the
    first slots) and `allSlots` (each candidate's per-slot cumulative estimate). ``events`` is
    read once, in order, ``chunk`` at a time; the same seed gives the same result whatever
    ``chunk`` (to rounding)."""
    with tempfile.TemporaryDirectory(prefix="pgs-slot-evaluation-") as directory:
        all_slots = _AllSlots(specs, ArraySpool(directory))
        first = evaluate_events(
            all_slots.first_slots(events, chunk), specs, seed=seed, start=start, end=end, chunk=chunk,
            settings=settings,
        )  # fmt: skip
        every = all_slots.report(seed, settings)
    return {
        "events": all_slots.events,
        "firstSlot": {k: first[k] for k in ("events", "skippedEvents", "observedMean", "policyResults")},
        "allSlots": every,
    }


def _total(estimator: Any, wr: FloatArray, denominators: Any) -> float:
    """The sum over slots of `estimator` of each slot (a slot nobody reached adds nothing)."""
    values = np.asarray(
        estimator(wr, denominators if np.ndim(denominators) else np.full(wr.shape, denominators))
    )
    finite = values[np.isfinite(values)]
    return float(finite.sum()) if finite.size or not wr.size else math.nan
