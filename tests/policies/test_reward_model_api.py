"""The reward model over HTTP: stored, PATCHed, exported and imported with W, seen by another
process, its updates against a direct computation in the test, and bad input refused."""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from service.config import Settings
from tests.policies.conftest import snapshot

THETA = [[0.2, -0.1, 0.4], [0.0, 0.3, -0.2]]  # 1 feature + bias, 3 actions
MODEL = {"kind": "linear", "rate": 0.5, "step": "natural"}


def make(client: TestClient, **options: Any) -> str:
    body = {
        "features": 1, "bias": True, "heads": [{"name": "action", "actions": ["a", "b", "c"]}],
        "theta": THETA, "learning_rate": 0.5, "objective": "log_probability", **options,
    }  # fmt: skip
    r = client.post("/v1/policies", json=body)
    assert r.status_code == 201, r.text
    policy: str = r.json()["id"]
    return policy


def reward_one(client: TestClient, policy: str, state: float, reward: float) -> int:
    d = client.post(f"/v1/policies/{policy}/decisions", json={"state": [state]})
    assert d.status_code == 201, d.text
    client.post(f"/v1/decisions/{d.json()['id']}/reward", json={"reward": reward}).raise_for_status()
    index: int = d.json()["heads"][0]["index"]
    return index


def exported(client: TestClient, policy: str) -> dict[str, Any]:
    out: dict[str, Any] = client.get(f"/v1/policies/{policy}/theta").json()
    return out


def softmax(z: np.ndarray) -> np.ndarray:
    e = np.exp(z - z.max())
    out: np.ndarray = e / e.sum()
    return out


