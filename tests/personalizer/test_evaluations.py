"""`POST/GET evaluations`, `GET/DELETE evaluations/{id}`: offline evaluation of a loop's events."""

from __future__ import annotations

from datetime import timedelta
from typing import Any

import httpx
import numpy as np
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import select, update

from service.db import utcnow
from service.personalizer import evaluations
from service.personalizer.models import PersonalizerEvent
from service.personalizer.service import Personalizer
from service.queue.claim import claim
from service.queue.models import Job, JobExecution
from service.queue.worker import Execution
from tests.conftest import Server
from tests.personalizer.conftest import BASE, run_one
from tests.waiting import wait_until

_REAL_EVALUATE = evaluations.evaluate_events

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


@pytest.mark.slow  # 240 ranks and rewards, then an evaluation: about 5 s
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

    assert run_one(loops) == pending["id"]
    assert run_one(loops) is None  # nothing else pending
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
    assert run_one(loops) == second["id"]
    empty = client.get(f"{BASE}/evaluations/{second['id']}").json()
    assert empty["status"] == "completed" and empty["events"] == 0
    assert all(p["estimates"]["ips"] is None for p in empty["policyResults"])


def _job(loops: Personalizer, job_id: str) -> tuple[Job, list[JobExecution]]:
    with loops.sessions() as session:
        job = session.get(Job, job_id)
        assert job is not None
        runs = session.scalars(
            select(JobExecution).where(JobExecution.job_id == job_id).order_by(JobExecution.started_at)
        )
        return job, list(runs)


def _pausing_after(events_seen: int, act: Any, monkeypatch: pytest.MonkeyPatch) -> None:
    """The evaluation calls `act()` once it has consumed `events_seen` events, then goes on."""
    real = evaluations.evaluate_events

    def evaluate(events: Any, *args: Any, **kwargs: Any) -> Any:
        def acting() -> Any:
            for i, event in enumerate(events):
                if i == events_seen:
                    act()
                yield event

        return real(acting(), *args, **kwargs)

    monkeypatch.setattr(evaluations, "evaluate_events", evaluate)


