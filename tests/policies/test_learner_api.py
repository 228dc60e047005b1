"""Learners over HTTP: which one a policy gets, rewards against the maths in process, the state
exported and imported with theta, and bad values refused with 422 changing nothing."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.rl.learner import DenseLearner, LearnerSettings
from service.rl.policy import SoftmaxLinearPolicy
from tests.policies.conftest import snapshot

HEADS = [{"name": "action", "actions": ["a", "b", "c"]}]
RECOMMENDED = {"kind": "softmax_regression", "learning_rate": 0.5, "temperature": 10.0, "epsilon": 0.05,
               "baseline_rate": 0.1}  # fmt: skip


def make(client: TestClient, **options: Any) -> dict[str, Any]:
    body = {"features": 2, "bias": True, "heads": HEADS, "init": {"distribution": "zeros"}, **options}
    r = client.post("/v1/policies", json=body)
    assert r.status_code == 201, r.text
    out: dict[str, Any] = r.json()
    return out


def reward_one(client: TestClient, policy: str, state: list[float], reward: float) -> tuple[int, list[float]]:
    d = client.post(f"/v1/policies/{policy}/decisions", json={"state": state})
    assert d.status_code == 201, d.text
    client.post(f"/v1/decisions/{d.json()['id']}/reward", json={"reward": reward}).raise_for_status()
    head = d.json()["heads"][0]
    return head["index"], head["probabilities"]


def test_a_policy_asking_for_no_rule_gets_the_recommended_learner(client: TestClient) -> None:
    assert make(client)["learner"] == RECOMMENDED
    template = client.post("/v1/policies", json={"template": "hello_world"}).json()
    assert template["learner"]["kind"] == "article"
    assert make(client, learning_rate=0.3)["learner"]["kind"] == "article"  # the article's own setting
    assert make(client, learner={"kind": "policy_gradient"})["learner"]["kind"] == "policy_gradient"


def test_a_normalised_learner_without_init_starts_at_zero_whatever_the_scale(client: TestClient) -> None:
    """No `init`: the recommended learner's theta starts at 0, so its first decision is uniform for a
    feature in the thousands as in thousandths (a random theta would decide before any reward, and
    differently at each scale; after that, test_rewards_over_http... holds it to the maths); a
    template (the article's rule) still draws U[-0.5, 0.5)."""
    for scale in (1000.0, 0.001):
        policy = client.post("/v1/policies", json={"features": 2, "bias": True, "heads": HEADS}).json()["id"]
        assert client.get(f"/v1/policies/{policy}/theta").json()["theta"] == [[0.0] * 3] * 3
        d = client.post(f"/v1/policies/{policy}/decisions", json={"state": [3.7 * scale, -1.2 * scale]})
        assert d.json()["heads"][0]["probabilities"] == [1 / 3] * 3
    template = client.post("/v1/policies", json={"template": "hello_world", "init": {"seed": 1}}).json()
    assert client.get(f"/v1/policies/{template['id']}/theta").json()["theta"] != [[0.0] * 3]


def test_rewards_over_http_move_theta_and_its_state_as_the_maths_does(client: TestClient) -> None:
    """Raw-scale features (250 and 0.003): the service's probabilities, theta and state after each
    reward are those of service.rl.learner in process, for the same actions and rewards."""
    policy = make(client)
    maths = SoftmaxLinearPolicy((3,), 3)
    learner = DenseLearner(LearnerSettings(), maths)
    theta, state = maths.zeros(), learner.new_state()
    rng = np.random.default_rng(1)
    for _ in range(12):
        x = (rng.normal(size=2) * [250.0, 0.003]).tolist()
        reward = float(rng.integers(0, 2))
        phi = np.array([[*x, 1.0]])
        expected = maths.distributions(theta, phi, min_probability=learner.min_probability)[0][0]
        a, probabilities = reward_one(client, policy["id"], x, reward)
        np.testing.assert_allclose(probabilities, expected, rtol=1e-12, atol=1e-15)
        theta = learner.update(theta, state, phi, np.array([[a]]), [reward])
    out = client.get(f"/v1/policies/{policy['id']}/theta").json()
    np.testing.assert_allclose(out["theta"], theta, rtol=1e-12, atol=1e-15)
    assert out["learner_state"]["count"] == state.count
    np.testing.assert_allclose(out["learner_state"]["g2"], state.g2, rtol=1e-12)


def test_an_export_imported_elsewhere_decides_the_same(client: TestClient) -> None:
    source = make(client)["id"]
    for i in range(10):
        reward_one(client, source, [float(i), -3.0 * i], float(i % 2))
    exported = client.get(f"/v1/policies/{source}/theta").json()
    target = make(client, learner={"kind": "policy_gradient"})["id"]
    etag = client.get(f"/v1/policies/{target}/theta").headers["ETag"]
    body = {k: exported[k] for k in ("theta", "learner", "learner_state")}
    r = client.put(f"/v1/policies/{target}/theta", json=body, headers={"If-Match": etag})
    assert r.status_code == 200, r.text
    again = r.json()
    assert again["learner"] == exported["learner"] and again["learner_state"] == exported["learner_state"]
    probabilities = [
        client.post(f"/v1/policies/{p}/decisions", json={"state": [2.0, 5.0], "record": False}).json()[
            "heads"
        ][0]["probabilities"]
        for p in (source, target)
    ]
    assert probabilities[0] == probabilities[1]


def test_patching_the_kind_starts_the_state_afresh_and_the_rate_keeps_it(client: TestClient) -> None:
    policy = make(client)["id"]
    reward_one(client, policy, [1.0, 2.0], 1.0)
    r = client.patch(f"/v1/policies/{policy}", json={"learner": {"learning_rate": 0.2}})
    assert r.status_code == 200 and r.json()["learner"]["learning_rate"] == 0.2
    assert client.get(f"/v1/policies/{policy}/theta").json()["learner_state"]["count"] == 1.0
    r = client.patch(f"/v1/policies/{policy}", json={"learner": {"kind": "policy_gradient"}})
    assert r.status_code == 200
    assert client.get(f"/v1/policies/{policy}/theta").json()["learner_state"] is None


BAD_LEARNERS = {
    "unknown kind": {"learner": {"kind": "vw"}},
    "zero rate": {"learner": {"learning_rate": 0}},
    "negative temperature": {"learner": {"temperature": -1}},
    "epsilon above 1": {"learner": {"epsilon": 1.5}},
    "baseline rate 0": {"learner": {"baseline_rate": 0}},
    "unknown field": {"learner": {"lambda": 3}},
    "not an object": {"learner": "fast"},
    "a baseline with a normalised learner": {
        "learner": {"kind": "policy_gradient"},
        "baseline": {"kind": "running_mean"},
    },
    "a reward model with a normalised learner": {"learner": {}, "reward_model": {"kind": "linear"}},
}


@pytest.mark.parametrize("case", list(BAD_LEARNERS))
def test_bad_learner_settings_get_422_and_change_nothing(
    case: str, client: TestClient, database_url: str
) -> None:
    policy = make(client)["id"]
    before = snapshot(database_url)
    body = BAD_LEARNERS[case]
    created = client.post("/v1/policies", json={"features": 1, "heads": HEADS, **body})
    patched = client.patch(f"/v1/policies/{policy}", json=body)
    for r in (created, patched):
        assert r.status_code == 422 and r.headers["content-type"] == "application/problem+json", r.text
    assert snapshot(database_url) == before


def test_a_bad_learner_state_import_gets_422_and_changes_nothing(
    client: TestClient, database_url: str
) -> None:
    policy = make(client)["id"]
    reward_one(client, policy, [1.0, 1.0], 1.0)
    exported = client.get(f"/v1/policies/{policy}/theta").json()
    etag = client.get(f"/v1/policies/{policy}/theta").headers["ETag"]
    state = exported["learner_state"]
    before = snapshot(database_url)
    bad = [
        {**state, "scale": state["scale"][:-1]},  # one weight short
        {**state, "g2": [-1.0] * len(state["g2"])},
        {**state, "count": -1},
        {**state, "format": "service.rl.learner/9"},
        {**state, "norm_sum": "many"},
    ]
    for learner_state in bad:
        body = {"theta": exported["theta"], "learner_state": learner_state}
        r = client.put(f"/v1/policies/{policy}/theta", json=body, headers={"If-Match": etag})
        assert r.status_code == 422 and r.headers["content-type"] == "application/problem+json", r.text
    r = client.put(
        f"/v1/policies/{policy}/theta",
        json={
            "theta": exported["theta"],
            "learner": {"kind": "policy_gradient"},
            "options": {"baseline": {"kind": "running_mean"}},
        },
        headers={"If-Match": etag},
    )
    assert r.status_code == 422, r.text
    assert snapshot(database_url) == before


def test_an_imported_state_with_scales_but_no_example_counted_gets_422_and_changes_nothing(
    client: TestClient, database_url: str
) -> None:
    """Scales set but `norm_sum` 0 is no state a learner leaves (setting a scale counts its
    example), and with it a feature far below its scale would add nothing to `norm_sum` and the
    step's `sqrt(t / N)` divide by zero: a 503 for every reward of the policy, before this check."""
    policy = make(client)["id"]
    exported = client.get(f"/v1/policies/{policy}/theta").json()
    etag = client.get(f"/v1/policies/{policy}/theta").headers["ETag"]
    n = len(exported["theta"]) * len(exported["theta"][0])
    before = snapshot(database_url)
    state = {"scale": [1e300] * n, "g2": [0.0] * n, "norm_sum": 0.0, "count": 0.0}
    body = {"theta": exported["theta"], "learner_state": state}
    r = client.put(f"/v1/policies/{policy}/theta", json=body, headers={"If-Match": etag})
    assert r.status_code == 422 and r.headers["content-type"] == "application/problem+json", r.text
    assert "norm_sum 0" in r.json()["detail"]
    assert snapshot(database_url) == before
    assert reward_one(client, policy, [1e-200, 0.0], 1.0)  # the policy learns on, on its own state
