"""Multi-slot rank, reward and activate over HTTP, in both shapes: answers, rules, nothing logged
when refused, one loop shared with single-slot rank, modes."""

from __future__ import annotations

from datetime import timedelta
from typing import Any

import pytest
from fastapi.testclient import TestClient

from service.chores.runner import once
from service.db import utcnow
from service.personalizer.chores import apply_due_slot_rewards
from service.personalizer.service import Personalizer
from tests.personalizer.conftest import BASE, assert_error, configure
from tests.personalizer.multislot_helpers import (
    SHAPES,
    slot_actions,
    slot_body,
    slot_event_count,
    slot_events,
)


@pytest.mark.parametrize(("root", "q"), SHAPES)
def test_a_multi_slot_rank_fills_each_slot_with_an_action_of_its_own(
    client: TestClient, loops: Personalizer, root: str, q: str
) -> None:
    response = client.post(f"{root}/multislot/rank{q}", json=slot_body(eventId="m1"))
    assert response.status_code == 201, response.text
    body = response.json()
    assert body["eventId"] == "m1"
    assert [s["id"] for s in body["slots"]] == ["hero", "side", "foot"]
    chosen = [s["rewardActionId"] for s in body["slots"]]
    assert len(set(chosen)) == 3 and chosen[1] != "a"
    event = slot_events(loops)["m1"]
    assert [event.actions[s["chosen"]]["id"] for s in event.slots] == chosen
    # a new loop's theta is 0: each slot is uniform over what it may take
    assert [s["probability"] for s in event.slots] == pytest.approx(
        [1 / 5, 1 / len(event.slots[1]["allowed"]), 1 / 3]
    )
    assert all(r["open"] and r["count"] == 0 for r in event.rewards)


def test_the_same_event_id_is_refused_whole_in_either_shape(client: TestClient, loops: Personalizer) -> None:
    (v11, _), (preview, q) = SHAPES
    assert client.post(f"{v11}/multislot/rank", json=slot_body(eventId="twice")).status_code == 201
    before = slot_events(loops)["twice"].slots
    again = client.post(f"{preview}/multislot/rank{q}", json=slot_body(eventId="twice"))
    assert_error(again, 400, "InvalidRankRequest", "already used")
    assert slot_event_count(loops) == 1 and slot_events(loops)["twice"].slots == before


def _with_slot(k: int, **changes: Any) -> dict[str, Any]:
    body = slot_body()
    body["slots"][k] = {**body["slots"][k], **changes}
    return body


BAD_REQUESTS = [
    ({**slot_body(), "slots": []}, "at least one slot"),
    ({k: v for k, v in slot_body().items() if k != "slots"}, "at least one slot"),
    ({**slot_body(), "actions": []}, "at least one action"),
    ({**slot_body(), "actions": slot_actions(*[f"x{i}" for i in range(51)])}, "at most 50 actions"),
    (
        {**slot_body(), "slots": [{"id": f"s{i}", "baselineAction": "a"} for i in range(51)]},
        "at most 50 slots",
    ),
    ({**slot_body(), "actions": slot_actions("a", "a", "b", "c")}, "unique"),
    (_with_slot(1, id="hero"), "slot ids must be unique"),
    (_with_slot(0, id=""), "slot id must have 1 to 256"),
    (_with_slot(2, baselineAction=None), "no baselineAction"),
    ({**slot_body(), "slots": [{"id": "s"}]}, "no baselineAction"),
    (_with_slot(2, baselineAction="zzz"), "not among the actions"),
    (_with_slot(1, baselineAction="a"), "among its excludedActions"),
    (_with_slot(2, baselineAction="a"), "the same baselineAction"),
    (_with_slot(0, excludedActions=["nope"]), "not among the actions: ['nope']"),
    (slot_body(eventId=""), "eventId"),
    (slot_body(eventId="x" * 257), "eventId"),
    (slot_body(contextFeatures=[{"n": float("inf")}]), "finite"),
]


@pytest.mark.parametrize(("root", "q"), SHAPES)
@pytest.mark.parametrize(("body", "words"), BAD_REQUESTS)
def test_each_rule_of_the_request_is_refused_with_personalizers_code_and_nothing_logged(
    client: TestClient, loops: Personalizer, root: str, q: str, body: dict[str, Any], words: str
) -> None:
    response = client.post(
        f"{root}/multislot/rank{q}", content=_json(body), headers={"content-type": "application/json"}
    )
    assert_error(response, 400, "InvalidRankRequest", words)
    assert slot_event_count(loops) == 0


