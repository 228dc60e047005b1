"""The official `azure-ai-personalizer` SDK's multi-slot calls (`rank_multi_slot`,
`reward_multi_slot`, `activate_multi_slot`), unchanged, against a real `pgs serve` with keys
required: rank, partial rewards, the server's worker giving the default to the other slots, a
deferred event, the loop shared with single-slot rank, and the errors the SDK maps."""

from __future__ import annotations

from collections.abc import Callable

import httpx
import pytest
from azure.ai.personalizer import PersonalizerAdministrationClient, PersonalizerClient
from azure.core.credentials import AzureKeyCredential
from azure.core.exceptions import HttpResponseError, ResourceNotFoundError
from sqlalchemy import select

from service.db import make_engine, make_sessionmaker
from service.personalizer.models import PersonalizerSlotEvent
from tests.conftest import Server
from tests.personalizer.conftest import KEY_HEADER
from tests.waiting import wait_until

pytestmark = pytest.mark.slow

ACTIONS = [
    {"id": "NewsArticle", "features": [{"type": "News"}]},
    {"id": "SportsArticle", "features": [{"type": "Sports"}]},
    {"id": "EntertainmentArticle", "features": [{"type": "Entertainment"}]},
]
SLOTS = [
    {"id": "Main Article", "features": [{"size": "Large", "position": "Top Middle"}],
     "excludedActions": ["SportsArticle"], "baselineAction": "EntertainmentArticle"},
    {"id": "Side Bar", "features": [{"size": "Small"}], "baselineAction": "NewsArticle"},
]  # fmt: skip
CONTEXT = [{"user": {"profileType": "AnonymousUser", "latLong": "47.6,-122.1"}}, {"device": {"mobile": True}}]


def _slot_events(database_url: str) -> dict[str, PersonalizerSlotEvent]:
    engine = make_engine(database_url)
    try:
        with make_sessionmaker(engine)() as session:
            return {e.event_id: e for e in session.scalars(select(PersonalizerSlotEvent))}
    finally:
        engine.dispose()


def test_the_sdks_multi_slot_calls(
    secured_server: Server, make_key: Callable[[str], str], database_url: str
) -> None:
    key = make_key("slots")
    client = PersonalizerClient(secured_server.url, AzureKeyCredential(key))
    admin = PersonalizerAdministrationClient(secured_server.url, AzureKeyCredential(key))
    config = admin.get_service_configuration()
    admin.update_service_configuration({**config, "rewardWaitTime": "PT1S", "defaultReward": -1.0})

    answer = client.rank_multi_slot({"contextFeatures": CONTEXT, "actions": ACTIONS, "slots": SLOTS})
    assert [s["id"] for s in answer["slots"]] == ["Main Article", "Side Bar"]
    chosen = [s["rewardActionId"] for s in answer["slots"]]
    assert len(set(chosen)) == 2 and chosen[0] != "SportsArticle"
    event_id = answer["eventId"]
    assert client.reward_multi_slot(event_id, {"reward": [{"slotId": "Main Article", "value": 1.0}]}) is None
    # the server's own worker closes the window: the side bar gets the default reward
    closed = wait_until(lambda: (e := _slot_events(database_url)[event_id]).applied_at is not None and e,
                        "the server's worker closing the multi-slot event")  # fmt: skip
    assert [(r["applied"], r["source"]) for r in closed.rewards] == [(1.0, "client"), (-1.0, "default")]

    deferred = client.rank_multi_slot(
        {
            "contextFeatures": CONTEXT,
            "actions": ACTIONS,
            "slots": SLOTS,
            "eventId": "later",
            "deferActivation": True,
        }
    )
    assert deferred["eventId"] == "later"
    client.reward_multi_slot("later", {"reward": [{"slotId": "Side Bar", "value": 0.5}]})
    assert client.activate_multi_slot("later") is None
    assert _slot_events(database_url)["later"].rewards[1]["applied"] == 0.5

    # the same loop in /v1.1-preview.1, over plain HTTP: the eventId is taken
    http = httpx.post(
        f"{secured_server.url}/personalizer/v1.1-preview.1/multislot/rank",
        json={"actions": ACTIONS, "slots": SLOTS, "eventId": "later"}, headers={KEY_HEADER: key},
    )  # fmt: skip
    assert http.status_code == 400 and http.json()["error"]["code"] == "InvalidRankRequest"

    excluded_baseline = {**SLOTS[1], "baselineAction": "SportsArticle", "excludedActions": ["SportsArticle"]}
    with pytest.raises(HttpResponseError) as caught:
        client.rank_multi_slot({"actions": ACTIONS, "slots": [excluded_baseline]})
    assert (caught.value.status_code, caught.value.error.code) == (400, "InvalidRankRequest")
    with pytest.raises(HttpResponseError) as caught:
        client.reward_multi_slot("later", {"reward": [{"slotId": "Footer", "value": 1.0}]})
    assert (caught.value.status_code, caught.value.error.code) == (400, "InvalidRewardRequest")
    with pytest.raises(ResourceNotFoundError):
        client.reward_multi_slot("never-ranked", {"reward": [{"slotId": "Side Bar", "value": 1.0}]})
    with pytest.raises(ResourceNotFoundError):
        client.activate_multi_slot("never-ranked")
