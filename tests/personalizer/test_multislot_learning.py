"""Learning through the multi-slot API over HTTP: three slots whose best article depends on the
reader and on the slot together, learned to well above uniform."""

from __future__ import annotations

import numpy as np
import pytest
from fastapi.testclient import TestClient

from tests.personalizer.multislot_helpers import BEST, READERS, SHAPES, SLOTS, reader_body


@pytest.mark.slow
def test_three_slots_learn_each_readers_best_article_per_slot_well_above_uniform(client: TestClient) -> None:
    root, q = SHAPES[1]
    rng = np.random.default_rng(11)
    rewards = []
    for t in range(300):
        reader = READERS[int(rng.integers(len(READERS)))]
        answer = client.post(f"{root}/multislot/rank{q}", json=reader_body(reader, f"learn-{t}"))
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
