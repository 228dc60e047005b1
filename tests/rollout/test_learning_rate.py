"""A policy's challenger with the article rule's own learning rate (docs/rollout.md), on both
databases: at the champion's alpha it follows the champion's theta, at another it makes the
importance-weighted article step with its own (checked against a direct computation), a promotion
installs its alpha and a rollback restores the champion's exactly, and bad bodies change nothing.
The chore is run in process, round by round."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from tests.policies.conftest import snapshot
from tests.rollout.helpers import make_policy, sweep

ARTICLE = {"learner": {"kind": "article"}}
CLIP = 10.0  # helpers.sweep's


def exported(client: TestClient, path: str) -> dict[str, Any]:
    r = client.get(f"{path}/theta")
    assert r.status_code == 200, r.text
    body: dict[str, Any] = r.json()
    return body


def logged_one_by_one(client: TestClient, policy: str, n: int) -> list[tuple[int, float, float]]:
    """n decisions of Hello World's one state, each rewarded before the next is made (each is one
    update of the champion, as each is one of a challenger): (action, logged propensity, reward)."""
    log = []
    for i in range(n):
        r = client.post(f"/v1/policies/{policy}/decisions", json={"state": [1.0]})
        assert r.status_code == 201, r.text
        made = r.json()
        action = made["heads"][0]["index"]
        reward = (1.0 if action == 1 else -0.5) + 0.01 * i
        r = client.post(f"/v1/decisions/{made['id']}/reward", json={"reward": reward})
        assert r.status_code == 200, r.text
        log.append((action, float(made["probability"]), reward))
    return log


def article_steps(theta: list[list[float]], alpha: float, log: list[tuple[int, float, float]]) -> np.ndarray:
    """The challenger's updates written out for Hello World (phi = [1], three actions, objective
    probability, analytic derivative, no floor): per decision, pi = softmax(theta)[a] before the
    step, w = min(pi / mu, C), theta += alpha w r pr_a (e_a - pr)."""
    z = np.asarray(theta, dtype=np.float64)[0].copy()
    for action, mu, reward in log:
        pr = np.exp(z - z.max())
        pr /= pr.sum()
        w = min(pr[action] / mu, CLIP)
        grad = pr[action] * (np.eye(3)[action] - pr)
        z = z + alpha * w * reward * grad
    return z[None, :]


@pytest.mark.parametrize("given", [False, True])
def test_a_challenger_at_the_champions_alpha_follows_its_theta(
    client: TestClient, database_url: str, given: bool
) -> None:
    """Omitted, the alpha is the champion's (shown, and kept when the champion's changes later);
    given equal to it, the same: every decision has the weight 1 and the champion's own update."""
    policy = make_policy(client, learning_rate=0.5)
    body = {**ARTICLE, "learning_rate": 0.5} if given else ARTICLE
    r = client.post(f"/v1/policies/{policy}/challengers", json=body)
    assert r.status_code == 201, r.text
    made = r.json()
    assert made["learning_rate"] == 0.5
    path = f"/v1/policies/{policy}/challengers/{made['id']}"
    start = exported(client, f"/v1/policies/{policy}")
    logged_one_by_one(client, policy, 40)
    assert sweep(database_url) == 40
    ours, theirs = exported(client, path), exported(client, f"/v1/policies/{policy}")
    assert theirs["theta"] != start["theta"]
    np.testing.assert_allclose(ours["theta"], theirs["theta"], rtol=1e-9, atol=1e-12)
    listed = client.get(f"/v1/policies/{policy}/challengers").json()["items"]
    assert [c["learning_rate"] for c in listed] == [0.5]
    r = client.patch(f"/v1/policies/{policy}", json={"learning_rate": 0.2})
    assert r.status_code == 200, r.text
    assert client.get(path).json()["learning_rate"] == 0.5  # the challenger's own, from its making


