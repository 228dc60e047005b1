"""The evaluations API without workers: creation and its snapshot, every bad input, listing,
cancelling a queued evaluation, and that training-job routes do not see evaluations."""

from __future__ import annotations

from datetime import UTC, datetime, timedelta

from fastapi.testclient import TestClient
from sqlalchemy import create_engine, select

from service.evaluation.models import Evaluation
from tests.policies.conftest import snapshot


def _policy(client: TestClient, **body: object) -> dict[str, object]:
    r = client.post("/v1/policies", json={"template": "hello_world", **body})
    assert r.status_code == 201, r.text
    return r.json()  # type: ignore[no-any-return]


def test_post_queues_an_evaluation_with_its_request_snapshotted(client: TestClient) -> None:
    policy = _policy(client, min_probability=0.05)
    pid = policy["id"]
    theta = client.get(f"/v1/policies/{pid}/theta").json()["theta"]
    other = _policy(client)
    body = {
        "candidates": [
            {"kind": "current"},
            {"kind": "current", "mode": "greedy", "min_probability": 0.1},
            {"kind": "theta", "theta": [[0.0, 5.0, 0.0]]},
            {"kind": "policy", "policy_id": other["id"]},
            {"kind": "uniform"},
            {"kind": "logging"},
        ],
        "seed": 7,
        "min_version": 0,
    }
    before = datetime.now(UTC)
    r = client.post(f"/v1/policies/{pid}/evaluations", json=body)
    assert r.status_code == 202, r.text
    ev = r.json()
    assert r.headers["Location"] == f"/v1/evaluations/{ev['id']}"
    assert ev["status"] == "queued" and ev["policy_id"] == pid and ev["seed"] == 7
    assert ev["progress"] == {"done": 0, "total": None}
    assert ev["observed_mean"] is None and ev["decisions"] is None and ev["method"] is None
    # the window ends when it was asked for; only rewards applied by then count
    until = datetime.fromisoformat(ev["window"]["until"])
    assert before <= until <= datetime.now(UTC) and ev["window"]["rewarded_before"] == ev["window"]["until"]
    assert ev["window"]["since"] is None and ev["window"]["min_version"] == 0
    kinds = [(c["kind"], c["mode"], c["min_probability"], c["policy_id"]) for c in ev["candidates"]]
    assert kinds == [
        ("current", "sample", 0.05, None),  # the policy's own floor by default
        ("current", "greedy", 0.1, None),
        ("theta", "sample", 0.05, None),
        ("policy", "sample", 0.0, other["id"]),  # the other policy's floor
        ("uniform", "sample", 0.0, None),
        ("logging", "sample", 0.0, None),
    ]
    assert all(c["estimates"] is None and c["warnings"] == [] for c in ev["candidates"])
    assert client.get(f"/v1/evaluations/{ev['id']}").json() == ev
    # `current` is the theta of now: a later change of the policy's theta does not reach it
    client.put(f"/v1/policies/{pid}/theta", json={"theta": [[9.0, 9.0, 9.0]]}, headers={"If-Match": "0"})
    engine = create_engine(client.app.state.settings.database_url)  # type: ignore[attr-defined]  # the stored request
    with engine.connect() as conn:
        stored = conn.execute(select(Evaluation.request).where(Evaluation.id == ev["id"])).scalar_one()
    engine.dispose()
    assert stored["candidates"][0]["theta"] == theta and stored["candidates"][0]["policy_version"] == 0
    assert stored["shape"] == {
        "feature_map": "identity", "bias": False, "state_size": 1, "n_features": 1, "head_sizes": [3]
    }  # fmt: skip


