"""The challengers' scores over time (GET .../score-history) and a challenger's theta import (PUT
.../challengers/{cid}/theta), on both databases; the chore is run in process, round by round."""

from __future__ import annotations

import json
from datetime import timedelta
from functools import partial
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import text

from service.chores.runner import Chore, run
from service.db import make_engine, utcnow
from service.rollout.chore import guard_champions, learn_and_score
from service.rollout.score_history import ScoreSchedule, prune_score_history
from tests.engines import engine_for
from tests.policies.conftest import snapshot
from tests.rollout.helpers import make_policy, play


def sweep(database_url: str, schedule: ScoreSchedule, batch: int = 500) -> int:
    learn = partial(learn_and_score, clip=10.0, history=schedule)
    guard = partial(guard_champions, clip=10.0)
    return run(engine_for(database_url), Chore("rollout", batch, (learn, guard)))


EVERY_50 = ScoreSchedule(every=50, seconds=3600.0, points=500)


def scores(client: TestClient, policy: str, **params: str) -> dict[str, Any]:
    r = client.get(f"/v1/policies/{policy}/score-history", params=params)
    assert r.status_code == 200, r.text
    body: dict[str, Any] = r.json()
    return body


def count_rows(database_url: str) -> int:
    with engine_for(database_url, plain=True).connect() as conn:
        return int(conn.execute(text("SELECT count(*) FROM challenger_scores")).scalar_one())


def test_a_row_every_so_many_events_on_the_log(client: TestClient, database_url: str) -> None:
    """300 events read in one batch give a point at 50, 100, ..., 300 events, each at its place on the
    log; the newest is the board GET .../challengers shows; both sides' intervals narrow."""
    policy = make_policy(client)
    made = client.post(f"/v1/policies/{policy}/challengers", json={"name": "vw", "start": "zeros"}).json()
    assert scores(client, policy)["items"][0]["points"] == []
    play(client, policy, 300)
    assert sweep(database_url, EVERY_50) == 300
    body = scores(client, policy)
    (item,) = body["items"]
    assert item["challenger_id"] == made["id"] and item["name"] == "vw" and item["status"] == "active"
    points = item["points"]
    assert [p["estimate"]["events"] for p in points] == [50, 100, 150, 200, 250, 300]
    assert [p["champion"]["events"] for p in points] == [50, 100, 150, 200, 250, 300]
    assert {p["segment"] for p in points} == {0}
    versions = [p["log_version"] for p in points]
    assert versions == sorted(versions) and versions[-1] == body["champion_version"]
    current = client.get(f"/v1/policies/{policy}/challengers/{made['id']}").json()
    assert points[-1]["estimate"] == current["estimate"] and points[-1]["champion"] == current["champion"]
    widths = [p["champion"]["upper"] - p["champion"]["lower"] for p in points]
    assert widths == sorted(widths, reverse=True)
    assert sweep(database_url, EVERY_50) == 0 and count_rows(database_url) == 6  # nothing new: no row
    play(client, policy, 30)  # 30 more: under 50 since the last row, and the last row is recent
    sweep(database_url, EVERY_50)
    assert count_rows(database_url) == 6
    play(client, policy, 20)
    sweep(database_url, EVERY_50)
    assert [p["estimate"]["events"] for p in scores(client, policy)["items"][0]["points"]][-1] == 350


def test_a_row_after_a_while_when_events_are_few(client: TestClient, database_url: str) -> None:
    """`seconds` = 0: every batch with new events ends with a row, however few events it had."""
    policy = make_policy(client)
    client.post(f"/v1/policies/{policy}/challengers", json={})
    often = ScoreSchedule(every=1000, seconds=0.0, points=500)
    play(client, policy, 7)
    sweep(database_url, often)
    play(client, policy, 5)
    sweep(database_url, often)
    sweep(database_url, often)  # no new events: no row
    points = scores(client, policy)["items"][0]["points"]
    assert [p["estimate"]["events"] for p in points] == [7, 12]


