"""The write path: concurrent writes of every feature committed together.

A request that must be durable before its response (a recorded decision, a reward, a rank's event)
hands an operation (operation.Write) to the writer and awaits its outcome. The writer takes every
operation waiting, applies them inside ONE transaction (each kind's together, by the feature's
`apply_all`), commits once, and only then answers each request. Under load that turns N fsyncs
into one (group commit) and keeps SQLite to a single writer per process; alone, a request is
committed at once.

There is one batcher per event loop (a server process has one), the same for both databases;
what differs between SQLite and PostgreSQL (which thread runs the statements) is
transactions.Transactions. Each operation reads what it needs inside the transaction (policies and
decisions are locked on PostgreSQL), so several API processes may share a database. An operation
refused with a domain error changes nothing and does not disturb the others; if the transaction
itself fails, each operation is run again in a transaction of its own, so one bad write cannot sink
its neighbours. The writer knows no feature: only the Idempotency-Key's fence
(service.idempotency.fence), which it marks in the transaction of a keyed request's write.
"""

from __future__ import annotations

import asyncio
import contextvars
import copy
import logging
import threading
from collections.abc import Sequence
from typing import TypeVar

import numpy as np
from sqlalchemy import Engine

from service.db import utcnow
from service.errors import (
    Conflict,
    DomainError,
    Unavailable,
    commit_unknown,
    connection_lost,
    database_refusal,
)
from service.idempotency.fence import TAKEN_OVER, Fence, current_fence
from service.writes.operation import Answer, Outcome, Write
from service.writes.sql import WriteSql
from service.writes.transactions import CommitOutcomeUnknown, Transactions

log = logging.getLogger("service.writer")
Item = tuple[Write, "asyncio.Future[Outcome]", Fence | None]
"""An operation handed over, the future its request awaits, and its Idempotency-Key's fence."""
A = TypeVar("A", bound=Answer)
GATHER_TURNS = 8
"""Loop turns a batch taken right after a commit waits for requests on their way (Batcher._run)."""


class Writer:
    """Owns the write path; requests hand it operations with `commit` or `submit`."""

    def __init__(
        self, engine: Engine, *, batch_max: int = 256, max_pending: int = 1024, retry_after: int = 1,
        max_batch: int = 1024,
    ) -> None:  # fmt: skip
        self.engine = engine
        self.batch_max = batch_max  # PGS_WRITE_BATCH_MAX: most operations of one transaction
        # ...and most decisions: a batch decision request (PGS_MAX_BATCH states) is one operation of
        # many decisions; a transaction takes them until this many (at least one operation).
        self.batch_weight_max = max(batch_max, max_batch)
        self.max_pending = max_pending  # PGS_MAX_PENDING_WRITES: beyond it a new write is refused at once
        self.retry_after = retry_after  # PGS_RETRY_AFTER_SECONDS, of every 503 the writer answers
        self._lock = threading.Lock()
        self._users = 0
        self._batchers: dict[asyncio.AbstractEventLoop, Batcher] = {}

    def start(self) -> None:
        """Accept operations; nested starts (an app whose lifespan runs twice) are counted."""
        with self._lock:
            self._users += 1

    def stop(self) -> None:
        """At the last stop: refuse new operations and release every loop's connection (call
        `drain` first on the loop that serves, so that what was handed over is committed)."""
        with self._lock:
            self._users = max(0, self._users - 1)
            if self._users:
                return
            batchers, self._batchers = list(self._batchers.values()), {}
        for batcher in batchers:
            batcher.close()

    def apply(self, ops: list[Write], sql: WriteSql, rng: np.random.Generator) -> list[Outcome]:
        """One batch inside an open transaction (apply_writes); the seam tests observe."""
        return apply_writes(ops, sql, rng)

    async def submit(self, op: Write) -> Outcome:
        """Hand `op` over; returns its outcome once committed (a refusal is returned, not raised)."""
        if not self._users:
            raise Unavailable("The service is shutting down; try again.")
        if self.pending_writes() >= self.max_pending:
            # Overload: a write queued behind this many would wait for seconds, and the queue would
            # grow without bound; refusing at once keeps the accepted ones fast.
            raise Unavailable(
                f"The service has {self.max_pending} writes waiting (PGS_MAX_PENDING_WRITES); nothing "
                f"was changed. Try again in {self.retry_after} s.",
                headers={"Retry-After": str(self.retry_after)},
            )
        loop = asyncio.get_running_loop()
        batcher = self._batchers.get(loop)
        if batcher is None:
            batcher = self._batchers[loop] = Batcher(self, loop)
        return await batcher.submit(op, current_fence.get())  # the request's Idempotency-Key, if any

    def pending_writes(self) -> int:
        """Operations handed over and not yet answered, across this process's batchers."""
        # Each batcher's count changes only on its own loop's thread; list() copies the values at once.
        return sum(batcher.waiting for batcher in list(self._batchers.values()))

    async def commit(self, op: Write, answer: type[A]) -> A:
        """`op`'s answer (of type `answer`), once committed; raises the DomainError that refused it
        (the feature's own, or overload, shutdown, the database's refusal)."""
        return _expect(await self.submit(op), answer)

    async def drain(self) -> None:
        """Commit and answer what this event loop handed over, and release its connection."""
        with self._lock:
            batcher = self._batchers.pop(asyncio.get_running_loop(), None)
        if batcher is not None:
            await batcher.drain()
            batcher.close()


