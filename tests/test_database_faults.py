"""A full SQLite database and a locked one: each write route answers what a client can act on
(507, or 503 with Retry-After), changes nothing, and writes work again afterwards without a restart.

Both write paths are covered: the writer's (decisions, rewards: the driver's own errors) and the
ORM routes' (policies, theta, jobs: SQLAlchemy's). A full disk is simulated with SQLite's
`max_page_count`, which is a setting of each connection: a pool `checkout` listener on the app's
engine gives it to every connection the service takes (the writer's after each failure, a
session's on each request), so "making room" is raising it, as freeing disk space would be.
"""

from __future__ import annotations

import sqlite3
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import ExitStack, contextmanager
from pathlib import Path
from typing import Any

import httpx
import psycopg.errors
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import event
from sqlalchemy.exc import IntegrityError, OperationalError

from service.app import create_app
from service.config import Settings
from service.errors import InsufficientStorage, Unavailable, database_refusal
from service.writes.transactions import WriterConnection
from tests.conftest import integrity, sqlite_file
from tests.policies.conftest import snapshot

UNLIMITED_PAGES = 1_073_741_823  # SQLite's largest max_page_count
DEFAULT_BUSY_TIMEOUT_S = Settings.model_fields["sqlite_busy_timeout_ms"].default / 1000  # 30 s


def sqlite_path(database_url: str) -> Path:
    return sqlite_file(
        database_url, "SQLite's own faults: a full database file, a write lock held by another process"
    )


@contextmanager
def capped_client(database_url: str) -> Iterator[tuple[TestClient, dict[str, int]]]:
    """A client of the app, and `cap["pages"]`: the most pages the database may have from the next
    connection checkout on (a value below the file's size caps it at its size: full)."""
    app = create_app(Settings(database_url=database_url))
    cap = {"pages": UNLIMITED_PAGES}

    @event.listens_for(app.state.engine, "checkout")
    def _cap(dbapi_connection: Any, _record: Any, _proxy: Any) -> None:
        dbapi_connection.execute(f"PRAGMA max_page_count = {cap['pages']}")

    with TestClient(app, raise_server_exceptions=False) as client:
        yield client, cap


def until_refused(
    send: Callable[[int], httpx.Response], ok: int, limit: int = 3000
) -> tuple[int, httpx.Response]:
    """Send until an answer is not `ok`: how many succeeded, and the answer that was not."""
    for i in range(limit):
        response = send(i)
        if response.status_code != ok:
            return i, response
    raise AssertionError(f"{limit} writes succeeded on a database that should be full")


def assert_full(response: httpx.Response) -> None:
    assert response.status_code == 507, response.text
    assert response.headers["content-type"] == "application/problem+json"
    body = response.json()
    assert body["type"] == "/problems/insufficient-storage"
    assert "database is full" in body["detail"] and "nothing was changed" in body["detail"]


def count(path: Path, table: str) -> int:
    with sqlite3.connect(path) as conn:
        return int(conn.execute(f"SELECT count(*) FROM {table}").fetchone()[0])


