"""Offline evaluation of a multi-slot log: the first slot with the single-slot estimators, and every
slot with the per-slot cumulative-importance estimator, both against direct computations."""

from __future__ import annotations

import math
from datetime import timedelta
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.db import utcnow
from service.personalizer.multislot.offline import evaluate_slot_events
from service.personalizer.service import Personalizer
from tests.personalizer.conftest import BASE, run_one
from tests.personalizer.multislot_helpers import BEST, READERS, SLOTS, V11, reader_body, slot_events
from tests.personalizer.multislot_log import END, SPECS, START, varied_slot_log

ROUNDS = 160


def _iso(seconds_from_now: float) -> str:
    return (utcnow() + timedelta(seconds=seconds_from_now)).isoformat().replace("+00:00", "Z")


def _simulate(client: TestClient) -> None:
    rng = np.random.default_rng(3)
    for t in range(ROUNDS):
        reader = READERS[int(rng.integers(len(READERS)))]
        answer = client.post(f"{V11}/multislot/rank", json=reader_body(reader, f"off-{t}")).json()
        served = {s["id"]: s["rewardActionId"] for s in answer["slots"]}
        reward = [{"slotId": s, "value": float(served[s] == BEST[reader][k])} for k, s in enumerate(SLOTS)]
        assert (
            client.post(f"{V11}/multislot/events/off-{t}/reward", json={"reward": reward}).status_code == 204
        )


def _direct(loops: Personalizer, pi: Any) -> tuple[float, float]:
    """IPS of the first slot, and of all slots with cumulative weights, of the candidate whose
    probability of slot j's logged action is pi(event, slot)."""
    first, total = [], []
    for event in slot_events(loops).values():
        w, value = 1.0, 0.0
        for j, (slot, state) in enumerate(zip(event.slots, event.rewards, strict=True)):
            w *= pi(event, slot) / slot["probability"]
            value += w * state["applied"]
            if j == 0:
                first.append(w * state["applied"])
        total.append(value)
    return float(np.mean(first)), float(np.mean(total))


@pytest.mark.slow  # a multi-slot log learned through the service: about 3 s
def test_a_multi_slot_log_is_evaluated_on_its_first_slot_and_on_all_its_slots(
    client: TestClient, loops: Personalizer
) -> None:
    _simulate(client)
    created = client.post(
        f"{BASE}/evaluations",
        json={"name": "slots", "startTime": _iso(-3600), "endTime": _iso(3600), "policies": []},
    ).json()
    assert run_one(loops) == created["id"]
    done = client.get(f"{BASE}/evaluations/{created['id']}").json()
    assert done["status"] == "completed" and done["events"] == 0  # no single-slot event in the window
    report = done["multiSlot"]
    assert report["events"] == ROUNDS
    first = {p["name"]: p for p in report["firstSlot"]["policyResults"]}
    every = {p["name"]: p for p in report["allSlots"]["policyResults"]}
    assert report["allSlots"]["slots"] == 3 and report["firstSlot"]["events"] == ROUNDS

    online_first, online_all = _direct(loops, lambda e, s: s["probability"])
    assert first["Online policy"]["estimates"]["ips"]["estimate"] == pytest.approx(online_first)
    assert every["Online policy"]["estimates"]["ips"]["estimate"] == pytest.approx(online_all)
    assert every["Online policy"]["estimates"]["snips"]["estimate"] == pytest.approx(online_all)
    assert report["allSlots"]["observedMean"] == pytest.approx(online_all)

    random_first, random_all = _direct(loops, lambda e, s: 1 / len(s["allowed"]))
    assert first["Random"]["estimates"]["ips"]["estimate"] == pytest.approx(random_first)
    assert every["Random"]["estimates"]["ips"]["estimate"] == pytest.approx(random_all)

    def baseline(event: Any, slot: dict[str, Any]) -> float:
        return float(event.actions[slot["chosen"]]["id"] == slot["baseline"])

    _, baseline_all = _direct(loops, baseline)
    assert every["Baseline"]["estimates"]["ips"]["estimate"] == pytest.approx(baseline_all)

    for result in every.values():
        ips = result["estimates"]["ips"]
        assert ips["low"] <= ips["estimate"] <= ips["high"]
        assert len(result["perSlot"]) == 3
        assert sum(result["perSlot"]) == pytest.approx(ips["estimate"])
    # The loop learned each reader's article per slot: its model is estimated far above uniform.
    model, uniform = every["Current model"]["estimates"], every["Random"]["estimates"]
    assert model["snips"]["estimate"] > uniform["snips"]["estimate"] + 0.5
    assert math.isfinite(first["Current model"]["estimates"]["dr"]["estimate"])


def test_an_evaluation_of_a_single_slot_log_has_no_multi_slot_report(
    client: TestClient, loops: Personalizer
) -> None:
    body = {"actions": [{"id": "x", "features": []}, {"id": "y", "features": []}], "eventId": "one"}
    assert client.post(f"{BASE}/rank", json=body).status_code == 201
    assert client.post(f"{BASE}/events/one/reward", json={"value": 1.0}).status_code == 204
    created = client.post(
        f"{BASE}/evaluations",
        json={"name": "single", "startTime": _iso(-60), "endTime": _iso(60), "policies": []},
    ).json()
    assert run_one(loops) == created["id"]
    assert "multiSlot" not in client.get(f"{BASE}/evaluations/{created['id']}").json()


def test_all_slots_observed_mean_is_the_mean_reward_of_the_readable_events_only() -> None:
    """A skipped event (its context unreadable) adds neither to the count nor to the rewards'
    sum (until 2026-12-25 its rewards were summed and divided by the readable events' count)."""
    events = varied_slot_log(300)
    readable = [e for e in events if not math.isnan(e.context[0]["user"]["age"])]
    assert 0 < len(readable) < len(events)  # the log has unreadable events (a NaN in the context)
    every = evaluate_slot_events(iter(events), SPECS[:3], seed=1, start=START, end=END)["allSlots"]
    assert every["events"] == len(readable) and every["skippedEvents"] == len(events) - len(readable)
    rewards = [sum(r for r in e.rewards if r is not None) for e in readable]
    assert every["observedMean"] == pytest.approx(sum(rewards) / len(readable), rel=1e-12)
