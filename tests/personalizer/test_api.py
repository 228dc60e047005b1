"""Rank, reward, activate and the service configuration, with Personalizer's shapes and codes."""

from __future__ import annotations

from datetime import timedelta

from fastapi.testclient import TestClient
from sqlalchemy import select

from service.chores.runner import once
from service.db import utcnow
from service.personalizer.chores import apply_due_rewards
from service.personalizer.models import PersonalizerEvent, PersonalizerLoop
from service.personalizer.service import Personalizer
from tests.personalizer.conftest import BASE, actions, configure, rank_body


def _event(loops: Personalizer, event_id: str) -> PersonalizerEvent:
    with loops.sessions() as session:
        return session.scalars(select(PersonalizerEvent).where(PersonalizerEvent.event_id == event_id)).one()


def _version(loops: Personalizer) -> int:
    with loops.sessions() as session:
        return int(session.scalars(select(PersonalizerLoop.version)).one())


def test_rank_answers_201_with_the_sampled_action_first_and_probabilities_that_sum_to_one(
    client: TestClient,
) -> None:
    response = client.post(f"{BASE}/rank", json=rank_body(eventId="e1"))
    assert response.status_code == 201
    body = response.json()
    assert body["eventId"] == "e1"
    assert body["rewardActionId"] == body["ranking"][0]["id"]
    assert sorted(r["id"] for r in body["ranking"]) == ["x", "y", "z"]
    assert abs(sum(r["probability"] for r in body["ranking"]) - 1.0) < 1e-12
    # A new loop's theta is 0: uniform over the three actions.
    assert all(abs(r["probability"] - 1 / 3) < 1e-12 for r in body["ranking"])


def test_rank_generates_an_event_id_and_the_same_event_id_is_refused_the_second_time(
    client: TestClient,
) -> None:
    generated = client.post(f"{BASE}/rank", json=rank_body()).json()["eventId"]
    assert generated
    again = client.post(f"{BASE}/rank", json=rank_body(eventId=generated))
    assert again.status_code == 400
    assert again.json()["error"]["code"] == "BadRequest"
    assert "already used" in again.json()["error"]["message"]


def test_excluded_actions_get_probability_zero_and_are_never_first(client: TestClient) -> None:
    for i in range(12):
        body = client.post(f"{BASE}/rank", json=rank_body(eventId=f"x{i}", excludedActions=["x", "z"])).json()
        assert body["rewardActionId"] == "y"
        assert body["ranking"][0] == {"id": "y", "probability": 1.0}
        assert {r["id"]: r["probability"] for r in body["ranking"][1:]} == {"x": 0.0, "z": 0.0}


def test_a_reward_is_learned_from_once_and_a_second_reward_is_ignored(
    client: TestClient, loops: Personalizer
) -> None:
    client.post(f"{BASE}/rank", json=rank_body(eventId="e1"))
    assert client.post(f"{BASE}/events/e1/reward", json={"value": 1.0}).status_code == 204
    version = _version(loops)
    assert client.post(f"{BASE}/events/e1/reward", json={"value": 0.25}).status_code == 204
    event = _event(loops, "e1")
    assert (event.applied_reward, event.reward_source, event.reward_count) == (1.0, "client", 1)
    assert _version(loops) == version  # the second reward changed nothing
    assert once(loops.engine, apply_due_rewards, 10, now=utcnow() + timedelta(days=1)) == 0


def test_the_learned_reward_moves_probability_towards_the_rewarded_action(client: TestClient) -> None:
    body = client.post(f"{BASE}/rank", json=rank_body(eventId="e1")).json()
    chosen = body["rewardActionId"]
    client.post(f"{BASE}/events/e1/reward", json={"value": 1.0})
    after = client.post(f"{BASE}/rank", json=rank_body(eventId="e2")).json()
    assert {r["id"]: r["probability"] for r in after["ranking"]}[chosen] > 1 / 3


def test_deferred_events_get_no_default_reward_until_activated(
    client: TestClient, loops: Personalizer
) -> None:
    configure(client, rewardWaitTime="PT1S", defaultReward=-0.5)
    client.post(f"{BASE}/rank", json=rank_body(eventId="deferred", deferActivation=True))
    client.post(f"{BASE}/rank", json=rank_body(eventId="shown"))
    later = utcnow() + timedelta(hours=1)
    assert once(loops.engine, apply_due_rewards, 10, now=later) == 1
    assert _event(loops, "shown").reward_source == "default"
    assert _event(loops, "shown").applied_reward == -0.5
    assert _event(loops, "deferred").applied_at is None
    assert client.post(f"{BASE}/events/deferred/activate").status_code == 204
    assert once(loops.engine, apply_due_rewards, 10, now=utcnow()) == 0  # its window has just opened
    assert once(loops.engine, apply_due_rewards, 10, now=utcnow() + timedelta(seconds=2)) == 1
    assert _event(loops, "deferred").applied_reward == -0.5
    assert once(loops.engine, apply_due_rewards, 10, now=later) == 0  # exactly once


