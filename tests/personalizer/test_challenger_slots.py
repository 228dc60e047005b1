"""A loop's challengers learn from its multi-slot events too: each filled slot is a decision with
its own context, allowed actions, logged probability and reward, read once (its cursor in the
multi-slot log), weighted by pi / mu and scored as the single-slot events are."""

from __future__ import annotations

from datetime import timedelta

import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.db import transaction, utcnow
from service.personalizer import chores
from service.personalizer import theta as theta_store
from service.personalizer.challenger_slots import slot_events_after
from service.personalizer.challengers import LoopChallengerModel
from service.personalizer.models import ANONYMOUS_OWNER, PersonalizerLoop
from service.personalizer.service import Personalizer
from service.rollout.models import Challenger
from service.rollout.offpolicy import weight_of
from tests.personalizer.conftest import BASE, rank_body
from tests.personalizer.multislot_helpers import BEST, READERS, SLOTS, V11, reader_body

SOON = timedelta(seconds=60)  # past the chore's settle time


def sweep(loops: Personalizer) -> int:
    with transaction(loops.sessions) as session:
        return chores.learn_and_score(session, 10_000, clip=10.0, now=utcnow() + SOON)


def play_slots(client: TestClient, n: int, *, start: int = 0, reward: float | None = None) -> None:
    """n multi-slot ranks over three slots, each slot rewarded `reward`, or 1 for its reader's best
    article and 0 otherwise."""
    rng = np.random.default_rng(start)
    for t in range(start, start + n):
        reader = READERS[int(rng.integers(len(READERS)))]
        answer = client.post(f"{V11}/multislot/rank", json=reader_body(reader, f"m{t}"))
        assert answer.status_code == 201, answer.text
        served = {s["id"]: s["rewardActionId"] for s in answer.json()["slots"]}
        got = [1.0 if served[s] == BEST[reader][k] else 0.0 for k, s in enumerate(SLOTS)]
        if reward is not None:
            got = [reward] * len(SLOTS)
        body = {"reward": [{"slotId": s, "value": v} for s, v in zip(SLOTS, got, strict=True)]}
        assert client.post(f"{V11}/multislot/events/m{t}/reward", json=body).status_code == 204


def test_a_challenger_with_the_loops_own_settings_follows_it_on_multi_slot_events(
    client: TestClient, loops: Personalizer
) -> None:
    play_slots(client, 2)
    arguments = client.get(f"{BASE}/configurations/policy").json()["arguments"]
    made = client.post(f"{BASE}/challengers", json={"arguments": arguments}).json()
    play_slots(client, 20, start=2)
    assert sweep(loops) == 20  # events read, not slots
    item = client.get(f"{BASE}/challengers/{made['id']}").json()
    assert item["learned"] == 60 and item["estimate"]["events"] == 60  # three slots each, all filled
    assert item["estimate"]["effectiveSampleSize"] == pytest.approx(60.0)  # every weight pi / mu was 1
    loop = loops.loop(ANONYMOUS_OWNER)
    with loops.sessions() as session:
        row = session.get(Challenger, made["id"])
        stored = session.get(PersonalizerLoop, loop.id)
        assert row is not None and stored is not None and row.slot_cursor_event == "m21"
        mine = theta_store.decode(row.theta, 1 << loop.bits)
        champion = theta_store.decode(stored.theta, 1 << loop.bits)
    np.testing.assert_allclose(mine, champion, rtol=1e-9, atol=1e-12)
    assert sweep(loops) == 0  # the cursor holds


def test_slot_weights_are_pi_over_mu_over_the_slots_allowed_actions(
    client: TestClient, loops: Personalizer
) -> None:
    """theta = 0: a challenger is uniform over the actions each slot was sampled among (six, then
    five, then four: the ones filled before are taken), whatever the floor."""
    made = client.post(f"{BASE}/challengers", json={"arguments": "--cb_explore_adf", "start": "zeros"}).json()
    play_slots(client, 2)
    with transaction(loops.sessions) as session:
        loop = loops.loop(ANONYMOUS_OWNER)
        events = slot_events_after(session, loop.id, (None, None), utcnow() + SOON, 10)
        row = session.get(Challenger, made["id"])
        assert row is not None and row.settings is not None
        model = LoopChallengerModel(row.settings, row.theta, row.learner_state)
    assert [e.event_id for e in events] == ["m0", "m1"]
    for event in events:
        assert [int(d.allowed().sum()) for d in event.slots] == [6, 5, 4]
        for d, k in zip(event.slots, (6, 5, 4), strict=True):
            assert d.sampled and weight_of(model, d) == pytest.approx((1 / k) / d.probability, rel=1e-12)


def test_single_and_multi_slot_events_are_read_in_one_order_with_a_cursor_each(
    client: TestClient, loops: Personalizer
) -> None:
    made = client.post(f"{BASE}/challengers", json={"arguments": "--cb_explore_adf", "start": "zeros"}).json()
    play_slots(client, 3)
    for i in range(4):
        event = client.post(f"{BASE}/rank", json=rank_body(eventId=f"s{i}")).json()
        assert event["eventId"] == f"s{i}"
        assert client.post(f"{BASE}/events/s{i}/reward", json={"value": 1.0}).status_code == 204
    play_slots(client, 2, start=3)
    assert sweep(loops) == 5
    item = client.get(f"{BASE}/challengers/{made['id']}").json()
    assert item["learned"] == 4 + 5 * 3
    with loops.sessions() as session:
        row = session.get(Challenger, made["id"])
        assert row is not None and (row.cursor_event, row.slot_cursor_event) == ("s3", "m4")
    assert sweep(loops) == 0


def test_the_guard_watches_multi_slot_events_too(client: TestClient, loops: Personalizer) -> None:
    """Every slot rewarded 1 before a forced promotion, 0 after: the first full window of 21 slots
    (seven events) rolls the loop back."""
    client.patch(f"{BASE}/safe-rollout", json={"rollbackGuard": {"window": 21}})
    made = client.post(f"{BASE}/challengers", json={"arguments": "--cb_explore_adf -b 12"}).json()
    play_slots(client, 10, reward=1.0)
    sweep(loops)
    client.post(f"{BASE}/challengers/{made['id']}/promote", json={"force": True})
    play_slots(client, 6, start=10, reward=0.0)
    sweep(loops)
    with transaction(loops.sessions) as session:
        chores.guard_loops(session, 10_000, clip=10.0, now=utcnow() + SOON)
    assert [e["kind"] for e in client.get(f"{BASE}/history").json()["value"]] == ["promotion"]
    play_slots(client, 1, start=16, reward=0.0)
    with transaction(loops.sessions) as session:
        chores.guard_loops(session, 10_000, clip=10.0, now=utcnow() + SOON)
    rollback = client.get(f"{BASE}/history").json()["value"][0]
    assert (rollback["kind"], rollback["trigger"]) == ("rollback", "guard")
    assert rollback["details"]["windowUpper"] < rollback["details"]["previousChampionLower"]
