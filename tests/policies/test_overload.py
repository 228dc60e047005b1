"""Overload: beyond PGS_MAX_PENDING_WRITES waiting writes, a new write is refused at once (503 with
Retry-After) instead of queueing without bound; reads are not queued behind them; nothing a client
was told is written is lost, and nothing refused is written."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import httpx
import psycopg
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import create_engine, func, select

from service.app import create_app
from service.auth.caller import Caller
from service.config import Settings
from service.db import make_engine
from service.errors import Unavailable
from service.policies.models import Decision
from service.policies.writes import Decide, DecisionMade
from service.writes.writer import Writer
from tests.conftest import Server
from tests.test_database_faults import write_lock_held_by_another_process
from tests.waiting import DEADLINE


def new_policy(database_url: str) -> str:
    with TestClient(create_app(Settings(database_url=database_url))) as client:
        policy_id: str = client.post("/v1/policies", json={"template": "hello_world"}).json()["id"]
    return policy_id


def decisions_of(database_url: str, policy_id: str) -> int:
    engine = create_engine(database_url)
    with engine.connect() as conn:
        n = conn.scalar(select(func.count()).select_from(Decision).where(Decision.policy_id == policy_id))
    engine.dispose()
    return int(n or 0)


def test_a_write_beyond_max_pending_is_refused_at_once_and_the_count_goes_back_down(
    database_url: str,
) -> None:
    policy_id = new_policy(database_url)
    engine = make_engine(database_url)
    writer = Writer(engine, max_pending=2, retry_after=7)
    op = Decide(policy_id, [1.0], greedy=False, record=True, caller=Caller(None))

    async def scenario() -> None:
        writer.start()
        try:
            first, second = asyncio.ensure_future(writer.submit(op)), asyncio.ensure_future(writer.submit(op))
            await asyncio.sleep(0)  # both handed over, neither committed yet
            assert writer.pending_writes() == 2
            with pytest.raises(Unavailable) as refused:
                await writer.submit(op)
            assert refused.value.headers == {"Retry-After": "7"}
            assert "PGS_MAX_PENDING_WRITES" in refused.value.detail
            assert isinstance(await first, DecisionMade) and isinstance(await second, DecisionMade)
            assert writer.pending_writes() == 0
            assert isinstance(await writer.submit(op), DecisionMade)  # room again
        finally:
            await writer.drain()
            writer.stop()

    asyncio.run(scenario())
    engine.dispose()
    assert decisions_of(database_url, policy_id) == 3  # the refused one was never written


@contextmanager
def writes_blocked(database_url: str) -> Iterator[None]:
    """No decision can be committed until the block ends; reads go on (SQLite: another process
    holds the write lock; PostgreSQL: a transaction holds the decisions table in EXCLUSIVE mode)."""
    if database_url.startswith("sqlite"):
        with write_lock_held_by_another_process(Path(database_url.removeprefix("sqlite:///"))):
            yield
        return
    libpq = database_url.replace("postgresql+psycopg://", "postgresql://", 1)
    with psycopg.connect(libpq) as conn:
        conn.execute("LOCK TABLE decisions IN EXCLUSIVE MODE")  # in a transaction, until rollback
        try:
            yield
        finally:
            conn.rollback()


@pytest.mark.slow  # a real server or process
def test_an_overloaded_server_sheds_writes_at_once_serves_reads_and_loses_nothing(database_url: str) -> None:
    # One write per transaction and at most 4 waiting: 48 clients overload it at once. A writer
    # waiting for the database's lock waits longer than any test does (not the default 30 s).
    env = {"PGS_MAX_PENDING_WRITES": "4", "PGS_WRITE_BATCH_MAX": "1", "PGS_SQLITE_BUSY_TIMEOUT_MS": "600000"}
    server = Server(database_url, env=env, args=["--workers", "0"]).start()
    try:
        policy_id = httpx.post(f"{server.url}/v1/policies", json={"template": "hello_world"}).json()["id"]
        decide = f"/v1/policies/{policy_id}/decisions"
        statuses: list[int] = []

        def assert_shed(r: httpx.Response) -> None:
            assert r.status_code == 503, r.text
            assert r.headers["retry-after"] == "1" and "PGS_MAX_PENDING_WRITES" in r.json()["detail"]

        async def while_blocked() -> None:
            """With no write able to commit, 4 are waiting and the other 8 are shed: answered while
            those 4 still wait, so at once, not after waiting in the queue. On PostgreSQL a read is
            answered meanwhile: reads do not queue behind writes. (On SQLite every transaction, a
            read's too, begins with BEGIN IMMEDIATE: the block holds reads as well.)"""
            limits = httpx.Limits(max_connections=64)
            async with httpx.AsyncClient(base_url=server.url, limits=limits, timeout=DEADLINE) as client:
                with writes_blocked(database_url):
                    sent = [
                        asyncio.ensure_future(client.post(decide, json={"state": [1.0]})) for _ in range(12)
                    ]
                    shed: set[asyncio.Future[httpx.Response]] = set()
                    give_up = time.monotonic() + DEADLINE  # fail-safe only
                    while len(shed) < 8:
                        left = give_up - time.monotonic()
                        assert left > 0, f"not after {DEADLINE} s: 8 of 12 writes shed ({len(shed)} were)"
                        done, _ = await asyncio.wait(
                            [f for f in sent if f not in shed],
                            timeout=left,
                            return_when=asyncio.FIRST_COMPLETED,
                        )
                        for f in done:
                            assert_shed(f.result())  # none can have been written: the database is blocked
                        shed |= done
                    statuses.extend(f.result().status_code for f in shed)
                    if not database_url.startswith("sqlite"):  # SQLite's reads take its write lock too
                        read = await client.get(f"/v1/policies/{policy_id}")
                        assert read.status_code == 200, read.text
                    assert not any(f.done() for f in sent if f not in shed), "a write got through the block"
                waited = [await f for f in sent if f not in shed]  # the block is gone: they are written
                assert [r.status_code for r in waited] == [201] * 4, [r.text for r in waited]
                statuses.extend(r.status_code for r in waited)

        asyncio.run(while_blocked())

        reads: list[int] = []

        async def writer_client(client: httpx.AsyncClient, until: float) -> None:
            # At least 3 s of overload, and on until some writes were shed and some taken.
            while time.monotonic() < until or not (503 in statuses and 201 in statuses and reads):
                assert time.monotonic() < until + DEADLINE, f"not after {DEADLINE} s: writes shed and taken"
                r = await client.post(decide, json={"state": [1.0]})
                statuses.append(r.status_code)
                if r.status_code == 503:
                    assert_shed(r)

        async def reader(client: httpx.AsyncClient, writers: asyncio.Future[list[None]]) -> None:
            while not writers.done():
                r = await client.get(f"/v1/policies/{policy_id}")
                assert r.status_code == 200, r.text  # reads are never refused
                reads.append(r.status_code)
                await asyncio.sleep(0.05)

        async def load() -> None:
            limits = httpx.Limits(max_connections=64)
            async with httpx.AsyncClient(base_url=server.url, limits=limits, timeout=DEADLINE) as client:
                until = time.monotonic() + 3
                writers = asyncio.gather(*(writer_client(client, until) for _ in range(48)))
                await asyncio.gather(writers, reader(client, writers))

        taken_while_blocked = statuses.count(201)
        statuses.clear()  # the overload's own
        asyncio.run(load())
        assert set(statuses) <= {201, 503}
        assert statuses.count(503) > 0 and statuses.count(201) > 0 and reads
        # Once the load is gone every write is taken again: the count of waiting writes did not drift.
        for _ in range(10):
            r = httpx.post(f"{server.url}/v1/policies/{policy_id}/decisions", json={"state": [1.0]})
            assert r.status_code == 201, r.text
    finally:
        server.stop()
    assert decisions_of(database_url, policy_id) == taken_while_blocked + statuses.count(201) + 10
