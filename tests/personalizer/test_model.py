"""`GET/PUT/DELETE model` and `GET model/properties`: the JSON export, its import, the reset."""

from __future__ import annotations

from typing import Any

import orjson
import pytest
from fastapi.testclient import TestClient

from service.personalizer.service import Personalizer
from tests.personalizer.conftest import BASE, event_count, rank_body


def _learn(client: TestClient, rounds: int = 6) -> None:
    for i in range(rounds):
        body = client.post(f"{BASE}/rank", json=rank_body(eventId=f"m{i}")).json()
        value = 1.0 if body["rewardActionId"] == "y" else 0.0
        assert client.post(f"{BASE}/events/m{i}/reward", json={"value": value}).status_code == 204


def _export(client: TestClient) -> dict[str, Any]:
    response = client.get(f"{BASE}/model")
    assert response.status_code == 200
    assert response.headers["content-type"].startswith("application/json")
    out: dict[str, Any] = response.json()
    return out


def _probabilities(client: TestClient, event_id: str) -> dict[str, float]:
    ranking = client.post(f"{BASE}/rank", json=rank_body(eventId=event_id)).json()["ranking"]
    return {r["id"]: r["probability"] for r in ranking}


def test_the_export_holds_the_learned_weights_and_settings_and_imports_back_exactly(
    client: TestClient,
) -> None:
    _learn(client)
    exported = _export(client)
    assert exported["format"] == "pgs.personalizer.model" and exported["formatVersion"] == 1
    assert exported["settings"]["bits"] == 18 and exported["settings"]["interactions"] == [["*", "*"]]
    assert exported["theta"]["dimension"] == 2**18
    assert len(exported["theta"]["indices"]) == len(exported["theta"]["values"]) > 0
    learned = _probabilities(client, "before-reset")

    assert client.delete(f"{BASE}/model").status_code == 204
    assert all(abs(p - 1 / 3) < 1e-12 for p in _probabilities(client, "after-reset").values())

    put = client.put(
        f"{BASE}/model", content=orjson.dumps(exported), headers={"content-type": "application/octet-stream"}
    )
    assert put.status_code == 204, put.text
    assert _probabilities(client, "after-import") == pytest.approx(learned, abs=1e-12)
    again = _export(client)
    assert again["theta"] == exported["theta"] and again["settings"] == exported["settings"]
    assert again["baselineValue"] == exported["baselineValue"]


def test_an_import_can_change_bits_and_interactions_with_the_weights(client: TestClient) -> None:
    doc = _export(client)
    doc["settings"]["bits"] = 4
    doc["settings"]["interactions"] = [["user", "topic"]]
    doc["theta"] = {"dimension": 16, "indices": [1, 5], "values": [0.5, -0.25]}
    assert client.put(f"{BASE}/model", json=doc).status_code == 204
    configuration = client.get(f"{BASE}/configurations/service").json()
    assert (configuration["bits"], configuration["interactions"]) == (4, [["user", "topic"]])
    assert _export(client)["theta"] == doc["theta"]


BAD_MODELS = [
    (b"\x00VW model", "model"),
    (orjson.dumps({"format": "something else"}), "format"),
    (orjson.dumps(["not", "an", "object"]), "format"),
]


def _broken(change: str) -> dict[str, Any]:
    doc: dict[str, Any] = {
        "format": "pgs.personalizer.model",
        "formatVersion": 1,
        "settings": {"bits": 4, "interactions": [["*", "*"]], "learningRate": 0.5,
                     "objective": "probability", "baseline": "running_mean", "baselineRate": 0.05},
        "baselineValue": 0.0,
        "theta": {"dimension": 16, "indices": [1], "values": [0.5]},
    }  # fmt: skip
    if change == "formatVersion":
        doc["formatVersion"] = 2
    elif change == "settings.bits":
        doc["settings"]["bits"] = 40
    elif change == "theta.dimension":
        doc["theta"]["dimension"] = 32
    elif change == "theta.indices":
        doc["theta"]["indices"] = [16]
    elif change == "repeated":
        doc["theta"] = {"dimension": 16, "indices": [1, 1], "values": [0.5, 0.5]}
    elif change == "theta":
        doc["theta"]["values"] = []
    elif change == "settings.learningRate":
        doc["settings"]["learningRate"] = -1
    elif change == "settings.objective":
        doc["settings"]["objective"] = "vw"
    elif change == "settings.interactions":
        doc["settings"]["interactions"] = [["only one"]]
    return doc


@pytest.mark.parametrize(
    "change",
    ["formatVersion", "settings.bits", "theta.dimension", "theta.indices", "repeated", "theta",
     "settings.learningRate", "settings.objective", "settings.interactions"],
)  # fmt: skip
def test_a_bad_model_is_refused_with_400_naming_the_field_and_changes_nothing(
    client: TestClient, change: str
) -> None:
    _learn(client, 3)
    before = _export(client)
    response = client.put(f"{BASE}/model", json=_broken(change))
    assert response.status_code == 400
    error = response.json()["error"]
    assert error["code"] == "BadRequest"
    assert error["target"] == ("theta.indices" if change == "repeated" else change)
    after = _export(client)
    assert {k: v for k, v in after.items() if k != "exportedAt"} == {
        k: v for k, v in before.items() if k != "exportedAt"
    }


@pytest.mark.parametrize(("raw", "target"), BAD_MODELS)
def test_a_body_that_is_not_our_export_is_refused(client: TestClient, raw: bytes, target: str) -> None:
    response = client.put(f"{BASE}/model", content=raw)
    assert response.status_code == 400
    assert response.json()["error"]["target"] == target


def test_reset_keeps_the_events_and_an_open_event_is_learned_from_with_the_new_theta(
    client: TestClient, loops: Personalizer
) -> None:
    _learn(client, 4)
    client.post(f"{BASE}/rank", json=rank_body(eventId="open"))
    events = event_count(loops)
    version = _export(client)["version"]
    assert client.delete(f"{BASE}/model").status_code == 204
    assert event_count(loops) == events
    reset = _export(client)
    assert reset["theta"]["indices"] == [] and reset["baselineValue"] == 0.0
    assert reset["version"] == version + 1
    assert client.post(f"{BASE}/events/open/reward", json={"value": 1.0}).status_code == 204
    assert len(_export(client)["theta"]["indices"]) > 0


def test_model_properties_report_the_creation_of_the_current_theta_and_its_last_update(
    client: TestClient,
) -> None:
    first = client.get(f"{BASE}/model/properties").json()
    assert set(first) == {"creationTime", "lastModifiedTime"}
    assert first["creationTime"] == first["lastModifiedTime"]
    _learn(client, 2)
    learned = client.get(f"{BASE}/model/properties").json()
    assert learned["creationTime"] == first["creationTime"]
    assert learned["lastModifiedTime"] > first["lastModifiedTime"]
    client.delete(f"{BASE}/model")
    reset = client.get(f"{BASE}/model/properties").json()
    assert reset["creationTime"] > learned["lastModifiedTime"]
    assert reset["lastModifiedTime"] == reset["creationTime"]
