"""A policy's challenger with the article rule's baseline or reward model (docs/rollout.md), on both
databases: it follows a champion with the same settings (theta, b and W), a promotion installs them
and a rollback restores the champion's exactly, bad bodies change nothing, and its b and W are
exported and imported with its theta. The chore is run in process, round by round."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from tests.policies.conftest import snapshot
from tests.rollout.helpers import make_policy, play, sweep

CHAMPIONS: dict[str, dict[str, Any]] = {
    "baseline": {"baseline": {"kind": "running_mean", "rate": 0.2}},
    "reward model": {"reward_model": {"kind": "linear", "rate": 0.3}},
    "doubly robust": {"reward_model": {"kind": "linear", "rate": 0.5, "step": "doubly_robust"}},
}
MOVING = {"learning_rate": 0.5}  # the stuck champion's theta, learning at a rate that moves it


def exported(client: TestClient, path: str) -> dict[str, Any]:
    r = client.get(f"{path}/theta")
    assert r.status_code == 200, r.text
    body: dict[str, Any] = r.json()
    return body


def reward_one_by_one(client: TestClient, policy: str, n: int) -> None:
    """n decisions, each rewarded before the next is made: each is the champion's update of one
    reward, as a challenger's update of one decision is."""
    for i in range(n):
        play(client, policy, 1, reward=lambda a, i=i: (1.0 if a == 1 else -0.5) + 0.01 * i)


@pytest.mark.parametrize("case", list(CHAMPIONS))
def test_a_challenger_with_the_champions_settings_follows_its_theta_b_and_w(
    client: TestClient, database_url: str, case: str
) -> None:
    """Neither a baseline nor a reward model given: an article-rule challenger takes the champion's
    (and b and W, from the champion), gives every decision the weight 1 and makes the champion's own
    updates: its theta, b and W are the champion's to 1e-9."""
    policy = make_policy(client, **MOVING, **CHAMPIONS[case])
    reward_one_by_one(client, policy, 5)  # b and W have moved before the challenger starts
    r = client.post(f"/v1/policies/{policy}/challengers", json={"learner": {"kind": "article"}})
    assert r.status_code == 201, r.text
    made = r.json()
    champion = client.get(f"/v1/policies/{policy}").json()
    assert made["reward_model"] == champion["reward_model"]
    assert made["baseline"] == champion["baseline"]
    path = f"/v1/policies/{policy}/challengers/{made['id']}"
    start, mine = exported(client, f"/v1/policies/{policy}"), exported(client, path)
    assert (mine["baseline"], mine["reward_model_weights"]) == (
        start["baseline"],
        start["reward_model_weights"],
    )
    reward_one_by_one(client, policy, 40)
    assert sweep(database_url) == 40
    ours, theirs = exported(client, path), exported(client, f"/v1/policies/{policy}")
    assert theirs["theta"] != start["theta"]
    np.testing.assert_allclose(ours["theta"], theirs["theta"], rtol=1e-9, atol=1e-12)
    assert ours["baseline"] == pytest.approx(theirs["baseline"], rel=1e-9, abs=1e-12)
    if "baseline" in CHAMPIONS[case]:
        assert theirs["baseline"] != start["baseline"] and ours["reward_model_weights"] is None
    else:
        assert theirs["reward_model_weights"] != start["reward_model_weights"]
        np.testing.assert_allclose(
            ours["reward_model_weights"], theirs["reward_model_weights"], rtol=1e-9, atol=1e-12
        )
    assert client.get(path).json()["learned"] == 40


