"""Reward windows: the default reward is applied by the workers exactly once, durably, not before
activation, and never together with a client's reward.

Windows are closed by moving a decision's `activated_at` into the past in the database, so no test
waits for a clock; the worker processes' sweeps are waited for as rows that change."""

from __future__ import annotations

import signal
import threading
from collections import Counter
from collections.abc import Callable
from datetime import timedelta
from typing import Any

import httpx
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import create_engine, text

from service.chores.runner import once
from service.db import make_engine, utcnow
from service.policies.defaults import apply_due_defaults
from tests.conftest import Server, WorkerProcess
from tests.policies.conftest import set_decision_times
from tests.waiting import wait_until

WINDOW = {"reward_wait_seconds": 60, "default_reward": -1.0}


def make(client: Any, **options: Any) -> str:
    r = client.post("/v1/policies", json={"template": "hello_world", **WINDOW, **options})
    assert r.status_code == 201, r.text
    policy: str = r.json()["id"]
    return policy


def decide(client: Any, policy: str, **body: Any) -> str:
    r = client.post(f"/v1/policies/{policy}/decisions", json={"state": [1.0], **body})
    assert r.status_code == 201, r.text
    decision: str = r.json()["id"]
    return decision


def close_windows(database_url: str, seconds: float = 3600) -> None:
    """Every activated decision was activated `seconds` ago: its window has closed."""
    past = utcnow() - timedelta(seconds=seconds)
    set_decision_times(database_url, "activated_at", past, where="activated_at IS NOT NULL")


def spread_activations(database_url: str, ids: list[str]) -> None:
    """Activation times one millisecond apart in the order of `ids` (all long past): the sweeps,
    which take the oldest first, go through them in that order."""
    start = utcnow() - timedelta(hours=2)
    times = {d: start + timedelta(milliseconds=i) for i, d in enumerate(ids)}
    set_decision_times(database_url, "activated_at", times)


def rewards(database_url: str, policy: str) -> dict[str, tuple[float | None, str | None]]:
    engine = create_engine(database_url)
    with engine.connect() as conn:
        rows = conn.execute(
            text("SELECT id, reward, reward_source FROM decisions WHERE policy_id = :p"), {"p": policy}
        ).all()
    engine.dispose()
    return {r[0]: (r[1], r[2]) for r in rows}


def test_a_closed_window_gets_the_default_once_and_a_late_client_reward_409(
    client: TestClient, database_url: str
) -> None:
    policy = make(client)
    assert client.get(f"/v1/policies/{policy}").json()["default_reward"] == -1.0
    active = [decide(client, policy) for _ in range(3)]
    engine = make_engine(database_url)
    assert once(engine, apply_due_defaults, 100) == 0  # the windows are open
    close_windows(database_url)
    assert once(engine, apply_due_defaults, 100) == 3
    assert once(engine, apply_due_defaults, 100) == 0  # once
    engine.dispose()
    assert rewards(database_url, policy) == {d: (-1.0, "default") for d in active}
    assert client.get(f"/v1/policies/{policy}").json()["version"] == 3  # each one its own update
    late = client.post(f"/v1/decisions/{active[0]}/reward", json={"reward": 1.0})
    assert late.status_code == 409 and late.headers["content-type"] == "application/problem+json"
    assert "window" in late.json()["detail"] and "default reward -1.0 was applied" in late.json()["detail"]
    assert client.get(f"/v1/policies/{policy}").json()["version"] == 3


def test_a_deferred_decision_gets_no_default_until_activated(client: TestClient, database_url: str) -> None:
    policy = make(client)
    deferred = decide(client, policy, activate=False)
    engine = make_engine(database_url)
    close_windows(database_url)
    assert once(engine, apply_due_defaults, 100) == 0
    first = client.post(f"/v1/decisions/{deferred}/activate")
    assert first.status_code == 200 and first.json()["decision_id"] == deferred
    again = client.post(f"/v1/decisions/{deferred}/activate")
    assert again.json()["activated_at"] == first.json()["activated_at"]  # the window starts once
    assert once(engine, apply_due_defaults, 100) == 0  # its window starts now: still open
    close_windows(database_url)
    assert once(engine, apply_due_defaults, 100) == 1
    engine.dispose()
    assert rewards(database_url, policy)[deferred] == (-1.0, "default")
    assert client.post("/v1/decisions/nope/activate").status_code == 404


def test_policies_without_a_default_or_a_wait_keep_their_decisions_open(
    client: TestClient, database_url: str
) -> None:
    no_default = make(client, default_reward=None)
    forever = make(client, reward_wait_seconds=None)
    ids = [decide(client, p) for p in (no_default, forever)]
    close_windows(database_url)
    engine = make_engine(database_url)
    assert once(engine, apply_due_defaults, 100) == 0
    engine.dispose()
    assert all(
        rewards(database_url, p)[d] == (None, None) for p, d in zip((no_default, forever), ids, strict=True)
    )