def test_an_evaluation_is_a_queue_job_and_deleting_it_while_it_runs_cancels_it_at_the_next_chunk(
    client: TestClient, loops: Personalizer, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(evaluations, "CHUNK", 3)
    _simulate(client.post, 10)
    created = _create(client).json()
    url = f"{BASE}/evaluations/{created['id']}"
    _pausing_after(1, lambda: client.delete(url), monkeypatch)
    # The lease is renewed (and so a cancel request seen) between two chunks once the interval has
    # passed: at 1 ns, between every two, however fast the machine (at 0.01 s a quick run could end
    # its last chunks inside one interval and never see the cancel).
    assert run_one(loops, checkpoint_interval=1e-9) == created["id"]
    assert client.get(url).status_code == 404
    job, runs = _job(loops, created["id"])
    assert job.task == "personalizer_evaluation" and job.status == "cancelled" and job.result is None
    assert [r.outcome for r in runs] == ["cancelled"]
    assert run_one(loops) is None  # nothing left to work


def test_deleting_a_queued_evaluation_cancels_its_job_at_once(
    client: TestClient, loops: Personalizer
) -> None:
    created = _create(client).json()
    assert client.delete(f"{BASE}/evaluations/{created['id']}").status_code == 204
    job, runs = _job(loops, created["id"])
    assert job.status == "cancelled" and job.cancel_requested and runs == []
    assert run_one(loops) is None


def test_a_worker_stopped_mid_evaluation_hands_it_back_and_the_next_one_computes_it_from_the_start(
    client: TestClient, loops: Personalizer, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(evaluations, "CHUNK", 3)
    _simulate(client.post, 10)
    created = _create(client).json()
    stopping: list[Any] = []
    real_init = Execution.__init__

    def remember(self: Execution, *args: Any, **kwargs: Any) -> None:
        real_init(self, *args, **kwargs)
        stopping.append(self.worker)

    monkeypatch.setattr(Execution, "__init__", remember)
    _pausing_after(4, lambda: setattr(stopping[-1], "stopping", True), monkeypatch)  # as at SIGTERM
    assert run_one(loops) == created["id"]
    job, runs = _job(loops, created["id"])
    assert job.status == "queued" and job.attempts == 0 and [r.outcome for r in runs] == ["released"]
    assert client.get(f"{BASE}/evaluations/{created['id']}").json()["status"] == "pending"

    monkeypatch.setattr(evaluations, "evaluate_events", _REAL_EVALUATE)
    assert run_one(loops) == created["id"]
    done = client.get(f"{BASE}/evaluations/{created['id']}").json()
    assert done["status"] == "completed" and done["events"] == 10
    job, runs = _job(loops, created["id"])
    assert job.attempts == 1 and [r.outcome for r in runs] == ["released", "succeeded"]


def test_an_evaluation_that_raises_fails_at_once_with_the_reason(
    client: TestClient, loops: Personalizer, monkeypatch: pytest.MonkeyPatch
) -> None:
    _simulate(client.post, 5)
    created = _create(client).json()

    def bug(*args: Any, **kwargs: Any) -> Any:
        raise RuntimeError("a candidate diverged")

    monkeypatch.setattr(evaluations, "evaluate_events", bug)
    assert run_one(loops) == created["id"]
    failed = client.get(f"{BASE}/evaluations/{created['id']}").json()
    assert failed["status"] == "failed" and failed["error"] == "The evaluation failed: a candidate diverged"
    job, _ = _job(loops, created["id"])
    assert job.attempts == 1 and job.status == "failed"
    assert run_one(loops) is None  # not retried


@pytest.mark.parametrize("chunk", [3, 7, 1000])
def test_the_window_is_read_in_chunks_once_each_and_whole(
    client: TestClient, loops: Personalizer, monkeypatch: pytest.MonkeyPatch, chunk: int
) -> None:
    """Until 2026-12-24 an evaluation stopped at 100,000 events (`truncated: true`); it streams the
    whole window now, and `truncated` stays in the answer, always false."""
    monkeypatch.setattr(evaluations, "CHUNK", chunk)
    _simulate(client.post, 10)
    created = _create(client).json()
    assert run_one(loops) == created["id"]
    done = client.get(f"{BASE}/evaluations/{created['id']}").json()
    assert (done["events"], done["truncated"]) == (10, False)
    assert done["policyResults"][0]["totalSummary"]["ipsEstimatorDenominator"] == 10


def test_events_ranked_at_the_same_instant_are_read_once_each_across_chunks(
    client: TestClient, loops: Personalizer, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The keyset's ties: a chunk that ends inside a run of equal times goes on by event id."""
    monkeypatch.setattr(evaluations, "CHUNK", 3)
    _simulate(client.post, 10)
    with loops.engine.begin() as conn:
        conn.execute(update(PersonalizerEvent).values(created_at=utcnow() - timedelta(minutes=1)))
    created = _create(client).json()
    assert run_one(loops) == created["id"]
    done = client.get(f"{BASE}/evaluations/{created['id']}").json()
    assert done["events"] == 10
    assert done["policyResults"][0]["totalSummary"]["ipsEstimatorDenominator"] == 10


def test_a_worker_that_died_leaves_its_evaluation_to_another_after_the_lease(
    client: TestClient, loops: Personalizer
) -> None:
    _simulate(client.post, 10)
    created = _create(client).json()
    with loops.engine.begin() as conn:  # claimed by a worker that then died
        dead = claim(conn, worker="dead-worker", lease_seconds=60)
    assert dead is not None and dead.lease.job_id == created["id"]
    assert run_one(loops) is None  # its lease still holds
    with loops.engine.begin() as conn:
        conn.execute(
            update(Job).where(Job.id == created["id"]).values(lease_expires_at=utcnow() - timedelta(1))
        )
    assert run_one(loops) == created["id"]
    done = client.get(f"{BASE}/evaluations/{created['id']}").json()
    assert done["status"] == "completed" and done["events"] == 10
    job, runs = _job(loops, created["id"])
    assert job.attempts == 2
    assert [(r.worker, r.outcome) for r in runs] == [("dead-worker", None), (runs[1].worker, "succeeded")]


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