def test_rows_are_bounded_keeping_the_span(client: TestClient, database_url: str) -> None:
    policy = make_policy(client)
    client.post(f"/v1/policies/{policy}/challengers", json={})
    tight = ScoreSchedule(every=1, seconds=3600.0, points=10)
    play(client, policy, 100)
    sweep(database_url, tight, batch=30)  # 4 batches, each thinning past 10
    events = [p["estimate"]["events"] for p in scores(client, policy)["items"][0]["points"]]
    assert len(events) <= 10 and events[0] == 1 and events[-1] == 100
    assert events == sorted(events)


def test_a_promotion_ends_a_series_and_starts_the_others_afresh(
    client: TestClient, database_url: str
) -> None:
    policy = make_policy(client)
    first = client.post(f"/v1/policies/{policy}/challengers", json={"name": "a"}).json()
    second = client.post(f"/v1/policies/{policy}/challengers", json={"name": "b", "start": "zeros"}).json()
    play(client, policy, 100)
    sweep(database_url, EVERY_50)
    r = client.post(f"/v1/policies/{policy}/challengers/{first['id']}/promote", json={"force": True})
    assert r.status_code == 200, r.text
    promoted_at = r.json()["from_version"]
    play(client, policy, 100)
    sweep(database_url, EVERY_50)
    a, b = scores(client, policy)["items"]
    assert a["status"] == "promoted" and max(p["log_version"] for p in a["points"]) <= promoted_at
    assert [(p["segment"], p["estimate"]["events"]) for p in b["points"]] == [
        (0, 50),
        (0, 100),
        (1, 50),
        (1, 100),
    ]
    assert all(p["log_version"] > promoted_at for p in b["points"] if p["segment"] == 1)
    only = scores(client, policy, challenger_id=second["id"])["items"]
    assert [c["challenger_id"] for c in only] == [second["id"]]
    r = client.get(f"/v1/policies/{policy}/score-history", params={"challenger_id": "nope"})
    assert r.status_code == 404 and r.headers["content-type"].startswith("application/problem+json")
    assert client.get("/v1/policies/nope/score-history").status_code == 404
    assert client.delete(f"/v1/policies/{policy}/challengers/{second['id']}").status_code == 204
    assert count_rows(database_url) == len(a["points"])  # its rows went with it


def test_retention_deletes_old_rows_only(client: TestClient, database_url: str) -> None:
    policy = make_policy(client)
    client.post(f"/v1/policies/{policy}/challengers", json={})
    play(client, policy, 200)
    sweep(database_url, EVERY_50)
    engine = make_engine(database_url)
    with engine.begin() as conn:
        old = utcnow() - timedelta(days=100)
        ids = conn.execute(text("SELECT id FROM challenger_scores ORDER BY seq LIMIT 2")).scalars().all()
        for i in ids:
            conn.execute(
                text("UPDATE challenger_scores SET recorded_at = :t WHERE id = :i"), {"t": old, "i": i}
            )
    engine.dispose()
    engine = make_engine(database_url)
    try:
        assert run(engine, Chore("retention", 500, (partial(prune_score_history, retention_days=90.0),))) == 2
    finally:
        engine.dispose()
    events = [p["estimate"]["events"] for p in scores(client, policy)["items"][0]["points"]]
    assert events == [150, 200]


# The challenger's theta import.


def export(client: TestClient, policy: str, cid: str) -> tuple[dict[str, Any], str]:
    r = client.get(f"/v1/policies/{policy}/challengers/{cid}/theta")
    assert r.status_code == 200, r.text
    return r.json(), r.headers["etag"]


