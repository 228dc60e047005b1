"""A varied multi-slot log for the offline evaluation's tests: one to four slots over three to six
actions, exclusions, slots left empty (all their actions taken or excluded), days apart, events
whose context cannot be read (a non-finite number: skipped), and the candidates of every kind."""

from __future__ import annotations

from datetime import UTC, datetime, timedelta
from typing import Any

import numpy as np

from service.personalizer.multislot.offline import LoggedSlotEvent
from service.personalizer.offline import CandidateSpec

START = datetime(2026, 5, 1, tzinfo=UTC)
END = START + timedelta(days=4)
SETTINGS = {"bits": 10, "interactions": [["*", "*"]], "epsilon": 0.2}
SPECS = [
    CandidateSpec("Online policy", "", "Online", "logging"),
    CandidateSpec("Baseline", "", "Baseline", "baseline"),
    CandidateSpec("Random", "", "Random", "uniform"),
    CandidateSpec(
        "Current model", "", "CurrentModel", "theta", settings=SETTINGS,
        theta={"indices": [1, 77, 300, 512, 1000], "values": [0.8, -0.5, 1.2, 0.3, -0.9]},
    ),
    CandidateSpec("fast", "", "Custom", "learner", settings={**SETTINGS, "learning_rate": 1.0}),
    CandidateSpec(
        "narrow", "", "Custom", "learner",
        settings={"bits": 8, "interactions": [], "epsilon": 0.1, "learning_rate": 0.3,
                  "objective": "log_probability", "baseline_kind": "mean", "baseline_rate": 0.1},
    ),
]  # fmt: skip
ARTICLES = ("a", "b", "c", "d", "e", "f")
SLOT_IDS = ("hero", "side", "foot", "aside")


def varied_slot_log(n: int, seed: int = 5) -> list[LoggedSlotEvent]:
    """``n`` events in time order over the four days of [START, END)."""
    rng = np.random.default_rng(seed)
    out = []
    for t in range(n):
        k = int(rng.integers(3, 7))
        ids = list(ARTICLES[:k])
        actions = [
            {"id": a, "features": [{"topic": a}, {"size": {"n": float(j + 1)}}]} for j, a in enumerate(ids)
        ]
        kind = ["sports", "news", "food"][int(rng.integers(3))]
        age = float("nan") if t % 97 == 13 else round(float(rng.random()), 3)
        context: list[dict[str, Any]] = [{"user": {"kind": kind, "age": age}}]
        taken: set[int] = set()
        slots: list[dict[str, Any]] = []
        rewards: list[float | None] = []
        for position in range(int(rng.integers(1, 5))):
            excluded = [a for a in ids if rng.random() < 0.2]
            allowed = [j for j, a in enumerate(ids) if a not in excluded and j not in taken]
            slot: dict[str, Any] = {
                "id": SLOT_IDS[position], "features": [{"place": {"rank": float(position + 1)}}],
                "excluded": excluded, "baseline": ids[position % k],
            }  # fmt: skip
            if not allowed or (position == 0 and t % 41 == 7):  # empty (the first one, now and then, too)
                slot.update(chosen=None, probability=0.0, probabilities=[0.0] * k, minProbability=0.0,
                            allowed=[], policyChoice=None)  # fmt: skip
                slots.append(slot)
                rewards.append(None)
                continue
            z = rng.normal(size=len(allowed))
            p = 0.8 * np.exp(z) / np.exp(z).sum() + 0.2 / len(allowed)
            pick = int(rng.choice(len(allowed), p=p / p.sum()))
            probabilities = [0.0] * k
            for j, q in zip(allowed, p / p.sum(), strict=True):
                probabilities[j] = float(q)
            chosen = allowed[pick]
            taken.add(chosen)
            slot.update(
                chosen=chosen, probability=probabilities[chosen], probabilities=probabilities,
                minProbability=0.2 / len(allowed), allowed=allowed, policyChoice=allowed[int(np.argmax(p))],
            )  # fmt: skip
            slots.append(slot)
            best = {"sports": "a", "news": "b", "food": "c"}[kind]
            rewards.append(float(ids[chosen] == best) + round(0.1 * float(rng.normal()), 4))
        out.append(
            LoggedSlotEvent(
                created_at=START + timedelta(seconds=t * 4 * 86_400 / n),
                context=context,
                actions=actions,
                slots=slots,
                rewards=rewards,
            )
        )
    return out
