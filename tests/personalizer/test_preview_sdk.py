"""Azure Personalizer's official SDK of the newer API shape (`azure-ai-personalizer`, its
`?api-version=2022-09-01-preview`), unchanged, against a real `pgs serve` with API keys required.

The quickstart loop (rank with excluded actions, reward, deferred rank and activate, the service
configuration and the learning settings), the administration client's model, logs and
evaluations, a loop shared with /v1.0 per key, and every error the SDK maps: `HttpResponseError`
(400), `ResourceNotFoundError` (404), `ResourceExistsError` (409), `ClientAuthenticationError` (401).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from datetime import UTC, datetime, timedelta
from typing import Any

import httpx
import pytest
from azure.ai.personalizer import PersonalizerAdministrationClient, PersonalizerClient
from azure.core.credentials import AzureKeyCredential
from azure.core.exceptions import (
    ClientAuthenticationError,
    HttpResponseError,
    ResourceExistsError,
    ResourceNotFoundError,
)
from sqlalchemy import select

from service.db import make_engine, make_sessionmaker
from service.personalizer.models import PersonalizerEvent
from tests.conftest import Server
from tests.personalizer.conftest import BASE, KEY_HEADER

pytestmark = pytest.mark.slow

CONTEXT = [{"timeofday": "Morning"}, {"taste": "sweet"}]
WRONG_KEY = "pgs_0000000000000000_" + "x" * 43


def _actions() -> list[dict[str, Any]]:
    return [
        {"id": "pasta", "features": [{"taste": "salty", "spiceLevel": "medium"}, {"nutritionLevel": 5}]},
        {"id": "ice cream", "features": [{"taste": "sweet", "spiceLevel": "none"}, {"nutritionLevel": 2}]},
        {"id": "juice", "features": [{"taste": "sweet", "spiceLevel": "none"}, {"drink": True}]},
        {"id": "salad", "features": [{"taste": "salty", "spiceLevel": "low"}, {"nutritionLevel": 8}]},
    ]


def _clients(
    server: Server, key: str, **options: Any
) -> tuple[PersonalizerClient, PersonalizerAdministrationClient]:
    credential = AzureKeyCredential(key)
    return (
        PersonalizerClient(server.url, credential, **options),
        PersonalizerAdministrationClient(server.url, credential, **options),
    )


def _events(database_url: str) -> dict[str, PersonalizerEvent]:
    engine = make_engine(database_url)
    try:
        with make_sessionmaker(engine)() as session:
            return {e.event_id: e for e in session.scalars(select(PersonalizerEvent))}
    finally:
        engine.dispose()


def test_the_quickstart_loop_rank_reward_activate_the_configuration_and_the_policy(
    secured_server: Server, make_key: Callable[[str], str], database_url: str
) -> None:
    client, admin = _clients(secured_server, make_key("shop"))
    response = client.rank({"actions": _actions(), "contextFeatures": CONTEXT, "excludedActions": ["juice"]})
    assert response["rewardActionId"] == response["ranking"][0]["id"] != "juice"
    assert {r["id"]: r["probability"] for r in response["ranking"]}["juice"] == 0.0
    assert abs(sum(r["probability"] for r in response["ranking"]) - 1.0) < 1e-9
    assert client.reward(response["eventId"], {"value": 1.0}) is None

    deferred = client.rank({"actions": _actions(), "contextFeatures": CONTEXT, "deferActivation": True})
    assert client.activate(deferred["eventId"]) is None
    client.reward(deferred["eventId"], {"value": 0.5})

    config = admin.get_service_configuration()
    assert (config["rewardWaitTime"], config["explorationPercentage"]) == ("PT10M", 0.2)
    assert config["learningMode"] == "Online" and config["modelRetrainDays"] == 0
    updated = admin.update_service_configuration(
        {**config, "rewardWaitTime": "PT1S", "defaultReward": -1.0, "explorationPercentage": 0.3}
    )
    assert (updated["rewardWaitTime"], updated["defaultReward"], updated["explorationPercentage"]) == (
        "PT1S",
        -1.0,
        0.3,
    )
    assert admin.get_service_configuration() == updated

    policy = admin.get_policy()
    assert policy == {"name": "default", "arguments": "--cb_explore_adf --epsilon 0.3 -b 18 -q ::"}
    arguments = "--cb_explore_adf --epsilon 0.2 --power_t 0 -l 0.001 --cb_type mtr -q :: -b 16"
    changed = admin.update_policy({"name": "myPersonalizer", "arguments": arguments})
    assert changed == {
        "name": "myPersonalizer",
        "arguments": "--cb_explore_adf --epsilon 0.2 -b 16 -q :: -l 0.001 --power_t 0 --cb_type mtr",
    }
    assert admin.get_policy() == changed
    after = admin.get_service_configuration()
    assert (after["bits"], after["explorationPercentage"], after["interactions"]) == (16, 0.2, [["*", "*"]])
    assert admin.reset_policy() == {
        "name": "default",
        "arguments": "--cb_explore_adf --epsilon 0.2 -b 18 -q ::",
    }

    # The server's worker gives the default reward once the window closed, to the shown event only.
    client.rank({"actions": _actions(), "contextFeatures": CONTEXT, "eventId": "shown"})
    client.rank(
        {"actions": _actions(), "contextFeatures": CONTEXT, "eventId": "hidden", "deferActivation": True}
    )
    deadline = time.monotonic() + 90  # fail-safe: the loop ends when the event happens
    while time.monotonic() < deadline and _events(database_url)["shown"].applied_at is None:
        time.sleep(0.2)
    events = _events(database_url)
    assert (events["shown"].applied_reward, events["shown"].reward_source) == (-1.0, "default")
    assert events["hidden"].applied_at is None
    assert events[response["eventId"]].applied_reward == 1.0
    assert events[deferred["eventId"]].applied_reward == 0.5


def test_a_keys_loop_is_shared_by_both_shapes_and_each_key_has_its_own(
    secured_server: Server, make_key: Callable[[str], str]
) -> None:
    key = make_key("both")
    client, admin = _clients(secured_server, key)
    ranked = httpx.post(
        f"{secured_server.url}{BASE}/rank",
        headers={KEY_HEADER: key},
        json={"actions": _actions(), "eventId": "from-v1"},
    )
    assert ranked.status_code == 201
    client.reward("from-v1", {"value": 1.0})  # the v1.0 event, rewarded through the newer shape
    with pytest.raises(HttpResponseError) as caught:
        client.rank({"actions": _actions(), "eventId": "from-v1"})
    assert "already used" in caught.value.error.message
    admin.update_policy({"name": "p", "arguments": "--cb_explore_adf -b 12"})
    v1 = httpx.get(f"{secured_server.url}{BASE}/configurations/service", headers={KEY_HEADER: key}).json()
    assert (v1["bits"], v1["interactions"], v1["explorationPercentage"]) == (12, [], 20.0)

    other, _ = _clients(secured_server, make_key("other"))
    other.rank({"actions": _actions(), "eventId": "from-v1"})  # another key, another loop: not a repeat
    with pytest.raises(ResourceNotFoundError):
        other.activate("only-in-first-loop")


def test_the_sdk_maps_every_error(secured_server: Server, make_key: Callable[[str], str]) -> None:
    client, admin = _clients(secured_server, make_key("errors"))
    too_many = [{"id": f"a{i}", "features": [{"i": i}]} for i in range(51)]
    with pytest.raises(HttpResponseError) as caught:
        client.rank({"actions": too_many})
    assert caught.value.status_code == 400
    assert (caught.value.error.code, "at most 50" in caught.value.error.message) == ("BadRequest", True)

    with pytest.raises(HttpResponseError) as caught:
        client.rank({"actions": []})
    assert (caught.value.status_code, caught.value.error.code) == (400, "BadRequest")

    client.rank({"actions": _actions(), "eventId": "once"})
    with pytest.raises(HttpResponseError) as caught:
        client.rank({"actions": _actions(), "eventId": "once"})
    assert caught.value.status_code == 400 and "already used" in caught.value.error.message

    with pytest.raises(HttpResponseError) as caught:  # this SDK checks nothing itself: the service does
        client.rank({"actions": _actions(), "eventId": "e" * 257})
    assert caught.value.status_code == 400 and "256" in caught.value.error.message

    for call in (lambda: client.reward("unknown", {"value": 1.0}), lambda: client.activate("unknown")):
        with pytest.raises(ResourceNotFoundError) as missing:
            call()
        assert (missing.value.status_code, missing.value.error.code) == (404, "ResourceNotFound")

    client.reward("once", {"value": 1.0})
    client.reward("once", {"value": 0.0})  # a second reward: accepted and ignored, as Personalizer does

    with pytest.raises(HttpResponseError) as caught:
        admin.update_service_configuration({**admin.get_service_configuration(), "explorationPercentage": 20})
    assert (caught.value.status_code, caught.value.error.code) == (400, "BadRequest")
    assert "explorationPercentage" in caught.value.error.message

    with pytest.raises(HttpResponseError) as caught:
        admin.update_policy({"name": "p", "arguments": "--cats 4 --epsilon 0.1"})
    assert (caught.value.status_code, caught.value.error.code) == (400, "InvalidPolicyConfiguration")

    with pytest.raises(HttpResponseError) as caught:
        client.rank_multi_slot({"actions": _actions(), "slots": [{"id": "main", "baselineAction": "nope"}]})
    assert (caught.value.status_code, caught.value.error.code) == (400, "InvalidRankRequest")

    wrong, wrong_admin = _clients(secured_server, WRONG_KEY)
    for call in (lambda: wrong.rank({"actions": _actions()}), wrong_admin.get_service_configuration):
        with pytest.raises(ClientAuthenticationError) as denied:
            call()
        assert (denied.value.status_code, denied.value.error.code) == (401, "401")

    old, _ = _clients(secured_server, WRONG_KEY, api_version="2021-01-01")  # checked before the key
    with pytest.raises(ResourceNotFoundError) as caught:
        old.rank({"actions": _actions()})
    assert caught.value.error.code == "404" and "2022-09-01-preview" in caught.value.error.message


def _export(admin: PersonalizerAdministrationClient) -> dict[str, Any]:
    exported: dict[str, Any] = json.loads(b"".join(admin.export_model()))
    return exported


def test_the_administration_client_exports_imports_and_resets_the_model_and_deletes_the_log(
    secured_server: Server, make_key: Callable[[str], str]
) -> None:
    client, admin = _clients(secured_server, make_key("admin"))
    assert admin.get_log_properties() == {"dateRange": {"from": None, "to": None}}
    for i in range(20):
        ranked = client.rank({"actions": _actions(), "contextFeatures": CONTEXT, "eventId": f"m{i}"})
        client.reward(ranked["eventId"], {"value": 1.0 if ranked["rewardActionId"] == "ice cream" else 0.0})
    dates = admin.get_log_properties()["dateRange"]
    assert dates["from"] is not None and dates["from"] <= dates["to"]

    model = _export(admin)
    assert model["format"] == "pgs.personalizer.model" and model["theta"]["indices"]
    properties = admin.get_model_properties()
    assert set(properties) == {"creationTime", "lastModifiedTime"}
    assert admin.reset_model() is None
    assert _export(admin)["theta"]["indices"] == []
    assert admin.get_model_properties()["creationTime"] > properties["creationTime"]
    assert admin.import_model(json.dumps(model).encode()) is None  # sent as application/octet-stream
    assert _export(admin)["theta"] == model["theta"]

    with pytest.raises(HttpResponseError) as caught:  # Azure's VW file, say: nothing is changed
        admin.import_model(b"\x00binary VW model")
    assert (caught.value.status_code, caught.value.error.code) == (400, "BadRequest")
    assert _export(admin)["theta"] == model["theta"]
    with pytest.raises(HttpResponseError) as caught:
        admin.export_model(signed=True)
    assert caught.value.status_code == 400  # a streamed call: the SDK leaves the error body unread
    assert "signed=false" in json.loads(caught.value.response.read())["error"]["message"]

    assert admin.delete_logs() is None
    assert admin.get_log_properties() == {"dateRange": {"from": None, "to": None}}
    with pytest.raises(ResourceNotFoundError):  # its event is gone with the log
        client.reward("m0", {"value": 1.0})


def test_the_administration_client_creates_lists_reads_and_deletes_evaluations(
    secured_server: Server, make_key: Callable[[str], str]
) -> None:
    client, admin = _clients(secured_server, make_key("evaluations"))
    for i in range(30):
        ranked = client.rank({"actions": _actions(), "contextFeatures": CONTEXT, "eventId": f"v{i}"})
        client.reward(ranked["eventId"], {"value": 1.0 if ranked["rewardActionId"] == "juice" else 0.0})
    start, end = datetime.now(UTC) - timedelta(hours=1), datetime.now(UTC) + timedelta(hours=1)
    policy = {"name": "custom", "arguments": "--cb_explore_adf --epsilon 0.1 -l 1 -q ::"}
    contract = {"name": "first week", "startTime": start.isoformat(), "endTime": end.isoformat()}
    assert admin.create_evaluation("week-1", {**contract, "policies": [policy]}) is None
    with pytest.raises(ResourceExistsError) as exists:
        admin.create_evaluation("week-1", contract)
    assert (exists.value.status_code, exists.value.error.code) == (409, "EvaluationAlreadyExists")
    admin.create_evaluation("week-2", {**contract, "enablePolicyOptimization": True})
    admin.create_evaluation("week-3", contract)

    listed = list(admin.list_evaluations(params={"maxpagesize": 1}))  # three pages, by nextLink
    assert [e["id"] for e in listed] == ["week-3", "week-2", "week-1"]
    assert [e["id"] for e in admin.list_evaluations(top=1, skip=1)] == ["week-2"]

    deadline = time.monotonic() + 90  # the server's worker computes them (fail-safe)
    done: dict[str, Any] = {}
    while time.monotonic() < deadline:
        done = admin.get_evaluation("week-1", start_time=start, end_time=end)
        if done["status"] != "Running":
            break
        time.sleep(0.2)
    assert done["status"] == "Succeeded", done
    assert (done["name"], done["evaluationType"]) == ("first week", "Manual")
    results = {p["name"]: p for p in done["content"]["value"]}
    assert [results[n]["policySource"] for n in ("Online policy", "Baseline", "Random", "custom")] == [
        "Online",
        "Baseline",
        "Random",
        "Custom",
    ]
    online = results["Online policy"]
    assert online["summary"]["expectedReward"] == online["timeseries"]["data"][-1]["expectedReward"]
    assert done["content"]["intervalInMinutes"] == 1440
    rolling = admin.get_evaluation(
        "week-1", start_time=start, end_time=end, interval_in_minutes=1440, window="Rolling"
    )
    assert rolling["content"]["value"][0]["timeseries"] == online["timeseries"]  # one day: the same

    with pytest.raises(HttpResponseError) as caught:
        admin.get_evaluation("week-1", start_time=start, end_time=end, interval_in_minutes=5)
    assert caught.value.status_code == 400 and "intervalInMinutes" in caught.value.error.message
    with pytest.raises(HttpResponseError) as caught:
        admin.create_evaluation("bad", {**contract, "policies": [{"name": "p", "arguments": "--cats 4"}]})
    assert (caught.value.status_code, caught.value.error.code) == (400, "BadRequest")
    with pytest.raises(ResourceNotFoundError):
        admin.get_evaluation("bad", start_time=start, end_time=end)  # nothing was created

    assert admin.apply_from_evaluation({"evaluationId": "week-1", "policyName": "custom"}) is None
    assert admin.get_policy()["name"] == "custom"
    with pytest.raises(ResourceNotFoundError) as missing:
        admin.apply_from_evaluation({"evaluationId": "week-1", "policyName": "nobody"})
    assert missing.value.error.code == "LearningSettingsNotFound"

    assert admin.delete_evaluation("week-1") is None
    with pytest.raises(ResourceNotFoundError) as missing:
        admin.delete_evaluation("week-1")
    assert missing.value.error.code == "ResourceNotFound"
    assert [e["id"] for e in admin.list_evaluations()] == ["week-3", "week-2"]