def test_a_full_database_refuses_each_write_with_507_and_changes_nothing(database_url: str) -> None:
    path = sqlite_path(database_url)
    with capped_client(database_url) as (client, cap):
        policy = client.post("/v1/policies", json={"template": "hello_world"}).json()["id"]
        decide = f"/v1/policies/{policy}/decisions"
        cap["pages"] = 1  # the database may not grow any more

        # The writer's path: decisions until one needs a page the database may not have.
        before = count(path, "decisions")
        made, refused = until_refused(lambda _: client.post(decide, json={"state": [1.0]}), 201)
        assert_full(refused)
        assert "retry-after" not in refused.headers  # it takes an operator to make room, not time
        assert count(path, "decisions") == before + made
        with sqlite3.connect(path) as conn:
            ids = [row[0] for row in conn.execute("SELECT id FROM decisions ORDER BY id")]

        # Rewards grow their decision's row in place; once a page must split, they are refused too.
        rewarded, refused = until_refused(
            lambda i: client.post(f"/v1/decisions/{ids[i]}/reward", json={"reward": 1.0}), 200, len(ids)
        )
        assert_full(refused)
        version = client.get(f"/v1/policies/{policy}").json()["version"]
        assert version == rewarded  # the refused reward did not update theta

        # The ORM routes: new policies, jobs (a job and its policy), and renames (at commit).
        made, refused = until_refused(
            lambda _: client.post("/v1/policies", json={"template": "puck_world"}), 201
        )
        assert_full(refused)
        assert count(path, "policies") == 1 + made
        jobs, refused = until_refused(
            lambda _: client.post("/v1/jobs", json={"environment": "hello_world", "epochs": 1}), 202
        )
        assert_full(refused)
        assert count(path, "jobs") == jobs
        names = [p["id"] for p in client.get("/v1/policies", params={"limit": 100}).json()["items"]]
        renamed, refused = until_refused(
            lambda i: client.patch(f"/v1/policies/{names[i]}", json={"name": "n" * 200}), 200, len(names)
        )
        assert_full(refused)
        assert client.get(f"/v1/policies/{names[renamed]}").json()["name"] != "n" * 200

        # A refused write left nothing behind: the same rows as before it, and a sound file.
        state = snapshot(database_url)
        assert_full(client.post("/v1/policies", json={"template": "puck_world"}))
        assert_full(client.post(decide, json={"state": [1.0]}))
        assert snapshot(database_url) == state
        assert integrity(path) == "ok"

        # Reads keep working.
        assert client.get(f"/v1/policies/{policy}").status_code == 200
        assert client.get(f"/v1/policies/{policy}/rewards").json()["count"] == rewarded
        assert client.get("/v1/policies").status_code == 200
        assert client.get(f"/v1/policies/{policy}/theta").status_code == 200

        # Room again (the operator freed some): writes succeed on the same process.
        cap["pages"] = UNLIMITED_PAGES
        assert client.post(decide, json={"state": [1.0]}).status_code == 201
        assert client.post(f"/v1/decisions/{ids[rewarded]}/reward", json={"reward": 1.0}).status_code == 200
        assert client.post("/v1/policies", json={"template": "puck_world"}).status_code == 201
        assert client.patch(f"/v1/policies/{names[renamed]}", json={"name": "n" * 200}).status_code == 200
        assert client.post("/v1/jobs", json={"environment": "hello_world", "epochs": 1}).status_code == 202
    assert integrity(path) == "ok"


@contextmanager
def write_lock_held_by_another_process(path: Path) -> Iterator[None]:
    """Another process holds the database's write lock (`BEGIN IMMEDIATE`) until the block ends."""
    holder = subprocess.Popen(
        [sys.executable, "-c", (
            "import sqlite3, sys\n"
            f"conn = sqlite3.connect({str(path)!r}, isolation_level=None)\n"
            "conn.execute('BEGIN IMMEDIATE')\n"
            "print('locked', flush=True)\n"
            "sys.stdin.read()\n"
        )],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
    )  # fmt: skip
    try:
        assert holder.stdout is not None and holder.stdout.readline() == b"locked\n"
        yield
    finally:
        assert holder.stdin is not None
        holder.stdin.close()  # the holder's read returns, it exits, and its lock goes with it
        holder.wait(10)


@pytest.mark.slow  # a real server or process
def test_a_lock_held_beyond_the_busy_timeout_answers_503_with_retry_after_on_every_write(
    database_url: str,
) -> None:
    path = sqlite_path(database_url)
    settings = Settings(database_url=database_url, sqlite_busy_timeout_ms=200, retry_after_seconds=3)
    with TestClient(create_app(settings), raise_server_exceptions=False) as client:
        policy = client.post("/v1/policies", json={"template": "hello_world"}).json()["id"]
        other = client.post("/v1/policies", json={"template": "hello_world"}).json()[
            "id"
        ]  # stays at version 0
        decisions = [client.post(f"/v1/policies/{policy}/decisions", json={"state": [1.0]}).json()["id"]
                     for _ in range(3)]  # fmt: skip
        writes: dict[str, Callable[[], httpx.Response]] = {
            "decision": lambda: client.post(f"/v1/policies/{policy}/decisions", json={"state": [1.0]}),
            "reward": lambda: client.post(f"/v1/decisions/{decisions[0]}/reward", json={"reward": 1.0}),
            "batch reward": lambda: client.post(
                f"/v1/policies/{policy}/rewards",
                json={"rewards": [{"decision_id": d, "reward": 0.5} for d in decisions[1:]]},
            ),
            "create policy": lambda: client.post("/v1/policies", json={"template": "puck_world"}),
            "patch": lambda: client.patch(f"/v1/policies/{policy}", json={"name": "renamed"}),
            "put theta": lambda: client.put(
                f"/v1/policies/{other}/theta", json={"theta": [[0.1, 0.2, 0.3]]}, headers={"If-Match": "0"}
            ),
            "create job": lambda: client.post("/v1/jobs", json={"environment": "hello_world", "epochs": 1}),
        }
        state = snapshot(database_url)
        with write_lock_held_by_another_process(path):
            for name, write in writes.items():
                start = time.monotonic()
                response = write()
                assert response.status_code == 503, (name, response.text)
                assert response.headers["retry-after"] == "3", name
                assert response.headers["content-type"] == "application/problem+json"
                assert "nothing was changed" in response.json()["detail"]
                # The configured 0.2 s busy timeout (a route may wait it twice), not the lock's
                # release nor the default 30 s: a bound 37x the first and half the second.
                assert time.monotonic() - start < DEFAULT_BUSY_TIMEOUT_S / 2, name
        assert snapshot(database_url) == state
        for name, write in writes.items():  # the lock is gone: the same writes succeed
            assert write().status_code in (200, 201, 202), name
    assert integrity(path) == "ok"


