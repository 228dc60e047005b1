"""`POST/GET evaluations`, `GET/DELETE evaluations/{id}`: offline evaluation of a loop's events."""

from __future__ import annotations

import threading
from datetime import timedelta
from typing import Any

import httpx
import numpy as np
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import select, update

from service.config import Settings
from service.db import transaction, utcnow
from service.personalizer import evaluations
from service.personalizer.evaluation_models import PersonalizerEvaluation
from service.personalizer.models import PersonalizerEvent
from service.personalizer.service import Personalizer
from tests.conftest import Server
from tests.personalizer.conftest import BASE
from tests.waiting import DEADLINE, wait_until

PREFERRED = {"a": "x", "b": "z"}


def _iso(seconds_from_now: float) -> str:
    return (utcnow() + timedelta(seconds=seconds_from_now)).isoformat().replace("+00:00", "Z")


def _body(user: str, event_id: str) -> dict[str, Any]:
    return {
        "contextFeatures": [{"user": {"type": user}}],
        "actions": [{"id": i, "features": [{"topic": i}]} for i in ("x", "y", "z")],
        "eventId": event_id,
    }


def _simulate(post: Any, rounds: int, prefix: str = "e") -> None:
    """Two user types, three actions, a hidden preference per type: reward 1 for it, else 0."""
    rng = np.random.default_rng(7)
    for i in range(rounds):
        user = "a" if rng.random() < 0.5 else "b"
        body = post(f"{BASE}/rank", json=_body(user, f"{prefix}{i}")).json()
        value = 1.0 if body["rewardActionId"] == PREFERRED[user] else 0.0
        assert post(f"{BASE}/events/{prefix}{i}/reward", json={"value": value}).status_code == 204


def _create(client: TestClient, **extra: Any) -> Any:
    body = {"name": "week 1", "startTime": _iso(-3600), "endTime": _iso(3600), "policies": [], **extra}
    return client.post(f"{BASE}/evaluations", json=body)


def _by_name(evaluation: dict[str, Any]) -> dict[str, dict[str, Any]]:
    return {p["name"]: p for p in evaluation["policyResults"]}


def test_an_evaluation_scores_the_online_policy_the_baseline_random_the_model_and_custom_policies(
    client: TestClient, loops: Personalizer
) -> None:
    _simulate(client.post, 240)
    created = _create(
        client,
        policies=[
            {
                "name": "fast",
                "arguments": "--cb_explore_adf --epsilon 0.2 --power_t 0 -l 1 --cb_type mtr -q ::",
            }
        ],
        enableOfflineExperimentation=True,
    )
    assert created.status_code == 201, created.text
    pending = created.json()
    assert pending["status"] == "pending" and pending["policyResults"] == []
    assert created.headers["location"] == f"/personalizer/v1.0/evaluations/{pending['id']}"
    # A reward learned after the creation is not in the evaluation (the window is fixed then).
    client.post(f"{BASE}/rank", json=_body("a", "late"))
    client.post(f"{BASE}/events/late/reward", json={"value": 1.0})

    assert evaluations.run_one(loops.engine) == pending["id"]
    assert evaluations.run_one(loops.engine) is None  # nothing else pending
    done = client.get(f"{BASE}/evaluations/{pending['id']}").json()
    assert done["status"] == "completed" and done["events"] == 240
    results = _by_name(done)
    assert list(results)[:5] == ["Online policy", "Baseline", "Random", "Current model", "fast"]
    assert [p["policySource"] for p in done["policyResults"][5:]] == ["OfflineExperimentation"] * 5
    assert done["optimalPolicy"] in results

    with loops.sessions() as session:
        events = [e for e in session.scalars(select(PersonalizerEvent)) if e.event_id != "late"]
    rewards = np.array([e.applied_reward for e in events])
    mu = np.array([e.probability for e in events])
    chosen = np.array([e.chosen for e in events])

    online = results["Online policy"]
    assert online["estimates"]["ips"]["estimate"] == pytest.approx(rewards.mean())
    assert online["estimates"]["snips"]["estimate"] == pytest.approx(rewards.mean())
    total = online["totalSummary"]
    assert total["ipsEstimatorDenominator"] == 240
    assert total["ipsEstimatorNumerator"] / total["ipsEstimatorDenominator"] == pytest.approx(rewards.mean())
    assert done["observedMean"] == pytest.approx(rewards.mean())

    # Random and Baseline, computed here from the logged events directly.
    random_ips = float(np.mean((1 / 3) / mu * rewards))
    baseline_ips = float(np.mean(np.where(chosen == 0, 1 / mu, 0.0) * rewards))
    assert results["Random"]["estimates"]["ips"]["estimate"] == pytest.approx(random_ips)
    assert results["Baseline"]["estimates"]["ips"]["estimate"] == pytest.approx(baseline_ips)
    assert results["Baseline"]["totalSummary"]["nonZeroProbability"] == int(np.sum(chosen == 0))
    ips = results["Random"]["estimates"]["ips"]
    assert ips["low"] <= ips["estimate"] <= ips["high"]

    # The learned model prefers each type's action: it is estimated far above uniform (1/3).
    model = results["Current model"]["estimates"]
    assert model["snips"]["estimate"] > results["Random"]["estimates"]["snips"]["estimate"] + 0.2
    assert model["dr"]["estimate"] > 0.6
    for result in done["policyResults"]:
        assert result["summary"] and result["summary"][0]["aggregateTimeWindow"] == "P1D"
        assert sum(s["ipsEstimatorDenominator"] for s in result["summary"]) == 240


