"""/metrics changes as requests, decisions, rewards and jobs happen, and shows workers' heartbeats."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator

import pytest
from fastapi.testclient import TestClient
from prometheus_client.parser import text_string_to_metric_families

from service.app import create_app
from service.config import Settings
from tests.conftest import FAST_QUEUE_ENV, WorkerProcess
from tests.jobs.helpers import wait_for
from tests.waiting import wait_until

Sample = tuple[str, tuple[tuple[str, str], ...]]


def scrape(client: TestClient) -> dict[Sample, float]:
    r = client.get("/metrics")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/plain")
    return {
        (s.name, tuple(sorted(s.labels.items()))): s.value
        for family in text_string_to_metric_families(r.text)
        for s in family.samples
    }


def value(samples: dict[Sample, float], name: str, **labels: str) -> float:
    return samples.get((name, tuple(sorted(labels.items()))), 0.0)


@pytest.fixture
def client(database_url: str) -> Iterator[TestClient]:
    # The API reads a worker as alive for one lease: the workers below use FAST_QUEUE_ENV's.
    fast = {k.removeprefix("PGS_").lower(): v for k, v in FAST_QUEUE_ENV.items()}
    settings = Settings(database_url=database_url, **fast)
    with TestClient(create_app(settings)) as c:
        yield c


def test_requests_decisions_rewards_and_updates_are_counted(client: TestClient) -> None:
    before = scrape(client)
    policy = client.post("/v1/policies", json={"template": "hello_world"}).json()["id"]
    ids = [
        client.post(f"/v1/policies/{policy}/decisions", json={"state": [1]}).json()["id"] for _ in range(3)
    ]
    client.post(f"/v1/policies/{policy}/decisions", json={"state": [1], "record": False})
    client.post(f"/v1/policies/{policy}/decisions", json={"state": [1, 2]})  # 422: not counted as a decision
    client.post(f"/v1/decisions/{ids[0]}/reward", json={"reward": 1})
    batch = {"rewards": [{"decision_id": ids[1], "reward": 1}, {"decision_id": ids[2], "reward": -1}]}
    client.post(f"/v1/policies/{policy}/rewards", json=batch)
    client.post(f"/v1/decisions/{ids[0]}/reward", json={"reward": 1})  # 409: not applied
    after = scrape(client)

    def delta(name: str, **labels: str) -> float:
        return value(after, name, **labels) - value(before, name, **labels)

    route = "/v1/policies/{policy_id}/decisions"
    assert delta("pgs_http_requests_total", method="POST", route=route, status="201") == 4
    assert delta("pgs_http_requests_total", method="POST", route=route, status="422") == 1
    assert delta("pgs_http_request_duration_seconds_count", method="POST", route=route) == 5
    assert delta("pgs_http_request_duration_seconds_bucket", method="POST", route=route, le="+Inf") == 5
    assert delta("pgs_http_request_duration_seconds_sum", method="POST", route=route) > 0
    reward_route = "/v1/decisions/{decision_id}/reward"
    assert delta("pgs_http_requests_total", method="POST", route=reward_route, status="409") == 1
    assert delta("pgs_decisions_total", recorded="true") == 3
    assert delta("pgs_decisions_total", recorded="false") == 1
    assert delta("pgs_rewards_total") == 3
    assert delta("pgs_policy_updates_total") == 2


def test_made_up_methods_share_one_label(client: TestClient) -> None:
    """Anyone can send any method token; the label set must stay bounded."""
    before = scrape(client)
    for method in ("FOO", "BAR1", "M12345"):
        assert client.request(method, "/healthz").status_code == 405
    after = scrape(client)
    labels = {dict(labels).get("method") for (name, labels) in after if name == "pgs_http_requests_total"}
    assert not labels & {"FOO", "BAR1", "M12345"}
    key = ("pgs_http_requests_total", (("method", "other"), ("route", "/healthz"), ("status", "405")))
    assert after.get(key, 0.0) - before.get(key, 0.0) == 3


@pytest.mark.slow
def test_jobs_queue_durations_and_worker_heartbeats_come_from_the_database(
    client: TestClient, start_worker: Callable[..., WorkerProcess]
) -> None:
    empty = scrape(client)
    assert value(empty, "pgs_queue_depth") == 0 and value(empty, "pgs_queue_oldest_age_seconds") == 0
    assert value(empty, "pgs_workers_alive") == 0
    jobs = [
        client.post("/v1/jobs", json={"environment": "hello_world", "epochs": 20}).json() for _ in range(2)
    ]
    queued = scrape(client)
    assert value(queued, "pgs_jobs", status="queued") == 2 and value(queued, "pgs_queue_depth") == 2
    # The oldest job's age grows from 0 as the clock ticks.
    wait_until(
        lambda: value(scrape(client), "pgs_queue_oldest_age_seconds") > 0,
        "the queued jobs' age growing",
        interval=0.01,
    )

    worker = start_worker()
    for job in jobs:
        wait_for(client, job["id"], lambda j: j["status"] == "succeeded")
    done = wait_until(
        lambda: value(m := scrape(client), "pgs_workers_alive") >= 1 and m,
        "the worker counted alive",
        interval=0.1,
    )
    assert value(done, "pgs_workers_alive") == 1
    beats = [
        v for (name, _labels), v in done.items() if name == "pgs_worker_last_heartbeat_timestamp_seconds"
    ]
    assert len(beats) == 1 and abs(beats[0] - time.time()) < 10
    assert value(done, "pgs_jobs", status="succeeded") == 2 and value(done, "pgs_queue_depth") == 0
    assert value(done, "pgs_job_duration_seconds_count") == 2
    assert value(done, "pgs_job_duration_seconds_bucket", le="+Inf") == 2
    assert value(done, "pgs_job_duration_seconds_sum") > 0

    worker.stop()  # a clean stop removes the worker's row
    gone = scrape(client)
    assert value(gone, "pgs_workers_alive") == 0
    assert not [k for k in gone if k[0] == "pgs_worker_last_heartbeat_timestamp_seconds"]