class Batcher:
    """The write batches of one event loop: gathered on the loop, run by its `Transactions`."""

    def __init__(self, writer: Writer, loop: asyncio.AbstractEventLoop) -> None:
        self.writer = writer
        self.loop = loop
        self.transactions = Transactions.for_engine(writer.engine, loop)
        self.rng = np.random.default_rng()  # one per batcher: a Generator is not thread-safe
        self.pending: list[Item] = []
        self.pending_weight = 0  # the operations' weights of `pending` (Write.weight)
        self.running = 0  # operations of the batch being run
        self.wake = asyncio.Event()
        self.idle = asyncio.Event()  # nothing pending and no batch running
        self.idle.set()
        # A task copies the context it is created in: that of the first request to need the
        # writer. Its own log lines belong to no request, so it starts from an empty context.
        self.task = loop.create_task(self._run(), context=contextvars.Context())

    @property
    def waiting(self) -> int:
        """Operations handed over and not answered yet: queued, or in the batch being run."""
        return len(self.pending) + self.running

    def submit(self, op: Write, fence: Fence | None = None) -> asyncio.Future[Outcome]:
        future: asyncio.Future[Outcome] = self.loop.create_future()
        self.pending.append((op, future, fence))
        self.pending_weight += op.weight
        self.idle.clear()
        self.wake.set()
        return future

    async def _run(self) -> None:
        while True:
            await self.wake.wait()
            self.wake.clear()
            after_commit = False
            while self.pending:
                # A batch woken from idle is what is waiting now: a lone request is committed at
                # once. Right after a commit, the requests it answered are still being written out
                # and their clients' next ones read: a few loop turns let those join this batch
                # (else the batches alternate between nearly all the clients and the few that
                # came during the COMMIT, and each batch's fixed cost is paid twice as often).
                if after_commit:
                    await self._gather()
                after_commit = True
                batch = self._take()
                self.running = len(batch)
                try:
                    await self._run_batch(batch)
                finally:
                    self.running = 0
            self.idle.set()

    async def _gather(self) -> None:
        """Up to GATHER_TURNS turns of the loop, until a full batch waits (under overload a turn
        runs many requests, and the writer must not fall behind them)."""
        for _ in range(GATHER_TURNS):
            if (
                len(self.pending) >= self.writer.batch_max
                or self.pending_weight >= self.writer.batch_weight_max
            ):
                return
            await asyncio.sleep(0)

    def _take(self) -> list[Item]:
        """The next transaction's operations: at most `batch_max` of them and `batch_weight_max`
        of their weight (decisions, rewards, events), and always at least one."""
        count, weight = 0, 0
        for op, _, _ in self.pending:
            w = op.weight
            if count and (count >= self.writer.batch_max or weight + w > self.writer.batch_weight_max):
                break
            count, weight = count + 1, weight + w
        batch = self.pending[:count]
        del self.pending[:count]
        self.pending_weight -= weight
        return batch

    def _apply(self, batch: list[Item], sql: WriteSql) -> list[Outcome]:
        """The batch's operations in the open transaction. An operation sent with an Idempotency-Key
        marks its key applied in this same transaction, or (a retry took the key over) runs not at
        all; one refused by a domain error leaves its key unmarked (service.idempotency.fence)."""
        ops = [op for op, _, _ in batch]
        fences = [fence for _, _, fence in batch]
        if not any(fences):  # the common case
            return self.writer.apply(ops, sql, self.rng)
        now = utcnow()
        held = [f is None or sql.hold_key(f.owner, f.key, f.token, now) for f in fences]
        results = iter(self.writer.apply([op for op, ok in zip(ops, held, strict=True) if ok], sql, self.rng))
        outcomes: list[Outcome] = [next(results) if ok else Conflict(TAKEN_OVER) for ok in held]
        for fence, ok, outcome in zip(fences, held, outcomes, strict=True):
            if fence is not None and ok and isinstance(outcome, DomainError):
                sql.unhold_key(fence.owner, fence.key, fence.token)
        return outcomes

    async def _run_batch(self, batch: list[Item]) -> None:
        try:
            outcomes = await self.transactions.run(
                lambda sql: self._apply(batch, sql), more_waiting=lambda: bool(self.pending)
            )
        except CommitOutcomeUnknown as exc:
            # Neither a success nor a refusal can be promised, and running it again might apply it
            # twice: each request is told so (503), and the next batch starts on a fresh connection.
            log.warning("a batch of %d writes lost its connection during COMMIT: %s", len(batch), exc)
            unknown = commit_unknown(retry_after=self.writer.retry_after)
            outcomes = [unknown, *(copy.copy(unknown) for _ in batch[1:])]
        except Exception as exc:
            refusal = database_refusal(exc, retry_after=self.writer.retry_after)
            if refusal is not None:
                # The database refused the transaction itself (full, locked, gone): no write is at
                # fault, and running each again alone would only meet it once more.
                log.warning("a batch of %d writes was refused: %s", len(batch), exc)
                if connection_lost(exc):
                    # The writes queued behind this batch would each wait for a connection that
                    # just failed: they get the same answer now, so that none waits for two
                    # connection attempts (PGS_DATABASE_TIMEOUT_SECONDS each) when the server hangs.
                    batch = batch + self.pending
                    self.pending = []
                # One exception object per operation: each is raised in its own request's task.
                outcomes = [refusal, *(copy.copy(refusal) for _ in batch[1:])]
            elif len(batch) > 1:  # find the write at fault: each one again, alone
                for item in batch:
                    await self._run_batch([item])
                return
            else:
                log.exception("a write failed")
                outcomes = [_refused(exc)]
        for (_, future, _), outcome in zip(batch, outcomes, strict=True):
            if not future.done():  # the client went away; its write is committed all the same
                future.set_result(outcome)

    async def drain(self) -> None:
        """Wait until every operation handed over is committed and answered."""
        await self.idle.wait()

    def close(self) -> None:
        """Stop the task (from its loop's thread, or from another one) and release the connection."""
        try:
            running = asyncio.get_running_loop()
        except RuntimeError:
            running = None
        if running is self.loop or self.loop.is_closed():
            self.task.cancel()
        else:
            self.loop.call_soon_threadsafe(self.task.cancel)
        self.transactions.close()


