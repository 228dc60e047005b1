"""The online learning loop over HTTP: policies, decisions, rewards, theta, history."""

from __future__ import annotations

import math

import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.rl.puck_world import PUCK_WORLD_BAD_THETA


def _hello(client: TestClient, **extra: object) -> dict:
    r = client.post("/v1/policies", json={"template": "hello_world", "init": {"seed": 1}, **extra})
    assert r.status_code == 201, r.text
    return r.json()


def test_create_from_templates_gives_version_zero_and_what_a_client_needs(client: TestClient) -> None:
    hello = _hello(client)
    assert hello["version"] == 0 and hello["features"] == 1
    assert [h["actions"] for h in hello["heads"]] == [["left", "middle", "right"]]
    assert hello["learning_rate"] == 0.1 and hello["objective"] == "probability"
    puck = client.post("/v1/policies", json={"template": "puck_world"}).json()
    assert puck["features"] == 4 and puck["feature_map"] == "puck_direction" and puck["learning_rate"] == 0.5
    assert [h["name"] for h in puck["heads"]] == ["horizontal", "vertical"]
    theta = client.get(f"/v1/policies/{puck['id']}/theta").json()
    assert theta["shape"] == [2, 6] and theta["theta"] == np.asarray(PUCK_WORLD_BAD_THETA).tolist()


def test_template_fields_can_be_overridden(client: TestClient) -> None:
    p = client.post(
        "/v1/policies",
        json={
            "template": "puck_world",
            "learning_rate": 0.25,
            "name": "mine",
            "objective": "log_probability",
        },
    ).json()
    assert (p["learning_rate"], p["name"], p["objective"]) == (0.25, "mine", "log_probability")


def test_fully_specified_policy_with_given_theta_and_bias(client: TestClient) -> None:
    body = {
        "name": "two",
        "features": 2,
        "bias": True,
        "heads": [{"name": "b", "actions": ["x", "y"]}, {"name": "c", "actions": ["p", "q", "r"]}],
        "theta": [[0.0] * 5, [1.0] * 5, [2.0] * 5],
    }
    p = client.post("/v1/policies", json=body).json()
    assert (p["n_features"], p["n_outputs"]) == (3, 5)
    assert client.get(f"/v1/policies/{p['id']}/theta").json()["theta"][2] == [2.0] * 5


def test_seeded_initialisation_is_reproducible(client: TestClient) -> None:
    a, b = _hello(client), _hello(client)
    assert (
        client.get(f"/v1/policies/{a['id']}/theta").json()["theta"]
        == client.get(f"/v1/policies/{b['id']}/theta").json()["theta"]
    )


def test_get_list_patch_delete(client: TestClient) -> None:
    ids = [_hello(client)["id"] for _ in range(3)]
    page = client.get("/v1/policies", params={"limit": 2}).json()
    assert page["total"] == 3 and len(page["items"]) == 2
    assert {
        p["id"] for p in client.get("/v1/policies", params={"offset": 0, "limit": 10}).json()["items"]
    } == set(ids)
    patched = client.patch(f"/v1/policies/{ids[0]}", json={"name": "renamed", "learning_rate": 0.05}).json()
    assert (patched["name"], patched["learning_rate"], patched["version"]) == ("renamed", 0.05, 0)
    assert client.delete(f"/v1/policies/{ids[0]}").status_code == 204
    assert client.get(f"/v1/policies/{ids[0]}").status_code == 404


def test_decision_returns_heads_probabilities_and_joint_probability(client: TestClient) -> None:
    p = client.post("/v1/policies", json={"template": "puck_world"}).json()
    d = client.post(f"/v1/policies/{p['id']}/decisions", json={"state": [40, 60, 250, 250]})
    assert d.status_code == 201, d.text
    body = d.json()
    assert body["recorded"] and body["id"] and body["policy_version"] == 0
    assert [h["name"] for h in body["heads"]] == ["horizontal", "vertical"]
    for h in body["heads"]:
        assert math.isclose(sum(h["probabilities"]), 1.0) and h["label"] in (
            "left",
            "none",
            "right",
            "up",
            "down",
        )
    joint = math.prod(h["probabilities"][h["index"]] for h in body["heads"])
    assert math.isclose(body["probability"], joint)


def test_greedy_mode_takes_the_most_probable_action(client: TestClient) -> None:
    p = client.post("/v1/policies", json={"template": "hello_world", "theta": [[0.0, 3.0, 0.0]]}).json()
    for _ in range(20):
        d = client.post(f"/v1/policies/{p['id']}/decisions", json={"state": [1], "mode": "greedy"}).json()
        assert d["heads"][0]["label"] == "middle"


def test_dry_run_is_not_recorded_and_cannot_be_rewarded(client: TestClient) -> None:
    p = _hello(client)
    d = client.post(f"/v1/policies/{p['id']}/decisions", json={"state": [1], "record": False}).json()
    assert d["id"] is None and d["recorded"] is False


