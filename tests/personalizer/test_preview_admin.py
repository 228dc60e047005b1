"""The administration routes under both shapes over plain HTTP: `model`, `logs`, `evaluations`
(the preview's PUT by id, pages and daily series) and /v1.0's `configurations/policy`."""

from __future__ import annotations

from datetime import timedelta
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import func, select

from service.app import create_app
from service.config import Settings
from service.db import transaction, utcnow
from service.personalizer.models import PersonalizerEvent
from service.personalizer.service import Personalizer
from tests.personalizer.conftest import BASE, assert_error, rank_body, run_one

ROOT = "/personalizer"
Q = "?api-version=2022-09-01-preview"
VERSION = {"api-version": "2022-09-01-preview"}  # for calls with params=, which replace a URL's query


def _iso(seconds_from_now: float) -> str:
    return (utcnow() + timedelta(seconds=seconds_from_now)).isoformat().replace("+00:00", "Z")


def _without_time(export: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in export.items() if k != "exportedAt"}


def _simulate(client: TestClient, rounds: int) -> None:
    """Two user types with a preferred action each: reward 1 for it, else 0."""
    rng = np.random.default_rng(3)
    for i in range(rounds):
        user = "a" if rng.random() < 0.5 else "b"
        body = rank_body(eventId=f"e{i}", contextFeatures=[{"user": {"type": user}}])
        chosen = client.post(f"{ROOT}/rank{Q}", json=body).json()["rewardActionId"]
        value = 1.0 if chosen == {"a": "x", "b": "z"}[user] else 0.0
        assert client.post(f"{ROOT}/events/e{i}/reward{Q}", json={"value": value}).status_code == 204


def _evaluation(**extra: Any) -> dict[str, Any]:
    return {"name": "week", "startTime": _iso(-3 * 86400), "endTime": _iso(3600), **extra}


def test_the_model_is_exported_imported_and_reset_through_the_preview_on_the_v1_loop(
    client: TestClient,
) -> None:
    _simulate(client, 30)
    exported = client.get(f"{ROOT}/model{Q}&signed=false")
    assert exported.status_code == 200 and exported.headers["content-type"] == "application/json"
    doc = exported.json()
    assert _without_time(doc) == _without_time(client.get(f"{BASE}/model").json())
    assert doc["theta"]["indices"]  # it learned

    assert client.delete(f"{ROOT}/model{Q}").status_code == 204
    assert client.get(f"{BASE}/model").json()["theta"]["indices"] == []
    put = client.put(
        f"{ROOT}/model{Q}", content=exported.content, headers={"content-type": "application/octet-stream"}
    )
    assert (put.status_code, put.content) == (204, b"")
    assert client.get(f"{ROOT}/model{Q}").json()["theta"] == doc["theta"]
    properties = client.get(f"{ROOT}/model/properties{Q}").json()
    assert set(properties) == {"creationTime", "lastModifiedTime"}
    assert properties == client.get(f"{BASE}/model/properties").json()


BAD_MODELS: list[tuple[str, bytes, str]] = [
    ("not JSON", b"\x00VW model", "not JSON"),
    ("another format", b'{"format": "vw"}', "format"),
    ("theta of the wrong size", b"", "theta.dimension"),
]


@pytest.mark.parametrize(
    ("raw", "words"), [(r, w) for _, r, w in BAD_MODELS], ids=[n for n, _, _ in BAD_MODELS]
)
def test_a_bad_model_document_is_400_and_changes_nothing(client: TestClient, raw: bytes, words: str) -> None:
    _simulate(client, 10)
    before = client.get(f"{ROOT}/model{Q}").json()
    if not raw:  # a real export with one field broken
        broken = {**before, "theta": {**before["theta"], "dimension": 7}}
        response = client.put(f"{ROOT}/model{Q}", json=broken)
    else:
        response = client.put(f"{ROOT}/model{Q}", content=raw)
    assert_error(response, 400, "BadRequest", words)
    assert _without_time(client.get(f"{ROOT}/model{Q}").json()) == _without_time(before)


def test_a_signed_model_is_400_naming_the_json_export(client: TestClient) -> None:
    assert_error(client.get(f"{ROOT}/model{Q}&signed=true"), 400, "BadRequest", "signed=false")
    assert_error(client.get(f"{BASE}/model?signed=true"), 400, "BadRequest", "Signed model")


def test_the_log_properties_and_deletion_through_the_preview(client: TestClient, loops: Personalizer) -> None:
    assert client.get(f"{ROOT}/logs/properties{Q}").json() == {"dateRange": {"from": None, "to": None}}
    _simulate(client, 5)
    dates = client.get(f"{ROOT}/logs/properties{Q}").json()["dateRange"]
    assert dates["from"] <= dates["to"] and dates == client.get(f"{BASE}/logs/properties").json()["dateRange"]
    deleted = client.delete(f"{ROOT}/logs{Q}")
    assert (deleted.status_code, deleted.content) == (204, b"")
    with loops.sessions() as session:
        assert session.scalar(select(func.count()).select_from(PersonalizerEvent)) == 0