def apply_writes(ops: Sequence[Write], sql: WriteSql, rng: np.random.Generator) -> list[Outcome]:
    """A batch inside an open transaction: each kind's operations to one call of its `apply_all`,
    the kinds in the order their first operation came; the outcomes in the order of `ops`. The
    operations of a batch were all in flight at once, so any order is a valid one."""
    kinds: dict[type[Write], list[int]] = {}
    for i, op in enumerate(ops):
        kinds.setdefault(op.kind, []).append(i)
    outcomes: dict[int, Outcome] = {}
    for kind, at in kinds.items():
        results = kind.apply_all([ops[i] for i in at], sql, rng)
        if len(results) != len(at):  # a bug of the kind: fail the transaction, not the answers
            raise RuntimeError(f"{kind.__name__}.apply_all answered {len(results)} of {len(at)} operations")
        outcomes.update(zip(at, results, strict=True))
    return [outcomes[i] for i in range(len(ops))]


def _expect(outcome: Outcome, kind: type[A]) -> A:
    if isinstance(outcome, DomainError):
        raise outcome
    if not isinstance(outcome, kind):
        raise TypeError(f"expected {kind.__name__}, got {type(outcome).__name__}")
    return outcome


def _refused(exc: Exception) -> Unavailable:
    return Unavailable(
        f"The database refused the write ({type(exc).__name__}); nothing was changed. Try again."
    )
