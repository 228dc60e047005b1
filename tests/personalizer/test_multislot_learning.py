"""Learning through the multi-slot API over HTTP: three slots whose best article depends on the
reader and on the slot together, learned to well above uniform."""

from __future__ import annotations

import numpy as np
import pytest
from fastapi.testclient import TestClient

from tests.personalizer.multislot_helpers import SHAPES

READERS = ("sports", "news", "food")
ARTICLES = ("basketball", "election", "recipe", "gadget", "travel", "movies")
SLOTS = ("hero", "side", "foot")
# Hidden from the loop: each reader's best article per slot. No slot and no reader has one best
# article for all of them (hero's is sports' basketball but news' election...), so it takes the
# reader and the slot together: the slot crossed into the interactions.
BEST = {
    "sports": ("basketball", "travel", "movies"),
    "news": ("election", "basketball", "gadget"),
    "food": ("recipe", "movies", "travel"),
}
ACTIONS = [{"id": a, "features": [{"topic": a}]} for a in ARTICLES]
BASELINES = ("gadget", "travel", "movies")
ROUNDS = 300


def _body(reader: str, event_id: str) -> dict[str, object]:
    return {
        "contextFeatures": [{"reader": {"kind": reader}}],
        "actions": ACTIONS,
        "slots": [
            {"id": s, "features": [{"place": {"rank": float(k + 1)}}], "baselineAction": b}
            for k, (s, b) in enumerate(zip(SLOTS, BASELINES, strict=True))
        ],
        "eventId": event_id,
    }


@pytest.mark.slow
def test_three_slots_learn_each_readers_best_article_per_slot_well_above_uniform(client: TestClient) -> None:
    root, q = SHAPES[1]
    rng = np.random.default_rng(11)
    rewards = []
    for t in range(ROUNDS):
        reader = READERS[int(rng.integers(len(READERS)))]
        answer = client.post(f"{root}/multislot/rank{q}", json=_body(reader, f"learn-{t}"))
        assert answer.status_code == 201, answer.text
        served = {s["id"]: s["rewardActionId"] for s in answer.json()["slots"]}
        got = [1.0 if served[s] == BEST[reader][k] else 0.0 for k, s in enumerate(SLOTS)]
        body = {"reward": [{"slotId": s, "value": v} for s, v in zip(SLOTS, got, strict=True)]}
        assert client.post(f"{root}/multislot/events/learn-{t}/reward{q}", json=body).status_code == 204
        rewards.append(got)
    per_slot = np.array(rewards)
    uniform = np.mean([1 / 6, 1 / 5, 1 / 4])  # a uniform policy's chance per slot (best never taken)
    late = per_slot[-100:].mean(axis=0)
    # With 20% exploration the best possible per slot is about 0.8 + 0.2 / K.
    assert late.mean() > 0.6 > 2.5 * uniform, late
    assert (late > 0.45).all(), late