def test_an_evaluation_is_put_by_its_id_once_and_read_by_either_shape(client: TestClient) -> None:
    created = client.put(f"{ROOT}/evaluations/week-1{Q}", json=_evaluation(enablePolicyOptimization=True))
    assert created.status_code == 200, created.text
    assert created.json()["id"] == "week-1" and created.json()["status"] == "Running"
    assert created.json()["evaluationType"] == "Manual"
    assert_error(
        client.put(f"{ROOT}/evaluations/week-1{Q}", json=_evaluation(name="again")),
        409,
        "EvaluationAlreadyExists",
        "week-1",
    )
    v1 = client.get(f"{BASE}/evaluations/week-1")
    assert v1.status_code == 200 and v1.json()["name"] == "week" and v1.json()["status"] == "pending"
    # A v1.0 evaluation's id (the service's) is the preview's id too.
    v1_id = client.post(f"{BASE}/evaluations", json={**_evaluation(name="v1"), "policies": []}).json()["id"]
    assert (
        client.get(f"{ROOT}/evaluations/{v1_id}{Q}&startTime={_iso(-86400)}&endTime={_iso(0)}").status_code
        == 200
    )
    assert client.delete(f"{ROOT}/evaluations/week-1{Q}").status_code == 204
    assert client.get(f"{BASE}/evaluations/week-1").status_code == 404


BAD_EVALUATIONS: list[tuple[str, dict[str, Any], str]] = [
    ("no name", {"startTime": _iso(-60), "endTime": _iso(60)}, "name"),
    ("no endTime", {"name": "n", "startTime": _iso(-60)}, "endTime"),
    ("start after end", {"name": "n", "startTime": _iso(60), "endTime": _iso(-60)}, "startTime"),
    ("a bad policy", _evaluation(policies=[{"name": "p", "arguments": "--cats 4"}]), "policies[0].arguments"),
    ("too long a name", _evaluation(name="n" * 257), "name"),
]


@pytest.mark.parametrize(
    ("body", "words"), [(b, w) for _, b, w in BAD_EVALUATIONS], ids=[n for n, _, _ in BAD_EVALUATIONS]
)
def test_bad_evaluation_contracts_are_400_and_create_nothing(
    client: TestClient, body: dict[str, Any], words: str
) -> None:
    assert_error(client.put(f"{ROOT}/evaluations/e{Q}", json=body), 400, "BadRequest", words)
    assert client.get(f"{ROOT}/evaluations{Q}").json() == {"value": []}


def test_too_long_an_evaluation_id_is_400(client: TestClient) -> None:
    assert_error(
        client.put(f"{ROOT}/evaluations/{'i' * 257}{Q}", json=_evaluation()), 400, "BadRequest", "256"
    )


def test_an_unknown_evaluation_is_404_in_both_shapes(client: TestClient) -> None:
    series = f"&startTime={_iso(-60)}&endTime={_iso(60)}"
    assert_error(client.get(f"{ROOT}/evaluations/nope{Q}{series}"), 404, "ResourceNotFound", "nope")
    assert_error(client.delete(f"{ROOT}/evaluations/nope{Q}"), 404, "ResourceNotFound", "nope")
    assert_error(client.get(f"{BASE}/evaluations/nope"), 404, "ResourceNotFound", "nope")


BAD_SERIES: list[tuple[str, str, str]] = [
    ("no startTime", f"&endTime={_iso(60)}", "startTime"),
    ("no endTime", f"&startTime={_iso(-60)}", "endTime"),
    ("start after end", f"&startTime={_iso(60)}&endTime={_iso(-60)}", "startTime"),
    ("a 5-minute interval", f"&startTime={_iso(-60)}&endTime={_iso(60)}&intervalInMinutes=5", "1440"),
    ("another window", f"&startTime={_iso(-60)}&endTime={_iso(60)}&window=Sliding", "window"),
]


@pytest.mark.parametrize(
    ("query", "words"), [(q, w) for _, q, w in BAD_SERIES], ids=[n for n, _, _ in BAD_SERIES]
)
def test_bad_series_queries_are_400(client: TestClient, query: str, words: str) -> None:
    client.put(f"{ROOT}/evaluations/e{Q}", json=_evaluation())
    assert_error(client.get(f"{ROOT}/evaluations/e{Q}{query}"), 400, "BadRequest", words)