def test_a_challenger_at_another_alpha_makes_the_weighted_article_step_with_it(
    client: TestClient, database_url: str
) -> None:
    """The champion learns at 0.5, the challenger at 0.05 from the same theta: its weights leave 1,
    its theta leaves the champion's, and both are the direct computation's to 1e-9."""
    policy = make_policy(client, learning_rate=0.5)
    start = exported(client, f"/v1/policies/{policy}")
    made = client.post(f"/v1/policies/{policy}/challengers", json={**ARTICLE, "learning_rate": 0.05}).json()
    assert made["learning_rate"] == 0.05
    log = logged_one_by_one(client, policy, 40)
    assert sweep(database_url) == 40
    ours = exported(client, f"/v1/policies/{policy}/challengers/{made['id']}")
    theirs = exported(client, f"/v1/policies/{policy}")
    expected = article_steps(start["theta"], 0.05, log)
    np.testing.assert_allclose(ours["theta"], expected, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(theirs["theta"], article_steps(start["theta"], 0.5, log), rtol=1e-9)
    assert np.max(np.abs(np.asarray(ours["theta"]) - np.asarray(theirs["theta"]))) > 1e-2
    assert np.max(np.abs(expected - article_steps(start["theta"], 0.5, log))) > 1e-2


def test_promotion_installs_the_alpha_and_rollback_restores_the_champions(
    client: TestClient, database_url: str
) -> None:
    """The stuck champion (alpha 1e-9) and a challenger at 0.5: the promotion makes 0.5 the policy's
    learning rate with the challenger's theta (the event's details say it), the rollback puts 1e-9
    and the champion's theta back exactly, a second rollback 0.5 again; a normalised challenger's
    promotion keeps the policy's alpha."""
    policy = make_policy(client)
    made = client.post(f"/v1/policies/{policy}/challengers", json={**ARTICLE, "learning_rate": 0.5}).json()
    logged_one_by_one(client, policy, 30)
    sweep(database_url)
    original = exported(client, f"/v1/policies/{policy}")
    learned = exported(client, f"/v1/policies/{policy}/challengers/{made['id']}")
    r = client.post(f"/v1/policies/{policy}/challengers/{made['id']}/promote", json={"force": True})
    assert r.status_code == 200, r.text
    assert r.json()["details"]["learning_rate"] == 0.5
    promoted = client.get(f"/v1/policies/{policy}").json()
    assert promoted["learning_rate"] == 0.5 and promoted["version"] == original["version"] + 1
    assert exported(client, f"/v1/policies/{policy}")["theta"] == learned["theta"]
    assert client.post(f"/v1/policies/{policy}/rollback").status_code == 200
    assert client.get(f"/v1/policies/{policy}").json()["learning_rate"] == 1e-9
    restored = exported(client, f"/v1/policies/{policy}")
    assert {k: v for k, v in restored.items() if k != "version"} == {
        k: v for k, v in original.items() if k != "version"
    }
    assert client.post(f"/v1/policies/{policy}/rollback").status_code == 200  # undoes the rollback
    assert client.get(f"/v1/policies/{policy}").json()["learning_rate"] == 0.5
    vw = client.post(f"/v1/policies/{policy}/challengers", json={}).json()  # the recommended learner
    assert vw["learning_rate"] is None
    r = client.post(f"/v1/policies/{policy}/challengers/{vw['id']}/promote", json={"force": True})
    assert r.status_code == 200, r.text
    assert client.get(f"/v1/policies/{policy}").json()["learning_rate"] == 0.5


def test_pgs_challengers_shows_an_article_challengers_alpha(client: TestClient) -> None:
    import argparse
    import io

    from service.rollout.cli import challengers as pgs_challengers

    policy = make_policy(client)
    client.post(f"/v1/policies/{policy}/challengers", json={**ARTICLE, "name": "a", "learning_rate": 0.25})
    client.post(f"/v1/policies/{policy}/challengers", json={"name": "vw"})
    out = io.StringIO()
    args = argparse.Namespace(policy_id=policy, url=None, api_key=None)
    assert pgs_challengers(args, out=out, err=io.StringIO(), client=client) == 0
    rows = [line.split()[:3] for line in out.getvalue().splitlines()[2:]]
    assert rows == [["a", "article", "alpha=0.25"], ["vw", "softmax_regression", "0"]]


BAD_BODIES: dict[str, bytes] = {
    "zero": b'{"learner": {"kind": "article"}, "learning_rate": 0}',
    "negative": b'{"learner": {"kind": "article"}, "learning_rate": -0.1}',
    "NaN": b'{"learner": {"kind": "article"}, "learning_rate": NaN}',
    "Infinity": b'{"learner": {"kind": "article"}, "learning_rate": Infinity}',
    "above 1e6": b'{"learner": {"kind": "article"}, "learning_rate": 2e6}',
    "a string": b'{"learner": {"kind": "article"}, "learning_rate": "fast"}',
    "the default learner": b'{"learning_rate": 0.5}',
    "policy_gradient": b'{"learner": {"kind": "policy_gradient"}, "learning_rate": 0.5}',
}


@pytest.mark.parametrize("case", list(BAD_BODIES))
def test_bad_learning_rates_are_refused_naming_the_field_and_change_nothing(
    client: TestClient, database_url: str, case: str
) -> None:
    policy = make_policy(client)
    before = snapshot(database_url)
    r = client.post(
        f"/v1/policies/{policy}/challengers",
        content=BAD_BODIES[case],
        headers={"Content-Type": "application/json"},
    )
    assert r.status_code == 422, r.text
    assert r.headers["content-type"].startswith("application/problem+json")
    problem = r.json()
    assert "learning_rate" in problem["detail"]
    assert any(e["pointer"] == "/learning_rate" for e in problem["errors"]), problem
    assert snapshot(database_url) == before


def test_an_import_of_another_kind_of_learner_takes_or_drops_the_alpha(client: TestClient) -> None:
    """A theta import that changes the learner to a normalised one drops the challenger's alpha (its
    rate is the learner's); back to the article's, it takes the champion's alpha then."""
    policy = make_policy(client, learning_rate=0.5)
    made = client.post(f"/v1/policies/{policy}/challengers", json={**ARTICLE, "learning_rate": 0.05}).json()
    path = f"/v1/policies/{policy}/challengers/{made['id']}"
    theta = exported(client, path)["theta"]
    for learner, expected in (("article", 0.05), ("softmax_regression", None), ("article", 0.5)):
        etag = client.get(f"{path}/theta").headers["etag"]
        body = {"theta": theta, "learner": {"kind": learner}}
        r = client.put(f"{path}/theta", json=body, headers={"If-Match": etag})
        assert r.status_code == 200, r.text
        assert client.get(path).json()["learning_rate"] == expected
