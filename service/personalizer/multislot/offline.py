"""Offline evaluation of multi-slot logs: the first slot, and every slot.

An evaluation's window may hold multi-slot events (personalizer_slot_events). They are reported
beside the single-slot `policyResults`, under `multiSlot`, two ways, for the same candidates:

* `firstSlot`: each event's first slot as a single-slot event (its context, its features and its
  id as context features, its excluded actions, the distribution it was served from, its reward),
  scored by the single-slot engine (service/personalizer/offline.py: IPS, SNIPS and DR with its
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
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from datetime import datetime
from typing import Any

import numpy as np

from service.evaluation.engine import EvaluationSettings
from service.evaluation.estimators import BootstrapSums, bootstrap_block, ips, percentile_interval, snips
from service.personalizer import learning
from service.personalizer.multislot import sampling
from service.personalizer.offline import SETTINGS, CandidateSpec, LoggedEvent, evaluate_events
from service.rl import ranking
from service.rl.hashing import FeatureError, HashedFeatures, flatten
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


class _SlotScorer:
    """A candidate's probability of each logged slot's action, event by event in time order."""

    def __init__(self, spec: CandidateSpec) -> None:
        self.spec = spec
        self.maths = spec.maths() if spec.kind in ("theta", "learner") else None
        self.theta: FloatArray | None = None
        self.baseline = 0.0
        if self.maths is not None:
            self.featurizer = sampling.slot_featurizer(self.maths)
            self.theta = np.zeros(1 << self.maths.bits)
            if spec.kind == "theta" and spec.theta is not None:
                self.theta[np.asarray(spec.theta["indices"], dtype=np.int64)] = spec.theta["values"]

    def weights(
        self, event: LoggedSlotEvent, hashed: tuple[HashedFeatures, list[HashedFeatures], list[str]]
    ) -> list[float]:
        """``w_{t,j}`` of each slot (0 for an empty one), learning afterwards when a learner."""
        out = []
        ids = hashed[2]
        for slot, reward in zip(event.slots, event.rewards, strict=True):
            if slot["chosen"] is None or reward is None:
                out.append(0.0)
                continue
            chosen, mu = int(slot["chosen"]), float(slot["probability"])
            allowed = sampling.allowed_mask(slot, len(ids))
            kind = self.spec.kind
            if kind == "logging":
                pi = mu
            elif kind == "baseline":
                pi = 1.0 if ids[chosen] == slot["baseline"] else 0.0
            elif kind == "uniform":
                pi = 1.0 / int(allowed.sum())
            else:
                assert self.maths is not None and self.theta is not None
                rows = sampling.slot_rows(self.featurizer, hashed[0], hashed[1], ids, slot)
                z = ranking.scores(self.theta, rows)
                served = ranking.served_flat(z, np.array([0, len(ids)]), allowed, self.maths.exploration)
                pi = float(served[chosen])
                if kind == "learner":
                    floor = ranking.shared_floor(self.maths.exploration, int(allowed.sum()))
                    with contextlib.suppress(FloatingPointError):  # as the loop does: not learned from
                        self.baseline = learning.learn(
                            self.maths, self.theta, self.baseline, rows, allowed, chosen, floor, float(reward)
                        )
            out.append(pi / mu)
        return out


def evaluate_slot_events(
    events: Iterable[LoggedSlotEvent],
    specs: Sequence[CandidateSpec],
    *,
    seed: int,
    start: datetime,
    end: datetime,
    settings: EvaluationSettings = SETTINGS,
) -> dict[str, Any]:
    """`multiSlot` of an evaluation: `firstSlot` (the single-slot engine's `policyResults` of the
    first slots) and `allSlots` (each candidate's per-slot cumulative estimate)."""
    logged = list(events)  # at most the evaluation's MAX_SLOT_EVENTS, each a few kB
    first = evaluate_events(
        [f for e in logged if (f := e.first_slot()) is not None], specs, seed=seed, start=start, end=end,
        settings=settings,
    )  # fmt: skip
    scorers = [_SlotScorer(spec) for spec in specs]
    positions = max((len(e.slots) for e in logged), default=0)
    n = skipped = 0
    columns = 2 * positions
    boot = BootstrapSums(settings.replicates, columns * len(specs), bootstrap_block(max(len(logged), 1)))
    sums = np.zeros((len(specs), columns))
    rows = []
    for event in logged:
        try:
            hashed = (
                HashedFeatures.of(flatten(event.context)),
                [HashedFeatures.of(flatten(a["features"])) for a in event.actions],
                [str(a["id"]) for a in event.actions],
            )
        except FeatureError:
            skipped += 1
            continue
        row = np.zeros((len(specs), columns))
        rewards = np.array([0.0 if r is None else r for r in event.rewards])
        for j, scorer in enumerate(scorers):
            w = np.cumprod(scorer.weights(event, hashed))  # W_{t,j}: the slots before weigh in
            row[j, 0 : 2 * len(w) : 2] = w * rewards
            row[j, 1 : 2 * len(w) : 2] = w
        rows.append(row.reshape(-1))
        sums += row
        n += 1
    if rows:
        boot.add(seed, 0, np.array(rows))
    results = []
    for j, spec in enumerate(specs):
        wr, w = sums[j, 0::2], sums[j, 1::2]
        rep = boot.sums[:, j * columns : (j + 1) * columns]
        point = {"ips": _total(ips, wr, float(n)), "snips": _total(snips, wr, w)}
        reps = {  # per replicate, summed over the slots its events reached (as the point estimate)
            "ips": np.nansum(np.asarray(ips(rep[:, 0::2], boot.counts[:, None])), axis=1),
            "snips": np.nansum(np.asarray(snips(rep[:, 0::2], rep[:, 1::2])), axis=1),
        }
        estimates = {}
        for name in ESTIMATORS:
            low, high = (
                percentile_interval(np.asarray(reps[name]), settings.confidence)
                if n
                else (math.nan, math.nan)
            )
            estimates[name] = None if not math.isfinite(point[name]) else {
                "estimate": point[name], "low": _finite(low), "high": _finite(high),
            }  # fmt: skip
        results.append({
            "name": spec.name, "policySource": spec.source, "estimates": estimates,
            "perSlot": [float(ips(wr[p], float(n))) if n else None for p in range(positions)],
        })  # fmt: skip
    return {
        "events": len(logged),
        "firstSlot": {k: first[k] for k in ("events", "skippedEvents", "observedMean", "policyResults")},
        "allSlots": {
            "events": n,
            "skippedEvents": skipped,
            "slots": positions,
            "observedMean": float(sum(sum(r for r in e.rewards if r is not None) for e in logged) / n)
            if n
            else None,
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
        },
    }


def _total(estimator: Any, wr: FloatArray, denominators: Any) -> float:
    """The sum over slots of `estimator` of each slot (a slot nobody reached adds nothing)."""
    values = np.asarray(
        estimator(wr, denominators if np.ndim(denominators) else np.full(wr.shape, denominators))
    )
    finite = values[np.isfinite(values)]
    return float(finite.sum()) if finite.size or not wr.size else math.nan


def _finite(x: float) -> float | None:
    return x if math.isfinite(x) else None
