"""Azure Personalizer's official v1.0 Python SDK (`azure-cognitiveservices-personalizer`), unchanged,
against a real `pgs serve` with API keys required.

The SDK (0.1.1, its last release) has rank, reward and activate; the configuration and policy
calls it lacks (`client.policy` came in no Python release) are made as its REST reference
describes them, with the same key header.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import httpx
import pytest
from azure.cognitiveservices.personalizer import PersonalizerClient
from azure.cognitiveservices.personalizer.models import ErrorResponseException, RankableAction, RankRequest
from msrest.authentication import CognitiveServicesCredentials
from msrest.exceptions import HttpOperationError, ValidationError
from sqlalchemy import select

from service.db import make_engine, make_sessionmaker
from service.personalizer.models import PersonalizerEvent
from tests.conftest import Server
from tests.personalizer.conftest import KEY_HEADER

pytestmark = pytest.mark.slow


def _client(server: Server, key: str) -> PersonalizerClient:
    return PersonalizerClient(server.url, CognitiveServicesCredentials(key))


def _actions() -> list[RankableAction]:
    return [
        RankableAction(
            id="pasta", features=[{"taste": "salty", "spiceLevel": "medium"}, {"nutritionLevel": 5}]
        ),
        RankableAction(
            id="ice cream", features=[{"taste": "sweet", "spiceLevel": "none"}, {"nutritionalLevel": 2}]
        ),
        RankableAction(id="juice", features=[{"taste": "sweet", "spiceLevel": "none"}, {"drink": True}]),
        RankableAction(id="salad", features=[{"taste": "salty", "spiceLevel": "low"}, {"nutritionLevel": 8}]),
    ]


def test_the_quickstart_loop_rank_reward_activate_and_the_configuration(
    secured_server: Server, make_key: Callable[[str], str], database_url: str
) -> None:
    key = make_key("shop")
    client = _client(secured_server, key)
    context = [{"timeofday": "Morning"}, {"taste": "sweet"}]
    response = client.rank(
        RankRequest(actions=_actions(), context_features=context, excluded_actions=["juice"])
    )
    assert response.reward_action_id == response.ranking[0].id != "juice"
    assert {r.id: r.probability for r in response.ranking}["juice"] == 0.0
    assert abs(sum(r.probability for r in response.ranking) - 1.0) < 1e-9
    client.events.reward(response.event_id, value=1.0)

    deferred = client.rank(RankRequest(actions=_actions(), context_features=context, defer_activation=True))
    client.events.activate(deferred.event_id)
    client.events.reward(deferred.event_id, value=0.5)

    url = f"{secured_server.url}/personalizer/v1.0/configurations/service"
    config = httpx.get(url, headers={KEY_HEADER: key}).json()
    assert config["rewardWaitTime"] == "PT10M"
    changed = {**config, "rewardWaitTime": "PT1S", "defaultReward": -1.0}
    put = httpx.put(url, headers={KEY_HEADER: key}, json=changed)
    assert put.status_code == 200 and put.json()["rewardWaitTime"] == "PT1S"

    # The server's worker gives the default reward once the window closed, to the shown event only.
    shown = client.rank(RankRequest(actions=_actions(), context_features=context, event_id="shown"))
    client.rank(
        RankRequest(actions=_actions(), context_features=context, event_id="hidden", defer_activation=True)
    )
    engine = make_engine(database_url)
    deadline = time.monotonic() + 90  # fail-safe: the loop ends when the event happens
    try:
        while time.monotonic() < deadline:
            with make_sessionmaker(engine)() as session:
                events = {e.event_id: e for e in session.scalars(select(PersonalizerEvent))}
            if events["shown"].applied_at is not None:
                break
            time.sleep(0.2)
    finally:
        engine.dispose()
    assert shown.event_id == "shown"
    assert (events["shown"].applied_reward, events["shown"].reward_source) == (-1.0, "default")
    assert events["hidden"].applied_at is None
    assert events[response.event_id].applied_reward == 1.0
    assert events[deferred.event_id].applied_reward == 0.5


def test_each_key_has_its_own_loop(secured_server: Server, make_key: Callable[[str], str]) -> None:
    first, second = _client(secured_server, make_key("a")), _client(secured_server, make_key("b"))
    first.rank(RankRequest(actions=_actions(), event_id="same"))
    second.rank(RankRequest(actions=_actions(), event_id="same"))  # another loop: not a repeat
    with pytest.raises(HttpOperationError) as caught:
        second.events.reward("only-in-first", value=1.0)
    assert caught.value.response.status_code == 404


def test_the_sdk_maps_every_error(secured_server: Server, make_key: Callable[[str], str]) -> None:
    client = _client(secured_server, make_key("errors"))
    too_many = [RankableAction(id=f"a{i}", features=[{"i": i}]) for i in range(51)]
    with pytest.raises(ErrorResponseException) as caught:
        client.rank(RankRequest(actions=too_many))
    assert caught.value.response.status_code == 400
    assert caught.value.error.error.code == "BadRequest"
    assert "at most 50" in caught.value.error.error.message

    with pytest.raises(ErrorResponseException) as caught:
        client.rank(RankRequest(actions=[]))
    assert caught.value.error.error.code == "BadRequest"

    client.rank(RankRequest(actions=_actions(), event_id="once"))
    with pytest.raises(ErrorResponseException) as caught:
        client.rank(RankRequest(actions=_actions(), event_id="once"))
    assert "already used" in caught.value.error.error.message

    with pytest.raises(ValidationError):  # the SDK itself refuses a too-long eventId before sending
        client.rank(RankRequest(actions=_actions(), event_id="e" * 257))

    with pytest.raises(HttpOperationError) as reward_error:
        client.events.reward("unknown", value=1.0)
    assert reward_error.value.response.status_code == 404
    assert reward_error.value.response.json()["error"]["code"] == "ResourceNotFound"

    client.events.reward("once", value=1.0)
    client.events.reward("once", value=0.0)  # a second reward: accepted and ignored, as Personalizer does

    with pytest.raises(ErrorResponseException) as caught:
        _client(secured_server, "pgs_0000000000000000_" + "x" * 43).rank(RankRequest(actions=_actions()))
    assert caught.value.response.status_code == 401
    assert caught.value.error.error.code == "401"


def test_the_v1_policy_is_read_changed_and_reset_for_the_sdks_loop(
    secured_server: Server, make_key: Callable[[str], str]
) -> None:
    key = make_key("policy")
    client = _client(secured_server, key)
    client.rank(RankRequest(actions=_actions(), event_id="before"))
    url = f"{secured_server.url}/personalizer/v1.0/configurations/policy"
    headers = {KEY_HEADER: key}
    assert httpx.get(url, headers=headers).json() == {
        "name": "default",
        "arguments": "--cb_explore_adf --epsilon 0.2 -b 18 -q ::",
    }
    arguments = "--cb_explore_adf --epsilon 0.2 --dsjson --cb_type ips -l 0.5 --l1 1E-07 --power_t 0.5"
    put = httpx.put(url, headers=headers, json={"name": "myPersonalizer", "arguments": arguments})
    assert put.status_code == 200
    assert put.json() == {
        "name": "myPersonalizer",
        # -l is the learner's rate (the one reader of VW arguments): 0.5, a new loop's, so not repeated
        "arguments": "--cb_explore_adf --epsilon 0.2 -b 18 --dsjson --cb_type ips --l1 1E-07 --power_t 0.5",
    }
    config = httpx.get(
        f"{secured_server.url}/personalizer/v1.0/configurations/service", headers=headers
    ).json()
    assert (config["bits"], config["interactions"]) == (18, [])  # no -q: no interactions, as in VW
    ranked = client.rank(RankRequest(actions=_actions(), event_id="after"))  # the SDK's loop ranks on
    assert ranked.event_id == "after"
    refused = httpx.put(url, headers=headers, json={"name": "p", "arguments": "--ccb_explore_adf"})
    assert (refused.status_code, refused.json()["error"]["code"]) == (400, "InvalidPolicyConfiguration")
    reset = httpx.delete(url, headers=headers)
    assert reset.status_code == 200 and reset.json()["name"] == "default"
    wrong = httpx.get(url, headers={KEY_HEADER: "pgs_0000000000000000_" + "x" * 43})
    assert (wrong.status_code, wrong.json()["error"]["code"]) == (401, "401")
