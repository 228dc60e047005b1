"""Overload: beyond PGS_MAX_PENDING_WRITES waiting writes, a new write is refused at once (503 with
Retry-After) instead of queueing without bound; reads are not queued behind them; nothing a client
was told is written is lost, and nothing refused is written."""

from __future__ import annotations

import asyncio
import time

import httpx
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import create_engine, func, select

from service.app import create_app
from service.auth.caller import Caller
from service.config import Settings
from service.db import make_engine
from service.errors import Unavailable
from service.policies.models import Decision
from service.policies.writer import Writer
from service.policies.writes import Decide, DecisionMade
from tests.conftest import Server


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


@pytest.mark.slow  # a real server or process
def test_an_overloaded_server_sheds_writes_at_once_serves_reads_and_loses_nothing(database_url: str) -> None:
    # One write per transaction and at most 4 waiting: 48 clients overload it at once.
    env = {"PGS_MAX_PENDING_WRITES": "4", "PGS_WRITE_BATCH_MAX": "1"}
    server = Server(database_url, env=env, args=["--workers", "0"]).start()
    try:
        policy_id = httpx.post(f"{server.url}/v1/policies", json={"template": "hello_world"}).json()["id"]
        statuses: list[int] = []
        shed_seconds: list[float] = []
        read_seconds: list[float] = []

        async def writer_client(client: httpx.AsyncClient, deadline: float) -> None:
            while time.monotonic() < deadline:
                start = time.monotonic()
                r = await client.post(f"/v1/policies/{policy_id}/decisions", json={"state": [1.0]})
                statuses.append(r.status_code)
                if r.status_code == 503:
                    assert r.headers["retry-after"] == "1" and "PGS_MAX_PENDING_WRITES" in r.json()["detail"]
                    shed_seconds.append(time.monotonic() - start)

        async def reader(client: httpx.AsyncClient, deadline: float) -> None:
            while time.monotonic() < deadline:
                start = time.monotonic()
                r = await client.get(f"/v1/policies/{policy_id}")
                assert r.status_code == 200, r.text
                read_seconds.append(time.monotonic() - start)
                await asyncio.sleep(0.05)

        async def load() -> None:
            limits = httpx.Limits(max_connections=64)
            async with httpx.AsyncClient(base_url=server.url, limits=limits, timeout=30) as client:
                deadline = time.monotonic() + 3
                await asyncio.gather(
                    *(writer_client(client, deadline) for _ in range(48)), reader(client, deadline)
                )

        asyncio.run(load())
        assert set(statuses) <= {201, 503}
        assert statuses.count(503) > 0 and statuses.count(201) > 0
        # Shed at once, not after waiting in the queue; and the reads were never refused. The median
        # is well under 1 s on a quiet machine; the bound leaves room for the event loop's own delay
        # on a loaded shared one (1.01 s measured with three other suites running beside it).
        assert sorted(shed_seconds)[len(shed_seconds) // 2] < 3.0
        assert read_seconds and max(read_seconds) < 5
        # Once the load is gone every write is taken again: the count of waiting writes did not drift.
        for _ in range(10):
            r = httpx.post(f"{server.url}/v1/policies/{policy_id}/decisions", json={"state": [1.0]})
            assert r.status_code == 201, r.text
    finally:
        server.stop()
    assert decisions_of(database_url, policy_id) == statuses.count(201) + 10