def test_every_bad_request_gets_a_4xx_problem_and_changes_nothing(
    client: TestClient, database_url: str
) -> None:
    hello = _policy(client)
    puck = client.post("/v1/policies", json={"template": "puck_world"}).json()
    url = f"/v1/policies/{hello['id']}/evaluations"
    now = datetime.now(UTC)
    current = {"kind": "current"}
    before = snapshot(database_url)
    bad: list[tuple[str, object, int, str]] = [
        ("/v1/policies/nope/evaluations", {"candidates": [current]}, 404, "There is no policy nope"),
        (url, {"candidates": []}, 422, "candidates"),
        (url, {}, 422, "candidates"),
        (url, {"candidates": [current] * 9}, 422, "candidates"),
        (url, {"candidates": [{"kind": "best"}]}, 422, "candidates"),
        (url, {"candidates": [{"kind": "theta", "theta": [[1.0, 2.0]]}]}, 422, "expected a 1 x 3 theta"),
        (url, {"candidates": [{"kind": "theta", "theta": [[1, 2, 3], [4, 5, 6]]}]}, 422, "1 x 3"),
        (url, {"candidates": [{"kind": "theta"}]}, 422, "theta"),
        (url, {"candidates": [{"kind": "policy", "policy_id": "nope"}]}, 404, "There is no policy nope"),
        (url, {"candidates": [{"kind": "policy", "policy_id": puck["id"]}]}, 422, "does not fit"),
        (url, {"candidates": [{"kind": "current", "mode": "best"}]}, 422, "mode"),
        (url, {"candidates": [{"kind": "uniform", "mode": "greedy"}]}, 422, "mode"),
        (url, {"candidates": [{"kind": "logging", "min_probability": 0.1}]}, 422, "min_probability"),
        (url, {"candidates": [{"kind": "current", "min_probability": 0.5}]}, 422, "more than 1 / 3"),
        (url, {"candidates": [{"kind": "current", "min_probability": -1}]}, 422, "min_probability"),
        (url, {"candidates": [current], "since": now.isoformat(), "until": (now - timedelta(1)).isoformat()},
         422, "is after until"),
        (url, {"candidates": [current], "min_version": 5, "max_version": 2}, 422, "above max_version"),
        (url, {"candidates": [current], "since": "yesterday"}, 422, "since"),
        (url, {"candidates": [current], "seed": -1}, 422, "seed"),
        (url, {"candidates": [current], "surprise": 1}, 422, "surprise"),
    ]  # fmt: skip
    for path, body, code, words in bad:
        r = client.post(path, json=body)
        assert r.status_code == code, (body, r.status_code, r.text)
        assert r.headers["content-type"] == "application/problem+json", body
        assert words in r.text, (body, r.text)
    assert snapshot(database_url) == before


def test_list_is_newest_first_and_paginated_and_jobs_routes_do_not_see_evaluations(
    client: TestClient,
) -> None:
    pid = _policy(client)["id"]
    other = _policy(client)["id"]
    ids = [
        client.post(f"/v1/policies/{pid}/evaluations", json={"candidates": [{"kind": "uniform"}]}).json()[
            "id"
        ]
        for _ in range(3)
    ]
    client.post(f"/v1/policies/{other}/evaluations", json={"candidates": [{"kind": "uniform"}]})
    page = client.get(f"/v1/policies/{pid}/evaluations", params={"limit": 2}).json()
    assert page["total"] == 3 and [e["id"] for e in page["items"]] == ids[::-1][:2]
    rest = client.get(f"/v1/policies/{pid}/evaluations", params={"limit": 2, "offset": 2}).json()
    assert [e["id"] for e in rest["items"]] == ids[:1]
    assert client.get("/v1/policies/nope/evaluations").status_code == 404
    # evaluations share the queue's table, not the training jobs' routes
    assert client.get("/v1/jobs").json()["total"] == 0
    assert client.get(f"/v1/jobs/{ids[0]}").status_code == 404
    assert client.post(f"/v1/jobs/{ids[0]}/cancel").status_code == 404
    assert client.get("/v1/evaluations/nope").status_code == 404


def test_cancelling_a_queued_evaluation_is_immediate_and_idempotent(client: TestClient) -> None:
    pid = _policy(client)["id"]
    ev = client.post(f"/v1/policies/{pid}/evaluations", json={"candidates": [{"kind": "current"}]}).json()
    r = client.post(f"/v1/evaluations/{ev['id']}/cancel")
    assert r.status_code == 200 and r.json()["status"] == "cancelled" and r.json()["cancel_requested"]
    assert r.json()["finished_at"] is not None
    assert client.post(f"/v1/evaluations/{ev['id']}/cancel").json()["status"] == "cancelled"
    assert client.post("/v1/evaluations/nope/cancel").status_code == 404
    # deleting the policy deletes its evaluations
    assert client.delete(f"/v1/policies/{pid}").status_code == 204
    assert client.get(f"/v1/evaluations/{ev['id']}").status_code == 404


def test_evaluations_count_towards_the_per_key_limit_of_active_jobs(database_url: str) -> None:
    from service.app import create_app
    from service.config import Settings

    with TestClient(create_app(Settings(database_url=database_url, max_active_jobs_per_key=2))) as c:
        pid = _policy(c)["id"]
        body = {"candidates": [{"kind": "uniform"}]}
        assert c.post(f"/v1/policies/{pid}/evaluations", json=body).status_code == 202
        assert c.post("/v1/jobs", json={"environment": "hello_world", "epochs": 3}).status_code == 202
        r = c.post(f"/v1/policies/{pid}/evaluations", json=body)
        assert r.status_code == 429 and "Retry-After" in r.headers
        assert c.get(f"/v1/policies/{pid}/evaluations").json()["total"] == 1