def test_a_reward_before_activation_is_learned_from_when_the_event_is_activated(
    client: TestClient, loops: Personalizer
) -> None:
    client.post(f"{BASE}/rank", json=rank_body(eventId="d", deferActivation=True))
    client.post(f"{BASE}/events/d/reward", json={"value": 0.75})
    assert _event(loops, "d").applied_at is None
    client.post(f"{BASE}/events/d/activate")
    assert (_event(loops, "d").applied_reward, _event(loops, "d").reward_source) == (0.75, "client")


def test_sum_aggregation_adds_the_rewards_of_the_window_and_learns_when_it_closes(
    client: TestClient, loops: Personalizer
) -> None:
    configure(client, rewardAggregation="sum", rewardWaitTime="PT5S")
    client.post(f"{BASE}/rank", json=rank_body(eventId="s"))
    for value in (0.25, 0.5, 1.0):
        assert client.post(f"{BASE}/events/s/reward", json={"value": value}).status_code == 204
    assert _event(loops, "s").applied_at is None
    assert once(loops.engine, apply_due_rewards, 10, now=utcnow() + timedelta(seconds=6)) == 1
    event = _event(loops, "s")
    assert (event.applied_reward, event.reward_source, event.reward_count) == (1.75, "client", 3)


def test_apprentice_mode_serves_the_first_action_not_excluded_and_learns_from_it(
    client: TestClient, loops: Personalizer
) -> None:
    # The article's rule (a loop from before learners): rewarded 1 whichever of x and y was served,
    # a reward model would rate both alike; this rule's gradient follows the baseline it was shown.
    assert (
        configure(client, learningMode="Apprentice", learner={"kind": "article"})["learningMode"]
        == "Apprentice"
    )
    for i in range(6):
        excluded = ["x"] if i % 2 else []
        body = client.post(f"{BASE}/rank", json=rank_body(eventId=f"a{i}", excludedActions=excluded)).json()
        baseline = "y" if excluded else "x"
        assert body["rewardActionId"] == baseline
        assert body["ranking"][0] == {"id": baseline, "probability": 1.0}
        version = _version(loops)
        client.post(f"{BASE}/events/a{i}/reward", json={"value": 1.0})
        assert _version(loops) == version + 1
    # Rewarded for the baseline, the policy comes to agree with it.
    last = client.post(f"{BASE}/rank", json=rank_body(eventId="last")).json()
    assert last["rewardActionId"] == "x"
    assert _event(loops, "last").policy_choice == 0


def test_logging_only_serves_the_baseline_and_does_not_learn(client: TestClient, loops: Personalizer) -> None:
    configure(client, learningMode="LoggingOnly")
    body = client.post(f"{BASE}/rank", json=rank_body(eventId="l")).json()
    assert body["rewardActionId"] == "x"
    client.post(f"{BASE}/events/l/reward", json={"value": 1.0})
    client.post(f"{BASE}/rank", json=rank_body(eventId="l2"))
    assert _event(loops, "l2").policy_choice == 0 and _event(loops, "l").applied_reward == 1.0
    configure(client, learningMode="Online")
    online = client.post(f"{BASE}/rank", json=rank_body(eventId="o")).json()
    assert all(abs(r["probability"] - 1 / 3) < 1e-12 for r in online["ranking"])  # theta is still 0


def test_configuration_round_trips_and_a_new_bits_resets_theta(
    client: TestClient, loops: Personalizer
) -> None:
    default = client.get(f"{BASE}/configurations/service").json()
    assert default["rewardWaitTime"] == "PT10M" and default["explorationPercentage"] == 20
    assert default["rewardAggregation"] == "earliest" and default["learningMode"] == "Online"
    client.post(f"{BASE}/rank", json=rank_body(eventId="e"))
    client.post(f"{BASE}/events/e/reward", json={"value": 1.0})
    changed = configure(client, rewardWaitTime="P1DT2H", defaultReward=0.1, bits=12, learningRate=0.25)
    assert client.get(f"{BASE}/configurations/service").json() == changed
    assert (changed["rewardWaitTime"], changed["bits"], changed["learningRate"]) == ("P1DT2H", 12, 0.25)
    again = client.post(f"{BASE}/rank", json=rank_body(eventId="e2")).json()
    assert all(abs(r["probability"] - 1 / 3) < 1e-12 for r in again["ranking"])


def test_exploration_percentage_is_the_floor_of_every_allowed_action(client: TestClient) -> None:
    configure(client, explorationPercentage=60, learningRate=50)
    for i in range(5):  # push hard towards whatever was chosen
        chosen = client.post(f"{BASE}/rank", json=rank_body(eventId=f"p{i}")).json()["rewardActionId"]
        client.post(f"{BASE}/events/p{i}/reward", json={"value": 1.0 if chosen == "x" else -1.0})
    body = client.post(f"{BASE}/rank", json=rank_body(eventId="f")).json()
    assert min(r["probability"] for r in body["ranking"]) >= 0.6 / 3 - 1e-12


def test_features_may_be_one_object_or_a_list_and_nested_objects_are_namespaces(client: TestClient) -> None:
    one = {"contextFeatures": {"user": {"type": "a", "device": {"os": "ios"}}}, "actions": actions("x")}
    assert client.post(f"{BASE}/rank", json=one).status_code == 201
    listed = {"contextFeatures": [{"a": 1}, {"b": [1, 2]}], "actions": [{"id": "x", "features": {"k": "v"}}]}
    assert client.post(f"{BASE}/rank", json=listed).status_code == 201
