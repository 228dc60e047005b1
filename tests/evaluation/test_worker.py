"""Evaluations worked by real `pgs worker` processes: the whole lifecycle, reproducibility, the
logging candidate against the observed mean, empty windows, failure, cancel, and a shutdown that
hands the evaluation back (and the next worker's result is the same)."""

from __future__ import annotations

import signal
import statistics
from collections.abc import Callable
from datetime import datetime, timedelta

import pytest
from fastapi.testclient import TestClient

from tests.conftest import WorkerProcess
from tests.evaluation.conftest import ended, uniform_log, wait_for, write_log

pytestmark = pytest.mark.slow  # real worker processes

CANDIDATES = [
    {"kind": "current"},
    {"kind": "current", "mode": "greedy"},
    {"kind": "uniform"},
    {"kind": "logging"},
]


def _decide_and_reward(client: TestClient, policy_id: str, n: int) -> list[float]:
    """`n` decisions through the API, each rewarded (+1 for the middle action, else -1)."""
    rewards = []
    for _ in range(n):
        d = client.post(f"/v1/policies/{policy_id}/decisions", json={"state": [1]}).json()
        reward = 1.0 if d["heads"][0]["index"] == 1 else -1.0
        assert client.post(f"/v1/decisions/{d['id']}/reward", json={"reward": reward}).status_code == 200
        rewards.append(reward)
    return rewards


def test_an_evaluation_runs_through_a_worker_and_the_logging_candidate_gives_the_observed_mean(
    client: TestClient, start_worker: Callable[..., WorkerProcess]
) -> None:
    policy = client.post("/v1/policies", json={"template": "hello_world", "min_probability": 0.05}).json()
    pid = policy["id"]
    rewards = _decide_and_reward(client, pid, 40)
    unrewarded = client.post(f"/v1/policies/{pid}/decisions", json={"state": [1]}).json()
    body = {"candidates": CANDIDATES, "seed": 3}
    ev = client.post(f"/v1/policies/{pid}/evaluations", json=body).json()
    start_worker()
    done = wait_for(client, ev["id"], ended)
    assert done["status"] == "succeeded", done
    assert done["attempts"] == 1 and done["error"] is None and done["finished_at"] is not None
    assert done["progress"]["done"] == done["progress"]["total"] > 0
    # only the rewarded decisions count; the unrewarded one is left out
    assert done["decisions"] == 40 and unrewarded["id"]
    assert done["observed_mean"] == pytest.approx(statistics.fmean(rewards), abs=1e-12)
    assert done["method"]["seed"] == 3
    assert [(c["kind"], c["mode"]) for c in done["candidates"]] == [
        (c["kind"], c.get("mode", "sample")) for c in CANDIDATES
    ]
    for c in done["candidates"]:
        assert set(c["estimates"]) == {"ips", "snips", "dr"}
        for est in c["estimates"].values():
            assert est["low"] <= est["estimate"] <= est["high"]
        assert c["effective_sample_size"] > 0 and c["max_weight"] > 0 and c["unsupported_share"] == 0
    logging = done["candidates"][3]
    for est in logging["estimates"].values():  # weight 1 on every logged action
        assert est["estimate"] == pytest.approx(done["observed_mean"], abs=1e-9)
    assert logging["effective_sample_size"] == pytest.approx(40) and logging["max_weight"] == pytest.approx(1)

    # The same window and seed, asked again later: the same figures (the window was fixed, and
    # the decisions made since are outside it).
    _decide_and_reward(client, pid, 5)
    again = client.post(
        f"/v1/policies/{pid}/evaluations",
        json={
            **body,
            "until": done["window"]["until"],
            "candidates": [{"kind": "logging"}, {"kind": "uniform"}],
        },
    ).json()
    second = wait_for(client, again["id"], ended)
    assert second["status"] == "succeeded" and second["decisions"] == 40
    assert second["candidates"][0]["estimates"] == logging["estimates"]
    assert second["candidates"][1]["estimates"] == done["candidates"][2]["estimates"]
    listed = client.get(f"/v1/policies/{pid}/evaluations").json()
    assert [e["id"] for e in listed["items"]] == [again["id"], ev["id"]]


def test_an_empty_window_and_a_policy_without_rewards_succeed_with_zero_decisions_and_a_warning(
    client: TestClient, start_worker: Callable[..., WorkerProcess]
) -> None:
    pid = client.post("/v1/policies", json={"template": "hello_world"}).json()["id"]
    client.post(f"/v1/policies/{pid}/decisions", json={"state": [1]})  # never rewarded
    no_rewards = client.post(f"/v1/policies/{pid}/evaluations", json={"candidates": CANDIDATES}).json()
    old = (datetime.now().astimezone() - timedelta(days=400)).isoformat()
    empty = client.post(
        f"/v1/policies/{pid}/evaluations",
        json={"candidates": [{"kind": "uniform"}], "until": old},
    ).json()
    start_worker()
    for ev in (no_rewards, empty):
        done = wait_for(client, ev["id"], ended)
        assert done["status"] == "succeeded", done
        assert done["decisions"] == 0 and done["observed_mean"] is None
        for c in done["candidates"]:
            assert c["estimates"] == {"ips": None, "snips": None, "dr": None}
            assert "no rewarded decisions in the window" in c["warnings"]


