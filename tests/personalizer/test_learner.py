"""A loop's learner (service/learners.py): a new loop's default, its steps against the maths in
process, its state in the model file, and bad settings refused with 400 changing nothing."""

from __future__ import annotations

from typing import Any

import numpy as np
import orjson
import pytest
from fastapi.testclient import TestClient

from service.personalizer import learning
from service.personalizer.service import Personalizer
from service.rl.learner import LearnerSettings, LearnerState, sparse_regression_update
from tests.personalizer.conftest import BASE, assert_error, configure, rank_body
from tests.policies.conftest import snapshot

RECOMMENDED = {"kind": "softmax_regression", "learning_rate": 0.5, "temperature": 10.0, "epsilon": 0.05,
               "baseline_rate": 0.1}  # fmt: skip


def _rank_and_reward(client: TestClient, event_id: str, calories: float) -> tuple[dict[str, Any], float]:
    body = rank_body(eventId=event_id)
    body["actions"][0]["features"].append({"calories": calories})
    answer = client.post(f"{BASE}/rank", json=body).json()
    value = 1.0 if answer["rewardActionId"] == "x" else 0.0
    assert client.post(f"{BASE}/events/{event_id}/reward", json={"value": value}).status_code == 204
    return {**body, "chosen": [a["id"] for a in body["actions"]].index(answer["rewardActionId"])}, value


def test_a_new_loop_learns_by_the_recommended_learner_as_the_maths_does(client: TestClient) -> None:
    """Raw numeric features in the hundreds: theta after each reward is the sparse update's."""
    assert client.get(f"{BASE}/configurations/service").json()["learner"] == RECOMMENDED
    maths = learning.LoopMaths(
        bits=18, interactions=(("*", "*"),), learning_rate=0.5, objective="probability",
        baseline_kind="none", baseline_rate=0.1, exploration_percentage=20.0, learner=LearnerSettings(),
    )  # fmt: skip
    theta, state = np.zeros(1 << 18), LearnerState.zeros(1 << 18)
    for i in range(8):
        body, value = _rank_and_reward(client, f"e{i}", 100.0 * (i + 3))
        rows = learning.rows_of(maths, body["contextFeatures"], body["actions"])
        indices, values = rows.row(body["chosen"])
        sparse_regression_update(LearnerSettings(), theta, state, indices, values, value)
    exported = client.get(f"{BASE}/model").json()
    nonzero = np.flatnonzero(theta)
    assert exported["theta"]["indices"] == nonzero.tolist()
    np.testing.assert_allclose(exported["theta"]["values"], theta[nonzero], rtol=1e-12)
    assert exported["settings"]["learner"] == RECOMMENDED
    assert exported["learnerState"]["count"] == 8.0


def test_the_model_file_carries_the_learner_and_its_state_back(client: TestClient) -> None:
    for i in range(5):
        _rank_and_reward(client, f"m{i}", 250.0)
    exported = client.get(f"{BASE}/model").json()
    assert client.delete(f"{BASE}/model").status_code == 204
    assert client.get(f"{BASE}/model").json()["learnerState"] is None  # a reset starts the state over
    raw = orjson.dumps(exported)
    assert (
        client.put(f"{BASE}/model", content=raw, headers={"content-type": "application/json"}).status_code
        == 204
    )
    again = client.get(f"{BASE}/model").json()
    assert again["learnerState"] == exported["learnerState"] and again["theta"] == exported["theta"]


def test_configuring_another_kind_starts_the_state_afresh(client: TestClient) -> None:
    _rank_and_reward(client, "a", 300.0)
    assert client.get(f"{BASE}/model").json()["learnerState"] is not None
    changed = configure(client, learner={"kind": "policy_gradient"})
    assert changed["learner"]["kind"] == "policy_gradient"
    assert client.get(f"{BASE}/model").json()["learnerState"] is None
    _rank_and_reward(client, "b", 300.0)  # the policy gradient learns too
    assert client.get(f"{BASE}/model").json()["learnerState"]["count"] == 1.0


@pytest.mark.parametrize(
    "learner", [{"kind": "vw"}, {"learning_rate": 0}, {"temperature": "hot"}, {"epsilon": 2}, {"lambda": 1}]
)
def test_bad_learner_settings_get_400_and_change_nothing(
    learner: dict[str, Any], client: TestClient, database_url: str
) -> None:
    client.get(f"{BASE}/configurations/service")  # the loop exists
    before = snapshot(database_url)
    body = {"rewardWaitTime": "PT10M", "defaultReward": 0.0, "rewardAggregation": "earliest",
            "explorationPercentage": 20, "logRetentionDays": 90, "learner": learner}  # fmt: skip
    response = client.put(f"{BASE}/configurations/service", json=body)
    assert response.status_code == 400, response.text
    assert snapshot(database_url) == before


@pytest.mark.parametrize(
    "change",
    [
        {"learnerState": {"indices": [1], "scale": [1.0], "g2": []}},
        {"learnerState": {"indices": [-1], "scale": [1.0], "g2": [1.0], "normSum": 1, "count": 1}},
        {"learnerState": {"indices": [1], "scale": [-1.0], "g2": [1.0], "normSum": 1, "count": 1}},
        {"learnerState": "full"},
        {"settings.learner": {"kind": "vw"}},
    ],
)
def test_a_bad_learner_in_a_model_file_gets_400_and_changes_nothing(
    change: dict[str, Any], client: TestClient, loops: Personalizer, database_url: str
) -> None:
    _rank_and_reward(client, "x", 200.0)
    exported = client.get(f"{BASE}/model").json()
    for key, value in change.items():
        if key.startswith("settings."):
            exported["settings"][key.removeprefix("settings.")] = value
        else:
            exported[key] = value
    before = snapshot(database_url)
    response = client.put(
        f"{BASE}/model", content=orjson.dumps(exported), headers={"content-type": "application/json"}
    )
    assert_error(response, 400, "BadRequest")
    assert snapshot(database_url) == before


def test_the_policy_s_vw_flags_set_the_loop_s_learner_and_are_reported(client: TestClient) -> None:
    arguments = "--cb_explore_adf --epsilon 0.1 --softmax --lambda 4 -l 0.1 -q ::"
    put = client.put(f"{BASE}/configurations/policy", json={"name": "soft", "arguments": arguments})
    assert put.status_code == 200, put.text
    assert put.json()["arguments"] == "--cb_explore_adf --epsilon 0.1 -b 18 -q :: --softmax --lambda 4 -l 0.1"
    learner = client.get(f"{BASE}/configurations/service").json()["learner"]
    assert (learner["kind"], learner["temperature"], learner["learning_rate"]) == (
        "softmax_regression",
        4.0,
        0.1,
    )
    reset = client.delete(f"{BASE}/configurations/policy").json()
    assert reset["arguments"] == "--cb_explore_adf --epsilon 0.1 -b 18 -q ::"
    assert client.get(f"{BASE}/configurations/service").json()["learner"] == RECOMMENDED