def test_import_a_challengers_theta_as_its_next_version(client: TestClient, database_url: str) -> None:
    """One challenger's export (theta, learner, state) imported into another makes the same export,
    at the next version; its scores start afresh (a new segment) and it learns on from its cursor."""
    policy = make_policy(client)
    a = client.post(f"/v1/policies/{policy}/challengers", json={"start": "zeros"}).json()
    b = client.post(
        f"/v1/policies/{policy}/challengers", json={"learner": {"kind": "policy_gradient"}}
    ).json()
    play(client, policy, 100)
    sweep(database_url, EVERY_50)
    learned, _ = export(client, policy, a["id"])
    before, etag = export(client, policy, b["id"])
    assert etag == f'"{before["version"]}"'
    body = {k: learned[k] for k in ("theta", "learner", "learner_state", "min_probability")}
    r = client.put(
        f"/v1/policies/{policy}/challengers/{b['id']}/theta", json={**body, "min_probability": 0.05},
        headers={"If-Match": etag},
    )  # fmt: skip
    assert r.status_code == 200, r.text
    assert r.headers["etag"] == f'"{before["version"] + 1}"'
    after, _ = export(client, policy, b["id"])
    assert after["version"] == before["version"] + 1
    assert after["theta"] == learned["theta"] and after["learner"] == learned["learner"]
    assert after["learner_state"] == learned["learner_state"] and after["min_probability"] == 0.05
    out = client.get(f"/v1/policies/{policy}/challengers/{b['id']}").json()
    assert out["min_probability"] == 0.05 and out["estimate"]["events"] == 0 and out["learned"] == 100
    play(client, policy, 50)
    sweep(database_url, EVERY_50)
    points = scores(client, policy, challenger_id=b["id"])["items"][0]["points"]
    assert [(p["segment"], p["estimate"]["events"]) for p in points] == [(0, 50), (0, 100), (1, 50)]
    again, _ = export(client, policy, b["id"])
    assert again["version"] == after["version"] + 1 and again["theta"] != after["theta"]
    # Without the state: it starts afresh; the learner is kept.
    r = client.put(
        f"/v1/policies/{policy}/challengers/{b['id']}/theta", json={"theta": [[0.0, 1.0, 0.0]]},
        headers={"If-Match": f'"{again["version"]}"'},
    )  # fmt: skip
    assert r.status_code == 200, r.text
    assert r.json()["learner_state"] is None and r.json()["learner"] == learned["learner"]
    assert r.json()["theta"] == [[0.0, 1.0, 0.0]]


BAD_IMPORTS: list[tuple[str, Any, int]] = [
    ("wrong shape", {"theta": [[0.0, 1.0]]}, 422),
    ("two rows", {"theta": [[0.0, 1.0, 0.0], [0.0, 1.0, 0.0]]}, 422),
    ("no rows", {"theta": []}, 422),
    ("NaN", '{"theta": [[0.0, NaN, 0.0]]}', 422),
    ("Infinity", '{"theta": [[0.0, Infinity, 0.0]]}', 422),
    ("a string", {"theta": [[0.0, "x", 0.0]]}, 422),
    ("unknown field", {"theta": [[0.0, 1.0, 0.0]], "options": {}}, 422),
    ("floor too high", {"theta": [[0.0, 1.0, 0.0]], "min_probability": 0.5}, 422),
    ("bad learner", {"theta": [[0.0, 1.0, 0.0]], "learner": {"kind": "nope"}}, 422),
    (
        "state of another size",
        {
            "theta": [[0.0, 1.0, 0.0]],
            "learner_state": {"scale": [1.0], "g2": [1.0], "norm_sum": 1, "count": 1},
        },
        422,
    ),
    (
        "negative state",
        {
            "theta": [[0.0, 1.0, 0.0]],
            "learner_state": {"scale": [-1.0] * 3, "g2": [1.0] * 3, "norm_sum": 1, "count": 1},
        },
        422,
    ),
]