def test_evaluations_are_listed_in_pages_newest_first_and_filtered(client: TestClient) -> None:
    for name in ("a", "b", "c"):
        assert client.put(f"{ROOT}/evaluations/{name}{Q}", json=_evaluation(name=name)).status_code == 200
    first = client.get(f"{ROOT}/evaluations{Q}&maxpagesize=2").json()
    assert [e["id"] for e in first["value"]] == ["c", "b"]
    assert set(first["value"][0]) == {
        "id",
        "name",
        "startTime",
        "endTime",
        "creationTime",
        "status",
        "evaluationType",
    }
    second = client.get(first["nextLink"]).json()
    assert [e["id"] for e in second["value"]] == ["a"] and "nextLink" not in second
    top = client.get(f"{ROOT}/evaluations{Q}&top=2&skip=1&maxpagesize=1").json()
    assert [e["id"] for e in top["value"]] == ["b"]
    assert [e["id"] for e in client.get(top["nextLink"]).json()["value"]] == ["a"]
    manual = client.get(
        f"{ROOT}/evaluations", params={**VERSION, "filter": "evaluationType eq 'Manual'"}
    ).json()
    assert len(manual["value"]) == 3
    assert client.get(
        f"{ROOT}/evaluations", params={**VERSION, "filter": "evaluationType eq 'Auto'"}
    ).json() == {"value": []}
    assert_error(
        client.get(f"{ROOT}/evaluations", params={**VERSION, "filter": "name eq 'a'"}),
        400,
        "BadRequest",
        "filter",
    )


def test_an_evaluations_content_is_a_daily_series_expanding_or_rolling(
    client: TestClient, loops: Personalizer
) -> None:
    _simulate(client, 60)
    with transaction(loops.sessions) as session:  # the first half ranked a day earlier
        first_half = [f"e{i}" for i in range(30)]
        for event in session.scalars(
            select(PersonalizerEvent).where(PersonalizerEvent.event_id.in_(first_half))
        ):
            event.created_at -= timedelta(days=1)
    start = utcnow() - timedelta(days=2)
    body = {"name": "two days", "startTime": start.isoformat(), "endTime": _iso(3600)}
    assert client.put(f"{ROOT}/evaluations/two{Q}", json=body).status_code == 200
    assert run_one(loops) is not None
    window = {"startTime": start.isoformat(), "endTime": _iso(7200)}

    expanding = client.get(f"{ROOT}/evaluations/two", params={**VERSION, **window}).json()
    assert expanding["status"] == "Succeeded"
    content = expanding["content"]
    assert content["intervalInMinutes"] == 1440 and content["startTime"] == window["startTime"].replace(
        "+00:00", "Z"
    )
    online = next(p for p in content["value"] if p["policySource"] == "Online")
    assert [p["policySource"] for p in content["value"]][:3] == ["Online", "Baseline", "Random"]
    points = online["timeseries"]["data"]
    assert len(points) == 2  # the two days that hold events
    mean = online["summary"]["expectedReward"]
    low, high = online["summary"]["confidenceInterval"]
    assert low <= mean <= high
    assert points[-1]["expectedReward"] == pytest.approx(mean)  # expanding: the last is the whole
    assert online["estimates"]["ips"]["estimate"] == pytest.approx(mean)

    rolling = client.get(f"{ROOT}/evaluations/two", params={**VERSION, **window, "window": "Rolling"}).json()
    days = next(p for p in rolling["content"]["value"] if p["policySource"] == "Online")["timeseries"]["data"]
    assert days[0] == points[0]  # the first day alone, either way
    with loops.sessions() as session:
        events = {e.event_id: e.applied_reward for e in session.scalars(select(PersonalizerEvent))}
    assert days[1]["expectedReward"] == pytest.approx(np.mean([events[f"e{i}"] for i in range(30, 60)]))

    # A window that selects the second day only.
    later = {"startTime": (start + timedelta(days=1)).isoformat(), "endTime": window["endTime"]}
    second = client.get(f"{ROOT}/evaluations/two", params={**VERSION, **later}).json()["content"]["value"][0]
    assert second["summary"]["expectedReward"] == pytest.approx(days[1]["expectedReward"])


def test_v1_serves_the_policy_shared_with_the_preview(client: TestClient) -> None:
    default = client.get(f"{BASE}/configurations/policy")
    assert default.status_code == 200
    assert default.json() == {"name": "default", "arguments": "--cb_explore_adf --epsilon 0.2 -b 18 -q ::"}
    put = client.put(
        f"{BASE}/configurations/policy",
        json={"name": "mine", "arguments": "--cb_explore_adf --epsilon 0.1 -b 12"},
    )
    assert put.json() == {"name": "mine", "arguments": "--cb_explore_adf --epsilon 0.1 -b 12"}
    assert client.get(f"{ROOT}/configurations/policy{Q}").json() == put.json()
    # The policy's epsilon is a fraction in both; the v1.0 configuration reports the percentage.
    assert client.get(f"{BASE}/configurations/service").json()["explorationPercentage"] == 10.0
    assert_error(
        client.put(f"{BASE}/configurations/policy", json={"name": "p", "arguments": "--cats 4"}),
        400,
        "InvalidPolicyConfiguration",
        "--cats",
    )
    assert client.get(f"{ROOT}/configurations/policy{Q}").json() == put.json()
    reset = client.delete(f"{BASE}/configurations/policy")
    assert reset.json() == {"name": "default", "arguments": "--cb_explore_adf --epsilon 0.1 -b 18 -q ::"}


