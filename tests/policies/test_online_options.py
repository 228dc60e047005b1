"""The reward baseline, the exploration floor and action masks, over HTTP, against a direct
computation in the test (its own softmax, floor and a numerical gradient)."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from service.config import Settings
from tests.policies.conftest import snapshot

THETA = [[0.2, -0.1, 0.4]]
ACTIONS = ["left", "middle", "right"]


def pr_explored(theta: np.ndarray, allowed: list[int], floor: float) -> np.ndarray:
    """Softmax over the allowed actions of the one head, mixed with the uniform over them."""
    z = theta[0]
    ok = np.zeros(3, bool)
    ok[allowed] = True
    e = np.where(ok, np.exp(z - z[ok].max()), 0.0)
    k = ok.sum()
    return np.where(ok, (1 - k * floor) * e / e.sum() + floor, 0.0)


def expected_theta(
    theta: np.ndarray, steps: list[tuple[int, list[int]]], weights: list[float], alpha: float, floor: float
) -> np.ndarray:
    """theta + alpha * mean_t(w_t * grad pr'_{a_t}), the gradient by central differences."""
    h, total = 1e-6, np.zeros_like(theta)
    for (a, allowed), w in zip(steps, weights, strict=True):
        grad = np.zeros_like(theta)
        for c in range(theta.shape[1]):
            plus, minus = theta.copy(), theta.copy()
            plus[0, c] += h
            minus[0, c] -= h
            grad[0, c] = (pr_explored(plus, allowed, floor)[a] - pr_explored(minus, allowed, floor)[a]) / (
                2 * h
            )
        total += w * grad
    return theta + alpha * total / len(steps)


def make(client: TestClient, **options: Any) -> str:
    body = {"template": "hello_world", "theta": THETA, **options}
    r = client.post("/v1/policies", json=body)
    assert r.status_code == 201, r.text
    policy: str = r.json()["id"]
    return policy


def decide(client: TestClient, policy: str, **body: Any) -> dict[str, Any]:
    r = client.post(f"/v1/policies/{policy}/decisions", json={"state": [1.0], **body})
    assert r.status_code == 201, r.text
    out: dict[str, Any] = r.json()
    return out


def theta_of(client: TestClient, policy: str) -> np.ndarray:
    return np.array(client.get(f"/v1/policies/{policy}/theta").json()["theta"])


def test_a_running_mean_baseline_weighs_each_update_by_r_minus_b(client: TestClient) -> None:
    policy = make(client, baseline={"kind": "running_mean", "rate": 0.5})
    assert client.get(f"/v1/policies/{policy}").json()["baseline"] == {
        "kind": "running_mean",
        "rate": 0.5,
        "value": 0.0,
    }
    theta, b = np.array(THETA), 0.0
    for reward in (1.0, 1.0, -1.0):
        d = decide(client, policy)
        client.post(f"/v1/decisions/{d['id']}/reward", json={"reward": reward}).raise_for_status()
        theta = expected_theta(theta, [(d["heads"][0]["index"], [0, 1, 2])], [reward - b], 0.1, 0.0)
        b += 0.5 * (reward - b)
        np.testing.assert_allclose(theta_of(client, policy), theta, rtol=1e-7, atol=1e-9)
        assert client.get(f"/v1/policies/{policy}").json()["baseline"]["value"] == pytest.approx(b, abs=1e-15)
    # a batch: every step uses the b from before it; then b moves reward by reward, in order
    ds = [decide(client, policy) for _ in range(3)]
    rewards = [1.0, 0.0, 1.0]
    items = [{"decision_id": d["id"], "reward": r} for d, r in zip(ds, rewards, strict=True)]
    client.post(f"/v1/policies/{policy}/rewards", json={"rewards": items}).raise_for_status()
    theta = expected_theta(
        theta, [(d["heads"][0]["index"], [0, 1, 2]) for d in ds], [r - b for r in rewards], 0.1, 0.0
    )
    for r in rewards:
        b += 0.5 * (r - b)
    np.testing.assert_allclose(theta_of(client, policy), theta, rtol=1e-7, atol=1e-9)
    assert client.get(f"/v1/policies/{policy}").json()["baseline"]["value"] == pytest.approx(b, abs=1e-15)


def test_the_floor_is_in_the_probabilities_returned_stored_and_differentiated(client: TestClient) -> None:
    policy = make(client, min_probability=0.1, objective="probability")
    d = decide(client, policy)
    expected = pr_explored(np.array(THETA), [0, 1, 2], 0.1)
    np.testing.assert_allclose(d["heads"][0]["probabilities"], expected, rtol=1e-12)
    assert d["probability"] == pytest.approx(expected[d["heads"][0]["index"]], rel=1e-12)
    client.post(f"/v1/decisions/{d['id']}/reward", json={"reward": 1.0}).raise_for_status()
    want = expected_theta(np.array(THETA), [(d["heads"][0]["index"], [0, 1, 2])], [1.0], 0.1, 0.1)
    np.testing.assert_allclose(theta_of(client, policy), want, rtol=1e-7, atol=1e-9)


@pytest.mark.parametrize("floor", [0.0, 0.05])
def test_a_mask_zeroes_the_others_is_stored_and_shapes_the_update(client: TestClient, floor: float) -> None:
    policy = make(client, min_probability=floor)
    chosen = set()
    for _ in range(60):
        d = decide(client, policy, allowed={"action": ["left", 2]}, record=False)
        probabilities = d["heads"][0]["probabilities"]
        assert probabilities[1] == 0.0 and sum(probabilities) == pytest.approx(1.0)
        chosen.add(d["heads"][0]["label"])
    assert chosen == {"left", "right"}
    d = decide(client, policy, allowed={"action": ["right", "left"]})
    np.testing.assert_allclose(d["heads"][0]["probabilities"], pr_explored(np.array(THETA), [0, 2], floor))
    client.post(f"/v1/decisions/{d['id']}/reward", json={"reward": 1.0}).raise_for_status()
    want = expected_theta(np.array(THETA), [(d["heads"][0]["index"], [0, 2])], [1.0], 0.1, floor)
    np.testing.assert_allclose(theta_of(client, policy), want, rtol=1e-7, atol=1e-9)


def test_theta_export_carries_b_and_an_import_resets_it_unless_given(client: TestClient) -> None:
    policy = make(client, baseline={"kind": "running_mean", "rate": 0.5})
    d = decide(client, policy)
    client.post(f"/v1/decisions/{d['id']}/reward", json={"reward": 1.0}).raise_for_status()
    exported = client.get(f"/v1/policies/{policy}/theta")
    assert exported.json()["baseline"] == 0.5
    put = client.put(
        f"/v1/policies/{policy}/theta", json={"theta": THETA}, headers={"If-Match": exported.headers["ETag"]}
    )
    assert put.status_code == 200 and put.json()["baseline"] == 0.0
    put = client.put(
        f"/v1/policies/{policy}/theta",
        json={"theta": THETA, "baseline": 0.25},
        headers={"If-Match": put.headers["ETag"]},
    )
    assert put.json()["baseline"] == 0.25
    assert client.get(f"/v1/policies/{policy}").json()["baseline"]["value"] == 0.25


def test_options_are_stored_patched_and_seen_by_another_process(
    settings: Settings, client: TestClient
) -> None:
    policy = make(client)
    assert client.get(f"/v1/policies/{policy}").json()["min_probability"] == 0.0  # the article's defaults
    r = client.patch(
        f"/v1/policies/{policy}", json={"min_probability": 0.2, "baseline": {"kind": "running_mean"}}
    )
    assert r.status_code == 200, r.text
    with TestClient(create_app(settings)) as other:  # another API process on the same database
        seen = other.get(f"/v1/policies/{policy}").json()
        assert seen["min_probability"] == 0.2
        assert seen["baseline"] == {"kind": "running_mean", "rate": 0.1, "value": 0.0}
        d = other.post(f"/v1/policies/{policy}/decisions", json={"state": [1.0]}).json()
        assert min(d["heads"][0]["probabilities"]) >= 0.2 - 1e-12


BAD_DECISIONS = {
    "an empty mask": {"action": []},
    "an unknown head": {"steering": ["left"]},
    "an unknown label": {"action": ["up"]},
    "an index out of range": {"action": [3]},
    "a duplicate": {"action": ["left", 0]},
    "a negative index": {"action": [-1]},
}


@pytest.mark.parametrize("case", list(BAD_DECISIONS))
def test_a_bad_mask_gets_422_and_records_nothing(case: str, client: TestClient, database_url: str) -> None:
    policy = make(client)
    before = snapshot(database_url)
    r = client.post(f"/v1/policies/{policy}/decisions", json={"state": [1.0], "allowed": BAD_DECISIONS[case]})
    assert r.status_code == 422 and r.headers["content-type"] == "application/problem+json", r.text
    assert "allowed" in r.json()["detail"]
    assert snapshot(database_url) == before


@pytest.mark.parametrize(
    "body",
    [
        {"min_probability": 0.4},  # more than 1/3 on a head of 3
        {"min_probability": -0.1},
        {"baseline": {"kind": "median"}},
        {"baseline": {"kind": "running_mean", "rate": 0}},
        {"baseline": {"kind": "running_mean", "rate": 1.5}},
    ],
)
def test_bad_options_get_422_and_change_nothing(
    body: dict[str, Any], client: TestClient, database_url: str
) -> None:
    policy = make(client)
    before = snapshot(database_url)
    created = client.post("/v1/policies", json={"template": "hello_world", **body})
    patched = client.patch(f"/v1/policies/{policy}", json=body)
    for r in (created, patched):
        assert r.status_code == 422 and r.headers["content-type"] == "application/problem+json", r.text
    assert snapshot(database_url) == before


def test_an_export_imported_into_another_policy_reproduces_its_options(client: TestClient) -> None:
    options = {
        "baseline": {"kind": "running_mean", "rate": 0.2},
        "min_probability": 0.05,
        "reward_model": {"kind": "none", "rate": 0.5, "step": "doubly_robust"},
        "reward_wait_seconds": 30.0,
        "default_reward": 0.0,
        "reward_to_go": False,
        "gamma": 0.9,
        "episode_baseline": "normalize",
        "trajectories_per_update": 3,
    }
    source = make(client, **options)
    exported = client.get(f"/v1/policies/{source}/theta").json()
    assert exported["options"] == options
    target = make(client)
    etag = client.get(f"/v1/policies/{target}/theta").headers["ETag"]
    body = {"theta": exported["theta"], "baseline": exported["baseline"], "options": exported["options"]}
    put = client.put(f"/v1/policies/{target}/theta", json=body, headers={"If-Match": etag})
    assert put.status_code == 200, put.text
    seen = client.get(f"/v1/policies/{target}").json()
    assert seen["baseline"] == {**options["baseline"], "value": 0.0} and seen["min_probability"] == 0.05
    assert (seen["reward_wait_seconds"], seen["default_reward"]) == (30.0, 0.0)
    episode_options = ("reward_to_go", "gamma", "episode_baseline", "trajectories_per_update")
    assert {k: seen[k] for k in episode_options} == {k: options[k] for k in episode_options}
    bad = {**body, "options": {**options, "min_probability": 0.9}}
    etag = put.headers["ETag"]
    refused = client.put(f"/v1/policies/{target}/theta", json=bad, headers={"If-Match": etag})
    assert refused.status_code == 422
    assert client.get(f"/v1/policies/{target}").json()["version"] == seen["version"]