def test_a_log_the_engine_refuses_fails_the_evaluation_at_once_with_the_reason(
    client: TestClient, database_url: str, start_worker: Callable[..., WorkerProcess]
) -> None:
    pid = client.post("/v1/policies", json={"template": "hello_world"}).json()["id"]
    # A logged probability above 1 cannot come from the service: a damaged row.
    write_log(database_url, pid, [{"state": [1.0], "actions": [1], "probability": 2.0, "reward": 1.0}])
    ev = client.post(f"/v1/policies/{pid}/evaluations", json={"candidates": [{"kind": "uniform"}]}).json()
    start_worker()
    done = wait_for(client, ev["id"], ended)
    assert done["status"] == "failed" and done["attempts"] == 1  # not retried: it would fail again
    assert "probabilit" in done["error"], done["error"]
    assert done["decisions"] is None and done["candidates"][0]["estimates"] is None
    assert client.post(f"/v1/evaluations/{ev['id']}/cancel").status_code == 409


LOG = 25_000
"""Decisions of the log an evaluation is stopped in the middle of: three chunks of the reader (10,000
rows each) a pass, so a stop seen at the first chunk's checkpoint leaves most of the work undone."""
HELD_WORKER = """
import sys
from service.cli import main
from service.evaluation import task

real = task._Progress.__call__
held = []

def held_after_the_first_chunk(self, done, total):
    real(self, done, total)
    if not held and 0 < done < (total or self.total):
        held.append(done)
        self.write()  # the progress the test reads while the worker waits
        print("held", flush=True)
        sys.stdin.readline()  # until the test has asked for the stop
        self.write()  # the checkpoint: renewing the lease notes a cancel asked meanwhile

task._Progress.__call__ = held_after_the_first_chunk
main(["worker", "--no-migrate"])
"""
"""A real `pgs worker` whose evaluation waits at its first checkpoint after a chunk for a line on
stdin, so that a cancel or a SIGTERM lands mid-evaluation on any machine, not on a margin of work."""


def _big_log(database_url: str, client: TestClient, n: int) -> str:
    pid = client.post("/v1/policies", json={"template": "hello_world"}).json()["id"]
    write_log(database_url, pid, uniform_log(n, seed=5, reward_of=lambda a: 1.0 if a == 1 else 0.0))
    return str(pid)


def test_a_running_evaluation_is_cancelled_at_its_next_checkpoint(
    client: TestClient, database_url: str, start_worker: Callable[..., WorkerProcess]
) -> None:
    pid = _big_log(database_url, client, LOG)
    ev = client.post(
        f"/v1/policies/{pid}/evaluations", json={"candidates": [{"kind": "current"}, {"kind": "uniform"}]}
    ).json()
    worker = start_worker(command=["-c", HELD_WORKER], talks=True)
    assert worker.read_line() == "held"
    running = client.get(f"/v1/evaluations/{ev['id']}").json()
    assert running["status"] == "running" and running["progress"]["done"] > 0
    assert running["progress"]["total"] == 2 * LOG  # two passes over the window
    r = client.post(f"/v1/evaluations/{ev['id']}/cancel")
    assert r.status_code == 200 and r.json()["cancel_requested"]
    worker.send_line()  # its checkpoint goes on and reads the cancel
    done = wait_for(client, ev["id"], ended, timeout=60)
    assert done["status"] == "cancelled" and done["decisions"] is None
    assert done["progress"]["done"] == running["progress"]["done"] < done["progress"]["total"]


def test_a_worker_stopped_mid_evaluation_hands_it_back_and_the_next_one_gets_the_same_result(
    client: TestClient, database_url: str, start_worker: Callable[..., WorkerProcess]
) -> None:
    pid = _big_log(database_url, client, LOG)
    body = {"candidates": [{"kind": "current"}, {"kind": "uniform"}], "seed": 11}
    ev = client.post(f"/v1/policies/{pid}/evaluations", json=body).json()
    first = start_worker(command=["-c", HELD_WORKER], talks=True)
    assert first.read_line() == "held"
    first.signal(signal.SIGTERM)  # its handler runs before the held checkpoint goes on
    first.send_line()
    assert first.wait(60) == 0
    handed_back = client.get(f"/v1/evaluations/{ev['id']}").json()
    assert handed_back["status"] == "queued" and handed_back["attempts"] == 0  # no attempt spent
    start_worker()
    done = wait_for(client, ev["id"], ended, timeout=300)
    assert done["status"] == "succeeded" and done["attempts"] == 1, done
    # An uninterrupted evaluation of the same request (same window, same seed) agrees exactly.
    same = client.post(
        f"/v1/policies/{pid}/evaluations", json={**body, "until": done["window"]["until"]}
    ).json()
    twin = wait_for(client, same["id"], ended, timeout=300)
    assert [c["estimates"] for c in twin["candidates"]] == [c["estimates"] for c in done["candidates"]]
    assert twin["decisions"] == done["decisions"] == LOG
