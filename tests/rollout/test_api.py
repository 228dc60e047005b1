"""Challengers, promotion, rollback and the guard through the API, on both databases; the chore is
run in process, round by round, and the tests wait on what it did (events), never on a clock."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from tests.policies.conftest import snapshot
from tests.rollout.helpers import make_policy, play, sweep


def challengers(client: TestClient, policy: str) -> dict[str, Any]:
    r = client.get(f"/v1/policies/{policy}/challengers")
    assert r.status_code == 200, r.text
    body: dict[str, Any] = r.json()
    return body


def history(client: TestClient, policy: str) -> list[dict[str, Any]]:
    r = client.get(f"/v1/policies/{policy}/history")
    assert r.status_code == 200, r.text
    items: list[dict[str, Any]] = r.json()["items"]
    return items


def theta(client: TestClient, policy: str) -> dict[str, Any]:
    r = client.get(f"/v1/policies/{policy}/theta")
    assert r.status_code == 200, r.text
    body: dict[str, Any] = r.json()
    return body


def test_a_challenger_learns_and_is_scored_off_the_log(client: TestClient, database_url: str) -> None:
    policy = make_policy(client)
    r = client.post(f"/v1/policies/{policy}/challengers", json={"name": "vw-like", "start": "zeros"})
    assert r.status_code == 201, r.text
    made = r.json()
    assert made["learner"]["kind"] == "softmax_regression" and made["status"] == "active"
    assert made["estimate"]["events"] == 0 and made["estimate"]["estimate"] is None
    actions = play(client, policy, 300)
    assert sweep(database_url) == 300
    listed = challengers(client, policy)
    assert listed["reward_range"] == [-1.0, 1.0]  # every reward logged so far was -1 or +1
    (item,) = listed["items"]
    assert item["learned"] == 300 and item["version"] >= 1
    mean = float(np.mean([1.0 if a == 1 else -1.0 for a in actions]))
    champion = item["champion"]
    assert champion["events"] == 300 and champion["estimate"] == pytest.approx(mean)
    assert champion["lower"] < mean < champion["upper"]
    estimate = item["estimate"]
    assert estimate["lower"] <= estimate["upper"] and 0 < estimate["effective_sample_size"] <= 300
    assert estimate["estimate"] > champion["estimate"]  # it learned the middle action off the log
    exported = client.get(f"/v1/policies/{policy}/challengers/{made['id']}/theta").json()
    assert np.argmax(exported["theta"][0]) == 1 and exported["learner_state"] is not None
    assert sweep(database_url) == 0  # its cursor is past every reward: nothing is read twice
    assert challengers(client, policy)["items"][0]["learned"] == 300
    assert client.delete(f"/v1/policies/{policy}/challengers/{made['id']}").status_code == 204
    assert challengers(client, policy)["items"] == []
    assert client.get(f"/v1/policies/{policy}/challengers/{made['id']}").status_code == 404


@pytest.mark.parametrize(
    ("path", "body"),
    [
        ("challengers", {"learner": {"kind": "nope"}}),
        ("challengers", {"learner": {"learning_rate": -1}}),
        ("challengers", {"min_probability": 0.5}),  # more than 1/3 on three actions
        ("challengers", {"start": "random"}),
        ("challengers", {"unknown": 1}),
        ("challengers", {"min_probability": "NaN"}),
    ],
)
def test_bad_challengers_are_refused_and_change_nothing(
    client: TestClient, database_url: str, path: str, body: dict[str, Any]
) -> None:
    policy = make_policy(client)
    before = snapshot(database_url)
    r = client.post(f"/v1/policies/{policy}/{path}", json=body)
    assert r.status_code == 422, r.text
    assert r.headers["content-type"].startswith("application/problem+json")
    assert r.json()["detail"]
    assert snapshot(database_url) == before


@pytest.mark.parametrize(
    "body",
    [
        {"reward_range": [1, 0]},
        {"confidence": 1.5},
        {"rule": "lower_vs_middle"},
        {"rollback_guard": {"window": 1}},
        {"rollback_guard": {"window": 100}, "remove_rollback_guard": True},
    ],
)
def test_bad_rollout_settings_are_refused_and_change_nothing(
    client: TestClient, database_url: str, body: dict[str, Any]
) -> None:
    policy = make_policy(client)
    before = snapshot(database_url)
    r = client.patch(f"/v1/policies/{policy}/safe-rollout", json=body)
    assert r.status_code == 422, r.text
    assert r.headers["content-type"].startswith("application/problem+json")
    assert snapshot(database_url) == before


def test_refused_promotions_and_rollbacks_change_nothing(client: TestClient, database_url: str) -> None:
    policy = make_policy(client)
    before = snapshot(database_url)
    r = client.post(f"/v1/policies/{policy}/rollback")
    assert r.status_code == 409 and "no promotion" in r.json()["detail"]
    assert client.post(f"/v1/policies/{policy}/challengers/nope/promote").status_code == 404
    assert client.post("/v1/policies/nope/challengers", json={}).status_code == 404
    assert snapshot(database_url) == before
    made = client.post(f"/v1/policies/{policy}/challengers", json={}).json()
    play(client, policy, 20)
    sweep(database_url)
    before = snapshot(database_url)
    r = client.post(f"/v1/policies/{policy}/challengers/{made['id']}/promote")
    assert r.status_code == 409 and "not eligible" in r.json()["detail"], r.text
    assert snapshot(database_url) == before


def test_manual_promotion_then_rollback(client: TestClient, database_url: str) -> None:
    policy = make_policy(client)
    made = client.post(
        f"/v1/policies/{policy}/challengers",
        json={"learner": {"kind": "policy_gradient"}, "min_probability": 0.1},
    ).json()
    play(client, policy, 50)
    sweep(database_url)
    original = theta(client, policy)  # the champion as it is when it is replaced
    learned = client.get(f"/v1/policies/{policy}/challengers/{made['id']}/theta").json()["theta"]
    r = client.post(f"/v1/policies/{policy}/challengers/{made['id']}/promote", json={"force": True})
    assert r.status_code == 200, r.text
    event = r.json()
    assert event["kind"] == "promotion" and event["trigger"] == "manual" and event["actor"] == "anonymous"
    assert event["details"]["forced"] is True and event["details"]["champion"]["events"] == 50
    assert event["to_version"] == event["from_version"] + 1
    promoted = theta(client, policy)
    assert promoted["version"] == event["to_version"] and promoted["theta"] == learned
    assert promoted["learner"]["kind"] == "policy_gradient"
    assert client.get(f"/v1/policies/{policy}").json()["min_probability"] == 0.1
    assert challengers(client, policy)["items"] == []  # promoted: no longer a challenger
    r = client.post(f"/v1/policies/{policy}/rollback")
    assert r.status_code == 200, r.text
    back = r.json()
    assert back["kind"] == "rollback" and back["details"]["restored"] == event["id"]
    restored = theta(client, policy)
    assert restored["theta"] == original["theta"] and restored["learner"] == original["learner"]
    assert restored["version"] == event["to_version"] + 1
    assert [e["kind"] for e in history(client, policy)] == ["rollback", "promotion"]


def test_auto_promotion_then_the_guard_rolls_back(client: TestClient, database_url: str) -> None:
    """A challenger that learns the middle action is promoted by the chore once its lower bound
    passes the stuck champion's upper bound; then every reward turns to -1, and the guard, armed by
    the promotion, rolls the champion back within its first window."""
    policy = make_policy(client)
    original = theta(client, policy)
    r = client.patch(
        f"/v1/policies/{policy}/safe-rollout",
        json={"reward_range": [-1, 1], "rollback_guard": {"window": 200, "confidence": 0.95}},
    )
    assert r.status_code == 200 and r.json()["guard_armed"] is False, r.text
    made = client.post(f"/v1/policies/{policy}/challengers", json={"start": "zeros", "auto_promote": True})
    events = 0
    while not history(client, policy):
        assert events < 3000, "no automatic promotion after 3,000 events"
        play(client, policy, 100)
        events += 100
        sweep(database_url)
    (promotion,) = history(client, policy)
    assert promotion["trigger"] == "auto" and promotion["actor"] == "worker"
    assert promotion["challenger_id"] == made.json()["id"] and promotion["details"]["eligible"] is True
    bound = promotion["details"]["bound"]
    assert bound["challenger_lower"] > bound["champion_upper"]
    assert theta(client, policy)["learner"]["kind"] == "softmax_regression"
    assert client.get(f"/v1/policies/{policy}/safe-rollout").json()["guard_armed"] is True
    after = 0
    while len(history(client, policy)) < 2:
        assert after < 600, "the guard did not roll back within three windows"
        play(client, policy, 100, reward=lambda a: -1.0)
        after += 100
        sweep(database_url)
    rollback = history(client, policy)[0]
    assert rollback["kind"] == "rollback" and rollback["trigger"] == "guard", rollback
    assert rollback["details"]["window_upper"] < rollback["details"]["previous_champion_lower"]
    assert after <= 200  # the first window of 200 was enough
    restored = theta(client, policy)  # the stuck champion, which had learned at a rate of 1e-9 since
    np.testing.assert_allclose(restored["theta"], original["theta"], atol=1e-5)
    assert restored["learner"]["kind"] == "article"
    assert client.get(f"/v1/policies/{policy}/safe-rollout").json()["guard_armed"] is False
    metrics = client.get("/metrics").text
    assert 'pgs_rollout_events_total{kind="rollback",trigger="guard"} 1' in metrics


def test_deleting_a_policy_deletes_its_challengers_and_history(client: TestClient, database_url: str) -> None:
    from sqlalchemy import create_engine, text

    policy = make_policy(client)
    made = client.post(f"/v1/policies/{policy}/challengers", json={}).json()
    play(client, policy, 10)
    sweep(database_url)
    assert client.post(
        f"/v1/policies/{policy}/challengers/{made['id']}/promote", json={"force": True}
    ).is_success
    assert client.delete(f"/v1/policies/{policy}").status_code == 204
    engine = create_engine(database_url)
    with engine.connect() as conn:
        for table in ("challengers", "policy_rollouts", "rollout_events"):
            assert conn.execute(text(f"SELECT count(*) FROM {table}")).scalar() == 0, table
    engine.dispose()


def test_two_workers_sweeping_at_once_learn_each_reward_once(client: TestClient, database_url: str) -> None:
    """Two chores at once (two workers' rounds): each challenger is taken by one of them (FOR UPDATE
    SKIP LOCKED on PostgreSQL, one writer on SQLite), so every challenger learns from every reward
    exactly once, whoever swept it."""
    import threading

    policy = make_policy(client)
    ids = [client.post(f"/v1/policies/{policy}/challengers", json={}).json()["id"] for _ in range(4)]
    play(client, policy, 300)
    start = threading.Barrier(2)
    errors: list[BaseException] = []

    def worker() -> None:
        start.wait()
        try:
            sweep(database_url, batch=50)
        except BaseException as exc:  # reported below, in the test's thread
            errors.append(exc)

    threads = [threading.Thread(target=worker) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    sweep(database_url)  # whatever a worker skipped (held by the other) is read now
    learned = {c["id"]: c["learned"] for c in challengers(client, policy)["items"]}
    assert learned == dict.fromkeys(ids, 300)


def test_pgs_challengers_prints_the_table(client: TestClient, database_url: str) -> None:
    """`pgs challengers` (service/rollout/cli.py) on the same answer: a line per challenger with its
    events, estimate, interval and the champion's; 2 and the problem's detail for an unknown policy."""
    import argparse
    import io

    from service.rollout.cli import challengers as pgs_challengers

    policy = make_policy(client)
    client.post(f"/v1/policies/{policy}/challengers", json={"name": "fast", "auto_promote": True})
    play(client, policy, 40)
    sweep(database_url)
    out, err = io.StringIO(), io.StringIO()
    args = argparse.Namespace(policy_id=policy, url=None, api_key=None)
    assert pgs_challengers(args, out=out, err=err, client=client) == 0
    lines = out.getvalue().splitlines()
    assert "rule lower_vs_upper, confidence 0.95, reward range [-1, 1]" in lines[0]
    assert lines[1].split()[:3] == ["challenger", "learner", "events"]
    assert lines[2].split()[:4] == ["fast", "softmax_regression", "auto", "40"]
    args = argparse.Namespace(policy_id="nope", url=None, api_key=None)
    assert pgs_challengers(args, out=out, err=err, client=client) == 2
    assert "There is no policy nope" in err.getvalue()