def test_reward_applies_the_articles_update_and_counts_the_version(client: TestClient) -> None:
    p = _hello(client)
    theta0 = np.asarray(client.get(f"/v1/policies/{p['id']}/theta").json()["theta"])
    d = client.post(f"/v1/policies/{p['id']}/decisions", json={"state": [1]}).json()
    r = client.post(f"/v1/decisions/{d['id']}/reward", json={"reward": 1.0})
    assert r.status_code == 200 and r.json()["policy_version"] == 1
    theta1 = np.asarray(client.get(f"/v1/policies/{p['id']}/theta").json()["theta"])
    # theta + alpha * R * grad pr_a with grad pr_a = pr_a * phi^T (onehot(a) - pr), phi = [1]
    pr = np.exp(theta0[0] - theta0[0].max())
    pr /= pr.sum()
    a = d["heads"][0]["index"]
    expected = theta0 + 0.1 * 1.0 * pr[a] * (np.eye(3)[a] - pr)
    np.testing.assert_allclose(theta1, expected, rtol=0, atol=1e-15)


def test_a_decision_takes_one_reward_the_second_gets_409(client: TestClient) -> None:
    p = _hello(client)
    d = client.post(f"/v1/policies/{p['id']}/decisions", json={"state": [1]}).json()
    assert client.post(f"/v1/decisions/{d['id']}/reward", json={"reward": 1}).status_code == 200
    second = client.post(f"/v1/decisions/{d['id']}/reward", json={"reward": 1})
    assert second.status_code == 409 and second.headers["content-type"] == "application/problem+json"
    assert client.get(f"/v1/policies/{p['id']}").json()["version"] == 1


def test_batch_reward_is_one_update_averaged_over_the_trajectory(client: TestClient) -> None:
    p = client.post("/v1/policies", json={"template": "puck_world"}).json()
    states = [[10, 20, 250, 250], [400, 30, 250, 250], [250, 490, 250, 250]]
    ds = [client.post(f"/v1/policies/{p['id']}/decisions", json={"state": s}).json() for s in states]
    rewards = [1.5, -0.5, 2.0]
    r = client.post(
        f"/v1/policies/{p['id']}/rewards",
        json={"rewards": [{"decision_id": d["id"], "reward": w} for d, w in zip(ds, rewards, strict=True)]},
    )
    assert r.status_code == 200, r.text
    assert r.json()["policy_version"] == 1 and r.json()["count"] == 3
    from service.rl.features import make_feature_map
    from service.rl.policy import SoftmaxLinearPolicy

    theta0 = np.asarray(PUCK_WORLD_BAD_THETA)
    phi = make_feature_map("puck_direction")(np.asarray(states, dtype=float))
    actions = np.asarray([[h["index"] for h in d["heads"]] for d in ds])
    grads = SoftmaxLinearPolicy((3, 3), 2).gradient(theta0, phi, actions)
    expected = theta0 + 0.5 * np.mean(np.asarray(rewards)[:, None, None] * grads, axis=0)
    got = np.asarray(client.get(f"/v1/policies/{p['id']}/theta").json()["theta"])
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-15)
    history = client.get(f"/v1/policies/{p['id']}/rewards", params={"window": 2}).json()
    assert history["count"] == 3 and [w["count"] for w in history["windows"]] == [2, 1]
    assert history["decisions"] == 3


def test_theta_export_import_needs_the_current_version(client: TestClient) -> None:
    p = _hello(client)
    got = client.get(f"/v1/policies/{p['id']}/theta")
    assert got.headers["etag"] == '"0"'
    new = {"theta": [[0.1, 0.2, 0.3]]}
    assert client.put(f"/v1/policies/{p['id']}/theta", json=new).status_code == 428
    ok = client.put(f"/v1/policies/{p['id']}/theta", json=new, headers={"If-Match": "0"})
    assert ok.status_code == 200 and ok.json()["version"] == 1 and ok.json()["theta"] == new["theta"]
    stale = client.put(f"/v1/policies/{p['id']}/theta", json=new, headers={"If-Match": '"0"'})
    assert stale.status_code == 412 and client.get(f"/v1/policies/{p['id']}").json()["version"] == 1


@pytest.mark.slow
def test_hello_world_learns_the_target_over_http(client: TestClient) -> None:
    p = _hello(client)
    for _ in range(300):
        d = client.post(f"/v1/policies/{p['id']}/decisions", json={"state": [1]}).json()
        client.post(
            f"/v1/decisions/{d['id']}/reward",
            json={"reward": 1 if d["heads"][0]["label"] == "middle" else -1},
        )
    d = client.post(f"/v1/policies/{p['id']}/decisions", json={"state": [1], "record": False}).json()
    assert d["heads"][0]["probabilities"][1] > 0.9
    history = client.get(f"/v1/policies/{p['id']}/rewards", params={"window": 100}).json()
    assert (
        history["count"] == 300
        and history["windows"][-1]["mean_reward"] > history["windows"][0]["mean_reward"]
    )


@pytest.mark.parametrize("path", ["/healthz", "/readyz"])
def test_health_probes(client: TestClient, path: str) -> None:
    assert client.get(path).status_code == 200