def test_database_refusal_reads_the_drivers_codes_wrapped_or_not() -> None:
    def sqlite_error(code: int) -> sqlite3.OperationalError:
        exc = sqlite3.OperationalError("from the driver")
        exc.sqlite_errorcode = code  # what the driver sets on the errors it raises
        return exc

    wrapped = OperationalError("INSERT ...", {}, psycopg.errors.DiskFull("could not extend file"))
    cases = {
        "SQLITE_FULL": (sqlite_error(13), InsufficientStorage),
        "SQLITE_BUSY_TIMEOUT (extended)": (sqlite_error(773), Unavailable),
        "SQLITE_LOCKED": (sqlite_error(6), Unavailable),
        "wrapped by SQLAlchemy: disk_full": (wrapped, InsufficientStorage),
        "lock_not_available": (psycopg.errors.LockNotAvailable("lock timeout"), Unavailable),
        "too_many_connections": (psycopg.errors.TooManyConnections("sorry"), Unavailable),
    }
    for name, (exc, kind) in cases.items():
        refusal = database_refusal(exc, retry_after=4)
        assert type(refusal) is kind, name
        assert (refusal.status == 503) == (refusal.headers == {"Retry-After": "4"}), name
    # Anything else is not the client's to act on: a bug, answered as 500 by the caller.
    assert database_refusal(sqlite_error(1), retry_after=4) is None
    assert (
        database_refusal(IntegrityError("INSERT", {}, psycopg.errors.UniqueViolation("dup")), retry_after=4)
        is None
    )
    assert database_refusal(ValueError("not a database error"), retry_after=4) is None


@pytest.mark.slow  # a real server or process
def test_a_committed_batch_is_answered_as_such_when_the_next_one_cannot_begin(
    database_url: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Right after a commit, another process takes the write lock and keeps it beyond the busy
    timeout: the writer, opening the next batch's transaction in the same hop, fails to. The
    committed batch must still get its 201s (not a refusal, nor a second run)."""
    path = sqlite_path(database_url)
    settings = Settings(database_url=database_url, sqlite_busy_timeout_ms=200)
    lock = ExitStack()
    original_commit = WriterConnection.commit

    locked: list[bool] = []

    def commit_then_lose_the_lock(self: WriterConnection) -> None:
        original_commit(self)
        if not locked:  # the first commit only
            locked.append(True)
            lock.enter_context(write_lock_held_by_another_process(path))

    statuses: list[int] = []
    with TestClient(create_app(settings), raise_server_exceptions=False) as client:
        policy = client.post("/v1/policies", json={"template": "hello_world"}).json()["id"]
        monkeypatch.setattr(WriterConnection, "commit", commit_then_lose_the_lock)

        def decide() -> None:
            for _ in range(4):
                statuses.append(
                    client.post(f"/v1/policies/{policy}/decisions", json={"state": [1.0]}).status_code
                )

        threads = [threading.Thread(target=decide) for _ in range(8)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(60)
        lock.close()
    assert set(statuses) <= {201, 503} and 503 in statuses
    assert count(path, "decisions") == statuses.count(201)  # each 201 written once, each 503 not at all
