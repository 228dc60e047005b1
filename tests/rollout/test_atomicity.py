"""A promotion or a rollback commits whole or not at all: a fault before COMMIT, or the process
killed (SIGKILL) between the promotion's writes and its commit, leaves the old champion and its
challenger as they were, and one champion, never two or none."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import event
from sqlalchemy.orm import Session

from service.auth.identity import ANONYMOUS
from service.db import make_engine, make_sessionmaker, transaction
from service.rollout.schemas import PromoteIn
from service.rollout.service import promote_challenger, rollback_policy
from tests.policies.conftest import snapshot
from tests.rollout.helpers import make_policy, play, sweep


class Crash(Exception):
    """The fault injected just before COMMIT."""


def _crashing(database_url: str, work: Any) -> None:
    engine = make_engine(database_url)
    try:
        with pytest.raises(Crash), transaction(make_sessionmaker(engine)) as session:

            @event.listens_for(session, "before_commit")
            def crash(_: Session) -> None:
                raise Crash

            work(session)
    finally:
        engine.dispose()


def _with_challenger(client: TestClient, database_url: str) -> tuple[str, str]:
    policy = make_policy(client)
    made = client.post(f"/v1/policies/{policy}/challengers", json={"start": "zeros"}).json()
    play(client, policy, 60)
    sweep(database_url)
    return policy, str(made["id"])


def _one_champion(client: TestClient, policy: str, challenger: str) -> None:
    """The promotion, done for real afterwards, finds the challenger still active and makes it the
    one champion: the policy's theta is the challenger's, and it is listed no more."""
    learned = client.get(f"/v1/policies/{policy}/challengers/{challenger}/theta").json()["theta"]
    r = client.post(f"/v1/policies/{policy}/challengers/{challenger}/promote", json={"force": True})
    assert r.status_code == 200, r.text
    assert client.get(f"/v1/policies/{policy}/theta").json()["theta"] == learned
    assert client.get(f"/v1/policies/{policy}/challengers").json()["items"] == []
    assert len(client.get(f"/v1/policies/{policy}/history").json()["items"]) == 1


def test_a_fault_before_commit_leaves_the_champion(client: TestClient, database_url: str) -> None:
    policy, challenger = _with_challenger(client, database_url)
    before = snapshot(database_url)
    _crashing(
        database_url,
        lambda s: promote_challenger(
            s, policy, challenger, PromoteIn(force=True), caller=ANONYMOUS, clip=10.0
        ),
    )
    assert snapshot(database_url) == before
    _one_champion(client, policy, challenger)
    before = snapshot(database_url)
    _crashing(database_url, lambda s: rollback_policy(s, policy, caller=ANONYMOUS))
    assert snapshot(database_url) == before


KILLED_PROMOTION = """
import sys
import service.models  # every table, as a process of the service has them
from service.auth.identity import ANONYMOUS
from service.db import make_engine, make_sessionmaker, transaction
from service.rollout.schemas import PromoteIn
from service.rollout.service import promote_challenger

url, policy, challenger = sys.argv[1:4]
with transaction(make_sessionmaker(make_engine(url))) as session:
    promote_challenger(session, policy, challenger, PromoteIn(force=True), caller=ANONYMOUS, clip=10.0)
    session.flush()  # every write of the promotion is in the database's transaction now
    print("flushed", flush=True)
    sys.stdin.read()  # until killed: the commit never comes
"""


@pytest.mark.slow  # a child process killed mid-promotion: about 2 s
def test_a_sigkill_before_commit_leaves_one_champion(client: TestClient, database_url: str) -> None:
    policy, challenger = _with_challenger(client, database_url)
    before = snapshot(database_url)
    child = subprocess.Popen(
        [sys.executable, "-c", KILLED_PROMOTION, database_url, policy, challenger],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, env={**os.environ, "PGS_LOG_LEVEL": "warning"},
    )  # fmt: skip
    try:
        assert child.stdout is not None
        assert child.stdout.readline().strip() == b"flushed"
        child.send_signal(signal.SIGKILL)
        assert child.wait(30) == -signal.SIGKILL
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
    assert snapshot(database_url) == before
    _one_champion(client, policy, challenger)