def test_a_clients_evaluation_id_is_its_loops(database_url: str, make_key: Any) -> None:
    with TestClient(create_app(Settings(database_url=database_url, auth="required"))) as secured:
        first, second = ({"Ocp-Apim-Subscription-Key": make_key(n)} for n in ("first", "second"))
        for headers in (first, second):  # the same id in two loops: two evaluations
            response = secured.put(f"{ROOT}/evaluations/week-1{Q}", json=_evaluation(), headers=headers)
            assert response.status_code == 200, response.text
        assert secured.delete(f"{ROOT}/evaluations/week-1{Q}", headers=first).status_code == 204
        assert secured.get(f"{BASE}/evaluations/week-1", headers=second).status_code == 200
        assert secured.get(f"{BASE}/evaluations/week-1", headers=first).status_code == 404


def test_apply_from_evaluation_sets_a_candidates_settings_and_the_current_models_theta(
    client: TestClient, loops: Personalizer
) -> None:
    _simulate(client, 40)
    scored = client.get(f"{BASE}/model").json()
    custom = {"name": "custom", "arguments": "--cb_explore_adf --epsilon 0.1 -l 1 -b 12 -q ::"}
    client.put(f"{ROOT}/evaluations/ev{Q}", json=_evaluation(policies=[custom]))
    pending = client.post(
        f"{ROOT}/configurations/applyFromEvaluation{Q}", json={"evaluationId": "ev", "policyName": "custom"}
    )
    assert_error(pending, 400, "BadRequest", "completed")
    assert run_one(loops) is not None

    applied = client.post(
        f"{ROOT}/configurations/applyFromEvaluation{Q}", json={"evaluationId": "ev", "policyName": "custom"}
    )
    assert (applied.status_code, applied.content) == (204, b"")
    config = client.get(f"{BASE}/configurations/service").json()
    assert (config["bits"], config["interactions"], config["explorationPercentage"]) == (
        12,
        [["*", "*"]],
        10.0,
    )
    assert config["learningRate"] == 1.0
    assert client.get(f"{BASE}/configurations/policy").json()["name"] == "custom"
    # The weights it learned while it was scored (tests/personalizer/test_rollout.py checks them).
    assert client.get(f"{BASE}/model").json()["theta"]["indices"]

    # The current model: the settings and the theta the evaluation copied come back (through /v1.0).
    url = f"{BASE}/configurations/applyFromEvaluation"
    assert client.post(url, json={"evaluationId": "ev", "policyName": "Current model"}).status_code == 204
    restored = client.get(f"{BASE}/model").json()
    assert restored["theta"] == scored["theta"] and restored["settings"]["bits"] == 18
    assert client.post(url, json={"evaluationId": "ev", "policyName": "Online policy"}).status_code == 204
    assert client.get(f"{BASE}/model").json()["theta"] == scored["theta"]  # the online policy: unchanged


APPLY_ERRORS: list[tuple[dict[str, Any], int, str, str]] = [
    ({"evaluationId": "nope", "policyName": "custom"}, 404, "ResourceNotFound", "nope"),
    ({"evaluationId": "ev", "policyName": "other"}, 404, "LearningSettingsNotFound", "other"),
    ({"evaluationId": "ev", "policyName": "Baseline"}, 400, "BadRequest", "reference policy"),
    ({"evaluationId": "ev", "policyName": "Random"}, 400, "BadRequest", "reference policy"),
    ({"evaluationId": "ev"}, 400, "BadRequest", "policyName"),
]


@pytest.mark.parametrize(("body", "status", "code", "words"), APPLY_ERRORS)
def test_apply_from_evaluation_refusals_change_nothing(
    client: TestClient, loops: Personalizer, body: dict[str, Any], status: int, code: str, words: str
) -> None:
    client.put(
        f"{ROOT}/evaluations/ev{Q}", json=_evaluation(policies=[{"name": "custom", "arguments": "-b 12"}])
    )
    run_one(loops)
    before = client.get(f"{BASE}/configurations/service").json()
    assert_error(client.post(f"{ROOT}/configurations/applyFromEvaluation{Q}", json=body), status, code, words)
    assert client.get(f"{BASE}/configurations/service").json() == before
