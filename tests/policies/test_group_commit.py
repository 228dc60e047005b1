"""The group commit has no batching window: a write handed over when the writer is free is a batch
of its own at once (it does not wait for the loop to gather others), and the writes that wait
together are committed together."""

from __future__ import annotations

import asyncio
from collections.abc import Sequence

import numpy as np

from service.auth.caller import Caller
from service.db import make_engine
from service.policies.writes import Decide, DecisionMade
from service.writes.operation import Outcome, Write
from service.writes.sql import WriteSql
from service.writes.writer import Writer
from tests.policies.test_overload import decisions_of, new_policy


class RecordingWriter(Writer):
    """A writer that records the size of each batch it applies (the seam `Writer.apply`)."""

    batches: list[int]

    def apply(self, ops: list[Write], sql: WriteSql, rng: np.random.Generator) -> list[Outcome]:
        self.batches.append(len(ops))
        return super().apply(ops, sql, rng)


def test_a_lone_write_is_a_batch_at_once_and_writes_waiting_together_share_one(database_url: str) -> None:
    policy_id = new_policy(database_url)
    engine = make_engine(database_url)
    writer = RecordingWriter(engine)
    writer.batches = []
    op = Decide(policy_id, [1.0], greedy=False, record=True, caller=Caller(None))

    async def scenario() -> None:
        writer.start()
        try:
            first = asyncio.ensure_future(writer.submit(op))
            await asyncio.sleep(0)  # handed over; the writer takes it on the loop's next turn
            await asyncio.sleep(0)
            late: Sequence[asyncio.Future[Outcome]] = [asyncio.ensure_future(writer.submit(op))]
            assert isinstance(await first, DecisionMade)
            # Three handed over in one turn, while the writer is busy or free: one batch.
            together = [asyncio.ensure_future(writer.submit(op)) for _ in range(3)]
            for outcome in await asyncio.gather(*late, *together):
                assert isinstance(outcome, DecisionMade)
        finally:
            await writer.drain()
            writer.stop()

    asyncio.run(scenario())
    engine.dispose()
    # The first went alone (with a gathering window the second, two turns later, joined it).
    assert writer.batches[0] == 1
    assert writer.batches[-1] == 3 or writer.batches[1:] == [4]  # the late one may share the three's
    assert sum(writer.batches) == 5
    assert decisions_of(database_url, policy_id) == 5