@pytest.mark.parametrize(("case", "body", "status"), BAD_IMPORTS, ids=[c for c, _, _ in BAD_IMPORTS])
def test_bad_imports_are_refused_and_change_nothing(
    client: TestClient, database_url: str, case: str, body: Any, status: int
) -> None:
    policy = make_policy(client)
    made = client.post(f"/v1/policies/{policy}/challengers", json={}).json()
    play(client, policy, 60)
    sweep(database_url, EVERY_50)
    _, etag = export(client, policy, made["id"])
    before = snapshot(database_url)
    url = f"/v1/policies/{policy}/challengers/{made['id']}/theta"
    headers = {"If-Match": etag, "Content-Type": "application/json"}
    content = body if isinstance(body, str) else json.dumps(body)
    r = client.put(url, content=content, headers=headers)
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith("application/problem+json")
    assert r.json()["detail"]
    assert snapshot(database_url) == before


def test_imports_need_the_current_version_and_an_active_challenger(
    client: TestClient, database_url: str
) -> None:
    policy = make_policy(client)
    made = client.post(f"/v1/policies/{policy}/challengers", json={}).json()
    url = f"/v1/policies/{policy}/challengers/{made['id']}/theta"
    good = {"theta": [[0.0, 1.0, 0.0]]}
    play(client, policy, 10)
    sweep(database_url, EVERY_50)
    before = snapshot(database_url)
    r = client.put(url, json=good)
    assert r.status_code == 428, r.text
    r = client.put(url, json=good, headers={"If-Match": '"0"'})  # the chore made it version 1
    assert r.status_code == 412 and r.headers["etag"] == '"1"', r.text
    r = client.put(url, json=good, headers={"If-Match": "one"})
    assert r.status_code == 422, r.text
    r = client.put(f"/v1/policies/{policy}/challengers/nope/theta", json=good, headers={"If-Match": '"1"'})
    assert r.status_code == 404, r.text
    r = client.put(
        f"/v1/policies/nope/challengers/{made['id']}/theta", json=good, headers={"If-Match": '"1"'}
    )
    assert r.status_code == 404, r.text
    assert snapshot(database_url) == before
    assert client.post(
        f"/v1/policies/{policy}/challengers/{made['id']}/promote", json={"force": True}
    ).is_success
    before = snapshot(database_url)
    r = client.put(url, json=good, headers={"If-Match": '"1"'})
    assert r.status_code == 409 and "promoted" in r.json()["detail"], r.text
    assert snapshot(database_url) == before
    assert np.asarray(client.get(f"/v1/policies/{policy}/theta").json()["theta"]).shape == (1, 3)


def test_a_large_challengers_state_imports_as_it_was_exported(client: TestClient, database_url: str) -> None:
    """Above one page (600 numbers) a challenger's arrays are stored by output, as its policy's
    (service/policies/domain.py's by_output): an imported learner state is stored so too, and
    exports as it was imported."""
    heads = [{"name": "action", "actions": [f"a{i}" for i in range(10)]}]
    policy = client.post("/v1/policies", json={"features": 59, "bias": True, "heads": heads}).json()["id"]
    a = client.post(f"/v1/policies/{policy}/challengers", json={"start": "zeros"}).json()
    b = client.post(f"/v1/policies/{policy}/challengers", json={"start": "zeros"}).json()
    states = [[0.01 * (i + j) for i in range(59)] for j in range(6)]
    r = client.post(f"/v1/policies/{policy}/decisions/batch", json={"states": states})
    rewards = [{"decision_id": d["id"], "reward": 1.0} for d in r.json()["decisions"]]
    assert client.post(f"/v1/policies/{policy}/rewards", json={"rewards": rewards}).status_code == 200
    sweep(database_url, EVERY_50)
    learned, _ = export(client, policy, a["id"])
    assert learned["learner_state"] is not None
    _, etag = export(client, policy, b["id"])
    body = {k: learned[k] for k in ("theta", "learner", "learner_state")}
    r = client.put(
        f"/v1/policies/{policy}/challengers/{b['id']}/theta", json=body, headers={"If-Match": etag}
    )
    assert r.status_code == 200, r.text
    after, _ = export(client, policy, b["id"])
    assert after["learner_state"] == learned["learner_state"] and after["theta"] == learned["theta"]