@pytest.mark.parametrize("step", ["natural", "doubly_robust"])
def test_each_reward_steps_theta_from_the_model_then_fits_the_model(client: TestClient, step: str) -> None:
    policy = make(client, reward_model={**MODEL, "step": step})
    assert client.get(f"/v1/policies/{policy}").json()["reward_model"] == {**MODEL, "step": step}
    assert exported(client, policy)["reward_model_weights"] is None  # nothing learned yet
    theta, w = np.array(THETA), np.zeros((2, 3))
    for state, reward in ((1.0, 1.0), (-2.0, 0.0), (0.5, 1.0), (3.0, 1.0)):
        a = reward_one(client, policy, state, reward)
        phi = np.array([state, 1.0])
        pr, q = softmax(phi @ theta), phi @ w
        dz = q - pr @ q  # natural
        if step == "doubly_robust":  # grad_z (pr . q) + (R - q_a) grad_z log pr_a
            dz = pr * dz + (reward - q[a]) * (np.eye(3)[a] - pr)
        theta = theta + 0.5 * np.outer(phi, dz)
        w[:, a] += 0.5 * (reward - q[a]) * phi / (phi @ phi)
        out = exported(client, policy)
        np.testing.assert_allclose(out["theta"], theta, rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(out["reward_model_weights"], w, rtol=1e-12, atol=1e-15)


def test_the_model_is_patched_exported_imported_and_seen_by_another_process(
    settings: Settings, client: TestClient
) -> None:
    policy = make(client)
    assert client.get(f"/v1/policies/{policy}").json()["reward_model"] == {
        "kind": "none", "rate": 0.3, "step": "natural",
    }  # fmt: skip
    patched = client.patch(f"/v1/policies/{policy}", json={"reward_model": MODEL})
    assert patched.status_code == 200 and patched.json()["reward_model"] == MODEL, patched.text
    reward_one(client, policy, 1.0, 1.0)
    w = exported(client, policy)["reward_model_weights"]
    assert w is not None and np.any(w)
    # the rate or step changes, W goes on; the kind changes, W starts afresh
    client.patch(f"/v1/policies/{policy}", json={"reward_model": {**MODEL, "rate": 0.1}}).raise_for_status()
    assert exported(client, policy)["reward_model_weights"] == w
    with TestClient(create_app(settings)) as other:  # another API process on the same database
        assert other.get(f"/v1/policies/{policy}").json()["reward_model"] == {**MODEL, "rate": 0.1}
        out = other.get(f"/v1/policies/{policy}/theta").json()
        assert out["reward_model_weights"] == w and out["options"]["reward_model"] == {**MODEL, "rate": 0.1}
    # import into another policy: theta, W and the options
    source = exported(client, policy)
    target = make(client)
    body = {k: source[k] for k in ("theta", "reward_model_weights", "options")}
    etag = client.get(f"/v1/policies/{target}/theta").headers["ETag"]
    put = client.put(f"/v1/policies/{target}/theta", json=body, headers={"If-Match": etag})
    assert put.status_code == 200, put.text
    assert put.json()["reward_model_weights"] == w and put.json()["options"] == source["options"]
    assert client.get(f"/v1/policies/{target}").json()["reward_model"] == {**MODEL, "rate": 0.1}
    # an import without W starts the model afresh (as b restarts at 0)
    put = client.put(
        f"/v1/policies/{target}/theta", json={"theta": THETA}, headers={"If-Match": put.headers["ETag"]}
    )
    assert put.status_code == 200 and put.json()["reward_model_weights"] is None
    client.patch(f"/v1/policies/{policy}", json={"reward_model": {"kind": "none"}}).raise_for_status()
    assert exported(client, policy)["reward_model_weights"] is None


BAD_OPTIONS = {
    "an unknown kind": {"reward_model": {"kind": "quadratic"}},
    "an unknown step": {"reward_model": {"kind": "linear", "step": "greedy"}},
    "a rate of 0": {"reward_model": {"kind": "linear", "rate": 0}},
    "a rate above 1": {"reward_model": {"kind": "linear", "rate": 1.5}},
    "a rate not a number": {"reward_model": {"kind": "linear", "rate": "fast"}},
    "an unknown field": {"reward_model": {"kind": "linear", "weights": [[0]]}},
    "a baseline as well": {"reward_model": MODEL, "baseline": {"kind": "running_mean"}},
}


@pytest.mark.parametrize("case", list(BAD_OPTIONS))
def test_bad_reward_model_options_get_422_and_change_nothing(
    case: str, client: TestClient, database_url: str
) -> None:
    policy = make(client)
    before = snapshot(database_url)
    body = BAD_OPTIONS[case]
    created = client.post(
        "/v1/policies", json={"features": 1, "heads": [{"name": "h", "actions": ["a", "b"]}], **body}
    )
    patched = client.patch(f"/v1/policies/{policy}", json=body)
    for r in (created, patched):
        assert r.status_code == 422 and r.headers["content-type"] == "application/problem+json", r.text
    assert snapshot(database_url) == before


def test_a_model_on_a_policy_with_a_baseline_or_a_bad_import_gets_422(
    client: TestClient, database_url: str
) -> None:
    with_baseline = make(client, baseline={"kind": "running_mean"})
    modelled = make(client, reward_model=MODEL)
    reward_one(client, modelled, 1.0, 1.0)
    before = snapshot(database_url)
    r = client.patch(f"/v1/policies/{with_baseline}", json={"reward_model": MODEL})
    assert r.status_code == 422 and "baseline" in r.json()["detail"], r.text
    r = client.patch(f"/v1/policies/{modelled}", json={"baseline": {"kind": "running_mean"}})
    assert r.status_code == 422 and r.headers["content-type"] == "application/problem+json", r.text
    source = exported(client, modelled)
    etag = client.get(f"/v1/policies/{modelled}/theta").headers["ETag"]
    bad_imports = [
        {"theta": THETA, "reward_model_weights": [[0.0, 0.0, 0.0]]},  # one row short
        {"theta": THETA, "reward_model_weights": [[0.0, 0.0], [0.0, 0.0]]},  # a column short
        {"theta": THETA, "reward_model_weights": [["1e400", 0, 0], [0, 0, 0]]},  # not finite
        {"theta": THETA, "options": {**source["options"], "baseline": {"kind": "running_mean"}}},
    ]
    for body in bad_imports:
        raw = json.dumps(body).replace('"1e400"', "1e400")  # JSON's number too large for a float
        r = client.put(
            f"/v1/policies/{modelled}/theta",
            content=raw,
            headers={"If-Match": etag, "Content-Type": "application/json"},
        )
        assert r.status_code == 422 and r.headers["content-type"] == "application/problem+json", r.text
    assert snapshot(database_url) == before
    # both allowed once the baseline goes
    r = client.patch(
        f"/v1/policies/{with_baseline}", json={"reward_model": MODEL, "baseline": {"kind": "none"}}
    )
    assert r.status_code == 200 and r.json()["reward_model"] == MODEL, r.text


def test_a_reward_that_would_make_theta_or_the_model_non_finite_is_refused(
    client: TestClient, database_url: str
) -> None:
    # theta's first row 0: the huge state's probabilities are not saturated, and its step is huge
    policy = make(client, reward_model=MODEL, theta=[[0.0, 0.0, 0.0], [0.0, 0.3, -0.2]])
    reward_one(client, policy, 1.0, 1.0)  # fits W; the natural step from W = 0 is 0
    d = client.post(f"/v1/policies/{policy}/decisions", json={"state": [1e200]})
    assert d.status_code == 201, d.text
    before = snapshot(database_url)
    r = client.post(f"/v1/decisions/{d.json()['id']}/reward", json={"reward": 1.0})
    assert r.status_code == 422 and r.headers["content-type"] == "application/problem+json", r.text
    assert snapshot(database_url) == before