def _json(body: dict[str, Any]) -> bytes:
    import json

    return json.dumps(body).encode()  # allows inf, which the service must refuse itself


@pytest.mark.parametrize(("root", "q"), SHAPES)
def test_reward_rules_are_refused_and_change_nothing(
    client: TestClient, loops: Personalizer, root: str, q: str
) -> None:
    assert client.post(f"{root}/multislot/rank{q}", json=slot_body(eventId="r")).status_code == 201
    url = f"{root}/multislot/events/r/reward{q}"
    assert_error(client.post(url, json={"reward": []}), 400, "InvalidRewardRequest", "empty")
    assert_error(client.post(url, json={}), 400, "InvalidRewardRequest", "empty")
    unknown = client.post(
        url, json={"reward": [{"slotId": "hero", "value": 1}, {"slotId": "nope", "value": 1}]}
    )
    assert_error(unknown, 400, "InvalidRewardRequest", "no slot 'nope'")
    infinite = client.post(url, content=b'{"reward": [{"slotId": "hero", "value": Infinity}]}',
                           headers={"content-type": "application/json"})  # fmt: skip
    assert_error(infinite, 400, "InvalidRewardRequest", "finite")
    assert all(r["count"] == 0 and r["open"] for r in slot_events(loops)["r"].rewards)
    missing = client.post(
        f"{root}/multislot/events/other/reward{q}", json={"reward": [{"slotId": "hero", "value": 1}]}
    )
    assert_error(missing, 404, "ResourceNotFound", "no multi-slot rank event 'other'")
    assert_error(client.post(f"{root}/multislot/events/other/activate{q}"), 404, "ResourceNotFound")
    long_id = "x" * 257
    assert_error(
        client.post(f"{root}/multislot/events/{long_id}/activate{q}"), 400, "InvalidEventIdToActivate"
    )


def test_partial_rewards_are_learned_at_once_and_the_rest_get_the_default_when_the_window_closes(
    client: TestClient, loops: Personalizer
) -> None:
    root, _q = SHAPES[0]
    configure(client, defaultReward=-0.5)
    assert client.post(f"{root}/multislot/rank", json=slot_body(eventId="p")).status_code == 201
    url = f"{root}/multislot/events/p/reward"
    assert client.post(url, json={"reward": [{"slotId": "side", "value": 1.0}]}).status_code == 204
    assert client.post(url, json={"reward": [{"slotId": "side", "value": 0.0}]}).status_code == 204  # ignored
    event = slot_events(loops)["p"]
    assert [r["open"] for r in event.rewards] == [True, False, True]
    assert event.rewards[1]["applied"] == 1.0 and event.applied_at is None
    assert once(loops.engine, apply_due_slot_rewards, 10, now=utcnow() + timedelta(hours=1)) == 1
    event = slot_events(loops)["p"]
    assert [(r["applied"], r["source"]) for r in event.rewards] == [
        (-0.5, "default"),
        (1.0, "client"),
        (-0.5, "default"),
    ]
    assert event.applied_at is not None
    assert once(loops.engine, apply_due_slot_rewards, 10, now=utcnow() + timedelta(hours=2)) == 0


def test_a_deferred_event_learns_its_rewards_at_activation_and_has_no_window_before(
    client: TestClient, loops: Personalizer
) -> None:
    root, q = SHAPES[1]
    assert (
        client.post(
            f"{root}/multislot/rank{q}", json=slot_body(eventId="d", deferActivation=True)
        ).status_code
        == 201
    )
    reward = {"reward": [{"slotId": "hero", "value": 1.0}]}
    assert client.post(f"{root}/multislot/events/d/reward{q}", json=reward).status_code == 204
    assert once(loops.engine, apply_due_slot_rewards, 10, now=utcnow() + timedelta(days=1)) == 0
    assert slot_events(loops)["d"].rewards[0]["open"]
    assert client.post(f"{root}/multislot/events/d/activate{q}").status_code == 204
    assert client.post(f"{root}/multislot/events/d/activate{q}").status_code == 204  # a no-op
    event = slot_events(loops)["d"]
    assert [r["open"] for r in event.rewards] == [False, True, True] and event.activated_at is not None