@pytest.mark.parametrize(
    "body", [{"reward_wait_seconds": 0}, {"reward_wait_seconds": -5}, {"default_reward": 1e9}]
)
def test_bad_window_settings_get_422(client: TestClient, body: dict[str, Any]) -> None:
    r = client.post("/v1/policies", json={"template": "hello_world", **body})
    assert r.status_code == 422 and r.headers["content-type"] == "application/problem+json"


FAST_SWEEP = {"PGS_DEFAULT_REWARD_INTERVAL_SECONDS": "0.05", "PGS_DEFAULT_REWARD_BATCH": "7"}


@pytest.mark.slow
def test_three_workers_racing_apply_each_default_exactly_once(
    client: TestClient, database_url: str, start_worker: Callable[..., WorkerProcess]
) -> None:
    policy = make(client)
    ids = [decide(client, policy) for _ in range(60)]
    close_windows(database_url)
    for _ in range(3):
        start_worker(env=FAST_SWEEP)
    wait_until(
        lambda: all(r == (-1.0, "default") for r in rewards(database_url, policy).values()), "60 defaults"
    )
    assert client.get(f"/v1/policies/{policy}").json()["version"] == len(ids)


@pytest.mark.slow
def test_a_worker_killed_mid_sweep_loses_nothing_and_applies_nothing_twice(
    client: TestClient, database_url: str, start_worker: Callable[..., WorkerProcess]
) -> None:
    policy = make(client)
    ids = [decide(client, policy) for _ in range(200)]
    close_windows(database_url)
    victim = start_worker(env=FAST_SWEEP)
    wait_until(
        lambda: any(r[1] == "default" for r in rewards(database_url, policy).values()), "a first default"
    )
    victim.signal(signal.SIGKILL)
    victim.wait(10)
    start_worker(env=FAST_SWEEP)
    wait_until(lambda: all(r[1] == "default" for r in rewards(database_url, policy).values()), "200 defaults")
    assert client.get(f"/v1/policies/{policy}").json()["version"] == len(ids)


@pytest.mark.slow
def test_a_client_reward_racing_the_default_exactly_one_applies(
    database_url: str, start_worker: Callable[..., WorkerProcess]
) -> None:
    """Clients reward decisions whose windows have just closed while workers sweep them (the
    clients from the newest, the sweeps from the oldest, so that they meet): each decision gets one
    reward, and a client got 200 exactly for those whose reward is the client's."""
    server = Server(database_url, args=["--workers", "0"]).start()  # only the racing workers sweep
    try:
        with httpx.Client(base_url=server.url, timeout=30) as http:
            policy = make(http)
            ids = [decide(http, policy) for _ in range(300)]
            close_windows(database_url)
            spread_activations(database_url, ids)
            answers: dict[str, int] = {}

            def reward(chunk: list[str]) -> None:
                with httpx.Client(base_url=server.url, timeout=30) as own:
                    for d in chunk:
                        answers[d] = own.post(f"/v1/decisions/{d}/reward", json={"reward": 1.0}).status_code

            newest_first = ids[::-1]
            threads = [threading.Thread(target=reward, args=(newest_first[i::4],)) for i in range(4)]
            for _ in range(2):
                start_worker(env=FAST_SWEEP)
            wait_until(lambda: any(r[1] for r in rewards(database_url, policy).values()), "a first default")
            for t in threads:  # the workers are sweeping: the clients race them
                t.start()
            for t in threads:
                t.join(60)
            wait_until(
                lambda: all(r[1] is not None for r in rewards(database_url, policy).values()), "all rewarded"
            )
            final = rewards(database_url, policy)
            assert set(answers.values()) <= {200, 409}
            print("race:", sorted(Counter(answers.values()).items()))  # shown with -s
            assert {d for d, s in answers.items() if s == 200} == {
                d for d, r in final.items() if r[1] == "client"
            }
            assert all(final[d] == (-1.0, "default") for d, s in answers.items() if s == 409)
            assert http.get(f"/v1/policies/{policy}").json()["version"] == len(ids)
    finally:
        server.stop()


def test_metrics_count_rewards_by_source_and_the_delay_of_client_rewards(
    client: TestClient, database_url: str
) -> None:
    policy = make(client)
    mine = decide(client, policy)
    client.post(f"/v1/decisions/{mine}/reward", json={"reward": 1.0}).raise_for_status()
    for _ in range(3):
        decide(client, policy)
    close_windows(database_url)
    engine = make_engine(database_url)
    assert once(engine, apply_due_defaults, 100) == 3
    engine.dispose()
    text_ = client.get("/metrics").text
    assert 'pgs_rewards_by_source_total{source="client"} 1.0' in text_
    assert 'pgs_rewards_by_source_total{source="default"} 3.0' in text_
    assert "pgs_default_reward_share 0.75" in text_
    delays = [line for line in text_.splitlines() if line.startswith("pgs_reward_delay_seconds_count")]
    assert delays and float(delays[0].split()[-1]) >= 1  # the client's reward was observed