def test_evaluations_are_listed_newest_first_and_deleted(client: TestClient, loops: Personalizer) -> None:
    first = _create(client, name="first").json()
    second = _create(client, name="second").json()
    assert [e["name"] for e in client.get(f"{BASE}/evaluations").json()] == ["second", "first"]
    assert client.delete(f"{BASE}/evaluations/{first['id']}").status_code == 204
    missing = client.get(f"{BASE}/evaluations/{first['id']}")
    assert missing.status_code == 404 and missing.json()["error"]["code"] == "ResourceNotFound"
    assert client.delete(f"{BASE}/evaluations/{first['id']}").status_code == 404
    assert [e["id"] for e in client.get(f"{BASE}/evaluations").json()] == [second["id"]]
    # An empty window completes with no events and no estimates.
    assert evaluations.run_one(loops.engine) == second["id"]
    empty = client.get(f"{BASE}/evaluations/{second['id']}").json()
    assert empty["status"] == "completed" and empty["events"] == 0
    assert all(p["estimates"]["ips"] is None for p in empty["policyResults"])


def test_the_chore_computes_in_a_thread_of_its_own_and_returns_at_once(
    client: TestClient, loops: Personalizer, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The worker's other chores (default rewards) must not wait behind a long evaluation."""
    _simulate(client.post, 30)
    created = _create(client).json()
    real_run_one = evaluations.run_one
    started, release, unblocked = threading.Event(), threading.Event(), threading.Event()

    def slow_run_one(engine: Any) -> str | None:
        started.set()
        released = release.wait(DEADLINE)  # the test releases it once both sweeps have returned
        unblocked.set()
        assert released, "the evaluation was never released"
        return real_run_one(engine)

    monkeypatch.setattr(evaluations, "run_one", slow_run_one)
    assert evaluations.personalizer_evaluations_chore(loops.engine, Settings()) == 1
    assert started.wait(DEADLINE), "the evaluation thread did not start"
    # Still computing: the next sweep starts no second thread, and neither call waited for the
    # evaluation, which cannot end before `release` (a call that waited would meet it unblocked).
    assert evaluations.personalizer_evaluations_chore(loops.engine, Settings()) == 0
    assert not unblocked.is_set(), "a sweep waited for the evaluation"
    release.set()
    wait_until(
        lambda: client.get(f"{BASE}/evaluations/{created['id']}").json()["status"] == "completed",
        "the evaluation thread finishing the evaluation",
        interval=0.05,
    )
    wait_until(
        lambda: not any(t.name == "personalizer-evaluations" for t in threading.enumerate()),
        "the evaluation thread ending",
    )


class _DatabaseBusy(Exception):
    sqlite_errorcode = 5  # SQLITE_BUSY: what service.errors reads as the database being away or busy


@pytest.mark.parametrize(
    ("error", "traceback"), [(_DatabaseBusy("locked"), False), (RuntimeError("bug"), True)]
)
def test_the_evaluation_thread_logs_the_database_away_in_one_line_and_a_bug_with_its_traceback(
    loops: Personalizer,
    monkeypatch: pytest.MonkeyPatch,
    caplog: pytest.LogCaptureFixture,
    error: Exception,
    traceback: bool,
) -> None:
    def failing_run_one(engine: Any) -> str | None:
        raise error

    monkeypatch.setattr(evaluations, "run_one", failing_run_one)
    with caplog.at_level("WARNING", logger="service.personalizer"):
        assert evaluations.personalizer_evaluations_chore(loops.engine, Settings()) == 1
        wait_until(
            lambda: not any(t.name == "personalizer-evaluations" for t in threading.enumerate()),
            "the evaluation thread ending",
            interval=0.01,
        )
    [record] = [r for r in caplog.records if "computing failed" in r.getMessage()]
    assert str(error) in record.getMessage()
    assert bool(record.exc_info) is traceback
    # The thread released its lock: the next sweep starts one again.
    assert evaluations.personalizer_evaluations_chore(loops.engine, Settings()) == 1


@pytest.mark.parametrize(("chunk", "limit", "expected"), [(3, 100, 10), (3, 7, 7), (1000, 100, 10)])
def test_the_window_is_read_in_chunks_once_each_and_cut_at_the_limit(
    client: TestClient,
    loops: Personalizer,
    monkeypatch: pytest.MonkeyPatch,
    chunk: int,
    limit: int,
    expected: int,
) -> None:
    monkeypatch.setattr(evaluations, "CHUNK", chunk)
    monkeypatch.setattr(evaluations, "MAX_EVENTS", limit)
    _simulate(client.post, 10)
    created = _create(client).json()
    assert evaluations.run_one(loops.engine) == created["id"]
    done = client.get(f"{BASE}/evaluations/{created['id']}").json()
    assert (done["events"], done["truncated"]) == (expected, expected < 10)
    assert done["policyResults"][0]["totalSummary"]["ipsEstimatorDenominator"] == expected


def test_a_worker_that_died_leaves_its_evaluation_to_another_after_the_lease(
    client: TestClient, loops: Personalizer
) -> None:
    created = _create(client).json()
    with transaction(loops.sessions) as session:  # claimed a minute ago by a worker that then died
        session.execute(update(PersonalizerEvaluation).values(claimed_at=utcnow() - timedelta(minutes=1)))
    assert evaluations.run_one(loops.engine) is None  # its claim still holds
    later = utcnow() + evaluations.LEASE
    assert evaluations.run_one(loops.engine, now=later) == created["id"]
    assert client.get(f"{BASE}/evaluations/{created['id']}").json()["status"] == "completed"


@pytest.mark.parametrize(
    ("extra", "target", "words"),
    [
        (
            {"policies": [{"name": "n", "arguments": "--cb_explore_adf --nn 5"}]},
            "policies[0].arguments",
            "--nn",
        ),
        ({"policies": [{"name": "n", "arguments": "-q UA"}]}, "policies[0].arguments", "-q ::"),
        ({"policies": [{"name": "n", "arguments": "--power_t 0.5"}]}, "policies[0].arguments", "constant"),
        (
            {"policies": [{"name": "n", "arguments": "--epsilon 2"}]},
            "policies[0].arguments",
            "between 0 and 1",
        ),
        ({"policies": [{"name": "Random", "arguments": ""}]}, "policies", "unique"),
        ({"startTime": _iso(10), "endTime": _iso(-10)}, "startTime", "before endTime"),
        ({"name": ""}, "name", "1 to 256"),
    ],
)
def test_a_bad_evaluation_is_refused_with_400_and_nothing_is_created(
    client: TestClient, extra: dict[str, Any], target: str, words: str
) -> None:
    response = _create(client, **extra)
    assert response.status_code == 400
    error = response.json()["error"]
    assert error["code"] == "BadRequest" and error["target"] == target and words in error["message"]
    assert client.get(f"{BASE}/evaluations").json() == []


def test_an_evaluation_without_policies_or_times_is_a_400(client: TestClient) -> None:
    response = client.post(f"{BASE}/evaluations", json={"name": "x"})
    assert response.status_code == 400 and response.json()["error"]["code"] == "BadRequest"


@pytest.mark.slow
def test_the_server_s_own_workers_compute_an_evaluation(database_url: str) -> None:
    server = Server(database_url, env={"PGS_DEFAULT_REWARD_INTERVAL_SECONDS": "0.2"}).start()
    try:
        with httpx.Client(base_url=server.url, timeout=30) as http:
            _simulate(http.post, 30, prefix="w")
            body = {"name": "served", "startTime": _iso(-3600), "endTime": _iso(3600), "policies": []}
            created = http.post(f"{BASE}/evaluations", json=body)
            assert created.status_code == 201
            url = f"{BASE}/evaluations/{created.json()['id']}"
            evaluation = wait_until(
                lambda: (e := http.get(url).json())["status"] != "pending" and e,
                "the server's worker computing the evaluation",
                interval=0.2,
            )
            assert evaluation["status"] == "completed" and evaluation["events"] == 30
    finally:
        server.stop()
