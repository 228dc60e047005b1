"""PostgreSQL: the round trips of the writer's transactions. A batch's writes are one statement per
table whatever the batch's size (repository.py: their columns as arrays; a reward's decisions and
reward log together), so that a batch of decisions is four round trips (BEGIN, its SELECT, its
INSERT, COMMIT) and a batch of rewards six (BEGIN, the decisions, the policies, the policy's
UPDATE, the rewards' one statement, COMMIT); psycopg's executemany of the policy and of the
rewards' rows made it ten.

A round trip is counted where libpq's trace of the writer's connection shows the client asking
for answers: a Sync or a Flush (extended protocol), or a simple Query (BEGIN, COMMIT sent alone)."""

from __future__ import annotations

import asyncio
from pathlib import Path
from typing import Any

import pytest
from psycopg import pq

from service.auth.caller import Caller
from service.db import make_engine
from service.policies.writes import Decide, DecisionMade, Reward, RewardsApplied
from service.writes.transactions import WriterConnection
from service.writes.writer import Writer
from tests.policies.test_overload import decisions_of, new_policy

ASKS = ("\tSync", "\tFlush", "\tQuery\t")


def _round_trips(trace: str) -> list[int]:
    """Round trips of each transaction in a libpq trace, a transaction ending at its COMMIT's."""
    per_transaction, count, committing = [], 0, False
    for line in trace.splitlines():
        if not line.startswith("F\t"):
            continue
        committing = committing or '"COMMIT"' in line
        if any(ask in line for ask in ASKS):
            count += 1
            if committing:
                per_transaction.append(count)
                count, committing = 0, False
    return per_transaction


def test_a_batch_of_decisions_is_four_round_trips_and_a_batch_of_rewards_six(
    database_url: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    if not database_url.startswith("postgresql"):
        pytest.skip("SQLite's statements are calls, not round trips")
    policy_id = new_policy(database_url)
    engine = make_engine(database_url)
    writer = Writer(engine)
    trace_path = tmp_path / "libpq.trace"
    traced: list[Any] = []
    connect = WriterConnection._connect

    def connect_traced(self: WriterConnection) -> Any:
        raw = connect(self)
        pgconn = raw.driver_connection.pgconn
        if not traced:
            traced.append((pgconn, trace_path.open("w")))
            pgconn.trace(traced[0][1].fileno())
            pgconn.set_trace_flags(pq.Trace.SUPPRESS_TIMESTAMPS)
        return raw

    monkeypatch.setattr(WriterConnection, "_connect", connect_traced)
    caller = Caller(None)
    decide = Decide(policy_id, [1.0], greedy=False, record=True, caller=caller)

    async def scenario() -> list[int]:
        writer.start()
        try:
            sizes = []
            for n in (1, 5):  # handed over in one turn: one batch each
                made = await asyncio.gather(*(writer.submit(decide) for _ in range(n)))
                ids = [d.id for d in made if isinstance(d, DecisionMade) and d.id is not None]
                assert len(ids) == n
                rewards = [Reward([(d, 1.0)], caller=caller) for d in ids]
                applied = await asyncio.gather(*(writer.submit(op) for op in rewards))
                assert all(isinstance(a, RewardsApplied) for a in applied)
                sizes += [n, n]
            return sizes
        finally:
            await writer.drain()
            writer.stop()

    sizes = asyncio.run(scenario())
    engine.dispose()
    pgconn, file = traced[0]
    pgconn.untrace()
    file.close()
    assert sizes == [1, 1, 5, 5]
    # Decisions, rewards, decisions, rewards: each batch's round trips, whatever its size (the first
    # batch reads the policy's arrays too: the writer keeps them for the next ones).
    assert _round_trips(trace_path.read_text()) == [5, 6, 4, 6]
    assert decisions_of(database_url, policy_id) == 6