def test_sum_adds_a_slots_rewards_and_learns_them_when_the_window_closes(
    client: TestClient, loops: Personalizer
) -> None:
    root, _ = SHAPES[0]
    configure(client, rewardAggregation="sum")
    assert client.post(f"{root}/multislot/rank", json=slot_body(eventId="s")).status_code == 201
    for value in (0.25, 0.5):
        body = {"reward": [{"slotId": "foot", "value": value}]}
        assert client.post(f"{root}/multislot/events/s/reward", json=body).status_code == 204
    assert all(r["open"] for r in slot_events(loops)["s"].rewards)
    assert once(loops.engine, apply_due_slot_rewards, 10, now=utcnow() + timedelta(hours=1)) == 1
    rewards = slot_events(loops)["s"].rewards
    assert [(r["applied"], r["source"]) for r in rewards] == [
        (0.0, "default"),
        (0.0, "default"),
        (0.75, "client"),
    ]


@pytest.mark.parametrize("mode", ["Apprentice", "LoggingOnly"])
def test_apprentice_and_logging_only_serve_each_slots_baseline(
    client: TestClient, loops: Personalizer, mode: str
) -> None:
    configure(client, learningMode=mode)
    root, _ = SHAPES[0]
    for i in range(5):
        body = client.post(f"{root}/multislot/rank", json=slot_body(eventId=f"b{i}")).json()
        assert [s["rewardActionId"] for s in body["slots"]] == ["a", "b", "c"]
    event = slot_events(loops)["b0"]
    assert [s["probability"] for s in event.slots] == [1.0, 1.0, 1.0]
    assert event.learning_mode == mode


def test_the_multi_slot_loop_is_the_single_slot_loop(client: TestClient, loops: Personalizer) -> None:
    """One theta, one configuration: what a multi-slot reward teaches, single-slot rank sees."""
    root, _ = SHAPES[0]
    version = client.get(f"{BASE}/model").json()["version"]
    assert client.post(f"{root}/multislot/rank", json=slot_body(eventId="shared")).status_code == 201
    reward = {"reward": [{"slotId": "hero", "value": 1.0}, {"slotId": "foot", "value": 1.0}]}
    assert client.post(f"{root}/multislot/events/shared/reward", json=reward).status_code == 204
    assert client.get(f"{BASE}/model").json()["version"] == version + 1  # both slots in one update
    assert client.get(f"{BASE}/logs/properties").json()["dateRange"]["from"] is not None
    assert client.delete(f"{BASE}/logs").status_code == 204
    assert slot_event_count(loops) == 0


def test_a_slot_whose_actions_are_all_taken_or_excluded_is_left_empty_and_never_learned_from(
    client: TestClient, loops: Personalizer
) -> None:
    """Two actions; the side slot may take only b, which the hero slot takes half the time."""
    root, _ = SHAPES[0]
    body = {
        "actions": slot_actions("a", "b"),
        "slots": [
            {"id": "hero", "baselineAction": "a"},
            {"id": "side", "excludedActions": ["a"], "baselineAction": "b"},
        ],
    }
    answers = [
        client.post(f"{root}/multislot/rank", json={**body, "eventId": f"e{i}"}).json() for i in range(12)
    ]
    empty = [a for a in answers if a["slots"][0]["rewardActionId"] == "b"]
    assert empty and len(empty) < len(answers)  # some events' hero slot took b, some a
    for answer in answers:
        hero, side = answer["slots"]
        assert ("rewardActionId" in side) == (hero["rewardActionId"] == "a")
    event_id = empty[0]["eventId"]
    assert slot_events(loops)[event_id].slots[1]["chosen"] is None
    reward = {"reward": [{"slotId": "side", "value": 1.0}]}
    assert (
        client.post(f"{root}/multislot/events/{event_id}/reward", json=reward).status_code == 204
    )  # ignored
    assert once(loops.engine, apply_due_slot_rewards, 100, now=utcnow() + timedelta(hours=1)) == len(answers)
    hero_state, side_state = slot_events(loops)[event_id].rewards
    assert (hero_state["applied"], hero_state["source"]) == (0.0, "default")
    assert side_state["applied"] is None and not side_state["open"]