def test_zeros_and_a_normalised_learner_start_without_the_champions_state(client: TestClient) -> None:
    policy = make_policy(client, **MOVING, **CHAMPIONS["reward model"])
    reward_one_by_one(client, policy, 3)
    made = client.post(
        f"/v1/policies/{policy}/challengers", json={"learner": {"kind": "article"}, "start": "zeros"}
    ).json()
    assert made["reward_model"]["kind"] == "linear"
    path = f"/v1/policies/{policy}/challengers/{made['id']}"
    assert exported(client, path)["reward_model_weights"] is None  # W starts afresh with theta
    vw = client.post(f"/v1/policies/{policy}/challengers", json={}).json()  # the recommended learner
    assert vw["reward_model"]["kind"] == "none" and vw["baseline"]["kind"] == "none"
    other = client.post(
        f"/v1/policies/{policy}/challengers",
        json={"learner": {"kind": "article"}, "baseline": {"kind": "running_mean", "rate": 0.3}},
    ).json()  # a baseline given: the champion's reward model is not taken with it
    assert other["baseline"] == {"kind": "running_mean", "rate": 0.3, "value": 0.0}
    assert other["reward_model"]["kind"] == "none"


def test_promotion_installs_the_challengers_control_variate_and_rollback_restores_the_champions(
    client: TestClient, database_url: str
) -> None:
    """A champion with a baseline, a challenger with a doubly robust reward model: the promotion
    makes the challenger's theta, W and settings the policy's (no baseline); the rollback puts the
    champion's baseline, b and theta back exactly, and a second rollback the challenger's W."""
    policy = make_policy(client, **MOVING, **CHAMPIONS["baseline"])
    made = client.post(
        f"/v1/policies/{policy}/challengers",
        json={"learner": {"kind": "article"}, **CHAMPIONS["doubly robust"]},
    ).json()
    assert made["baseline"]["kind"] == "none" and made["reward_model"]["step"] == "doubly_robust"
    play(client, policy, 30)
    sweep(database_url)
    original, policy_before = (
        exported(client, f"/v1/policies/{policy}"),
        client.get(f"/v1/policies/{policy}").json(),
    )
    assert original["baseline"] != 0.0
    learned = exported(client, f"/v1/policies/{policy}/challengers/{made['id']}")
    assert learned["reward_model_weights"] is not None
    r = client.post(f"/v1/policies/{policy}/challengers/{made['id']}/promote", json={"force": True})
    assert r.status_code == 200, r.text
    event = r.json()
    assert set(event) == {
        "id", "kind", "trigger", "actor", "challenger_id", "from_version", "to_version", "details",
        "previous_learner", "previous_min_probability", "previous_lower", "created_at",
    }  # fmt: skip
    promoted = exported(client, f"/v1/policies/{policy}")
    assert promoted["theta"] == learned["theta"]
    assert promoted["reward_model_weights"] == learned["reward_model_weights"]
    assert promoted["baseline"] == learned["baseline"]
    assert promoted["options"]["baseline"]["kind"] == "none"
    assert promoted["options"]["reward_model"] == CHAMPIONS["doubly robust"]["reward_model"]
    r = client.post(f"/v1/policies/{policy}/rollback")
    assert r.status_code == 200, r.text
    restored = exported(client, f"/v1/policies/{policy}")
    assert {k: v for k, v in restored.items() if k != "version"} == {
        k: v for k, v in original.items() if k != "version"
    }
    policy_after = client.get(f"/v1/policies/{policy}").json()
    assert policy_after["baseline"] == policy_before["baseline"]
    assert policy_after["reward_model"] == policy_before["reward_model"]
    assert client.post(f"/v1/policies/{policy}/rollback").status_code == 200  # undoes the rollback
    again = exported(client, f"/v1/policies/{policy}")
    assert again["reward_model_weights"] == learned["reward_model_weights"]
    assert again["options"]["reward_model"]["kind"] == "linear"


