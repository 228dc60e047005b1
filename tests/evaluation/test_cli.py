"""`pgs evaluate` against a real `pgs serve` (with its worker): the progress bar, the table, the
API key, and the refusals, each with its exit status."""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Iterator

import httpx
import pytest

from service.auth.keys import create_key
from service.db import make_engine, make_sessionmaker, transaction
from tests.conftest import FAST_QUEUE_ENV, Server

pytestmark = pytest.mark.slow


@pytest.fixture
def secured_server(database_url: str) -> Iterator[tuple[Server, str]]:
    engine = make_engine(database_url)
    with transaction(make_sessionmaker(engine)) as session:
        token = create_key(session, "cli").token
    engine.dispose()
    server = Server(database_url, env={**FAST_QUEUE_ENV, "PGS_AUTH": "required"}).start()
    try:
        yield server, token
    finally:
        server.stop()


def pgs(*args: str) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if k != "PGS_API_KEY"}
    return subprocess.run(
        [sys.executable, "-m", "service.cli", *args], capture_output=True, text=True, timeout=600, env=env
    )


def test_pgs_evaluate_follows_the_evaluation_and_prints_the_table(secured_server: tuple[Server, str]) -> None:
    server, token = secured_server
    auth = {"Authorization": f"Bearer {token}"}
    with httpx.Client(base_url=server.url, headers=auth, timeout=30) as http:
        pid = http.post("/v1/policies", json={"template": "hello_world"}).json()["id"]
        rewards = []
        for _ in range(30):
            d = http.post(f"/v1/policies/{pid}/decisions", json={"state": [1]}).json()
            reward = 1.0 if d["heads"][0]["index"] == 1 else 0.0
            http.post(f"/v1/decisions/{d['id']}/reward", json={"reward": reward})
            rewards.append(reward)
    args = ["evaluate", pid, "--url", server.url, "--api-key", token, "--seed", "4"]
    run = pgs(*args, "--candidate", "current", "--candidate", "greedy", "--candidate", "uniform",
              "--candidate", "logging")  # fmt: skip
    assert run.returncode == 0, run.stderr
    assert "decisions read succeeded" in run.stderr and "[####" in run.stderr
    lines = run.stdout.splitlines()
    mean = sum(rewards) / len(rewards)
    assert f"30 rewarded decisions, observed mean reward {mean:.4f}" in lines[0]
    assert lines[1].split()[:4] == ["candidate", "IPS", "[95%", "interval]"]
    names = [line.split("  ")[0].strip() for line in lines[3:7]]
    assert names == ["current (sample)", "current (greedy)", "uniform", "logging"]
    logging = lines[6].split()
    assert logging[1] == f"{mean:.4f}" and logging[-1] == "0.0%"  # IPS of the logging policy: the mean
    listed = httpx.get(f"{server.url}/v1/policies/{pid}/evaluations", headers=auth).json()
    assert listed["total"] == 1 and listed["items"][0]["seed"] == 4

    # Refusals: exit status 2 with the service's reason, and nothing queued.
    bad = pgs("evaluate", pid, "--url", server.url, "--api-key", token, "--candidate", "best")
    assert bad.returncode == 2 and "unknown candidate 'best'" in bad.stderr
    unknown = pgs("evaluate", "nope", "--url", server.url, "--api-key", token)
    assert unknown.returncode == 2 and "There is no policy nope" in unknown.stderr
    other = pgs("evaluate", pid, "--url", server.url, "--api-key", token, "--candidate", "policy:nope")
    assert other.returncode == 2 and "404" in other.stderr
    no_key = pgs("evaluate", pid, "--url", server.url)
    assert no_key.returncode == 2 and "401" in no_key.stderr
    late = pgs("evaluate", pid, "--url", server.url, "--api-key", token, "--since", "2030-01-02",
               "--until", "2030-01-01")  # fmt: skip
    assert late.returncode == 2 and "is after until" in late.stderr
    listed = httpx.get(f"{server.url}/v1/policies/{pid}/evaluations", headers=auth).json()
    assert listed["total"] == 1