BAD_BODIES: dict[str, tuple[dict[str, Any], str]] = {
    "both": (
        {
            "learner": {"kind": "article"},
            "baseline": {"kind": "running_mean"},
            "reward_model": {"kind": "linear"},
        },
        "reward_model",
    ),
    "a baseline with the recommended learner": ({"baseline": {"kind": "running_mean"}}, "baseline"),
    "a reward model with policy_gradient": (
        {"learner": {"kind": "policy_gradient"}, "reward_model": {"kind": "linear"}},
        "reward_model",
    ),
    "an unknown baseline": ({"learner": {"kind": "article"}, "baseline": {"kind": "mean"}}, "baseline"),
    "a zero rate": (
        {"learner": {"kind": "article"}, "baseline": {"kind": "running_mean", "rate": 0}},
        "baseline",
    ),
    "an unknown step": ({"learner": {"kind": "article"}, "reward_model": {"step": "dr"}}, "reward_model"),
    "a rate above 1": ({"learner": {"kind": "article"}, "reward_model": {"rate": 2}}, "reward_model"),
    "a value": ({"learner": {"kind": "article"}, "baseline": {"value": 3}}, "baseline"),
}


@pytest.mark.parametrize("case", list(BAD_BODIES))
def test_bad_baselines_and_reward_models_are_refused_and_change_nothing(
    client: TestClient, database_url: str, case: str
) -> None:
    policy = make_policy(client, **CHAMPIONS["reward model"])
    before = snapshot(database_url)
    body, field = BAD_BODIES[case]
    r = client.post(f"/v1/policies/{policy}/challengers", json=body)
    assert r.status_code == 422, r.text
    assert r.headers["content-type"].startswith("application/problem+json")
    problem = r.json()
    assert field in problem["detail"]
    assert any(e["pointer"].startswith(f"/{field}") for e in problem["errors"]), problem
    assert snapshot(database_url) == before


def test_b_and_w_are_exported_and_imported_with_theta(client: TestClient, database_url: str) -> None:
    """One challenger's theta, b and W imported into another with the same reward model give the
    same export, at its next version; omitted, b is 0 and W starts afresh; bad ones change nothing."""
    policy = make_policy(client, **MOVING, **CHAMPIONS["reward model"])
    article = {"learner": {"kind": "article"}}
    a = client.post(f"/v1/policies/{policy}/challengers", json={**article, "start": "zeros"}).json()
    b = client.post(f"/v1/policies/{policy}/challengers", json=article).json()
    play(client, policy, 40)
    sweep(database_url)
    url = f"/v1/policies/{policy}/challengers"
    learned = exported(client, f"{url}/{a['id']}")
    assert learned["reward_model_weights"] is not None
    r = client.get(f"{url}/{b['id']}/theta")
    etag = r.headers["etag"]
    keys = ("theta", "learner", "learner_state", "min_probability", "baseline", "reward_model_weights")
    body = {k: learned[k] for k in keys}
    before = snapshot(database_url)
    bad = [
        ({**body, "reward_model_weights": [[0.0, 1.0]]}, "reward_model_weights"),
        ({**body, "reward_model_weights": [[0.0, "x", 1.0]]}, "reward_model_weights"),
        ({**body, "baseline": 1e9}, "baseline"),
        ({**body, "learner": {"kind": "softmax_regression"}}, "reward_model"),  # has its own
    ]
    for wrong, field in bad:
        r = client.put(f"{url}/{b['id']}/theta", json=wrong, headers={"If-Match": etag})
        assert r.status_code == 422 and field in r.text, r.text
        assert r.headers["content-type"].startswith("application/problem+json")
    assert snapshot(database_url) == before
    r = client.put(f"{url}/{b['id']}/theta", json=body, headers={"If-Match": etag})
    assert r.status_code == 200, r.text
    after = exported(client, f"{url}/{b['id']}")
    assert {k: after[k] for k in keys} == body and after["version"] == int(etag.strip('"')) + 1
    r = client.put(
        f"{url}/{b['id']}/theta", json={"theta": body["theta"]}, headers={"If-Match": r.headers["etag"]}
    )
    assert r.status_code == 200, r.text
    assert r.json()["reward_model_weights"] is None and r.json()["baseline"] == 0.0
