"""The write path of decisions and rewards: one thread that commits concurrent writes together.

A request that must be durable before its response (a recorded decision, a reward) hands
an operation to the writer and awaits it. The writer takes every operation waiting, runs
them one after the other inside ONE transaction, commits once, and only then answers each
request. Under load that turns N fsyncs into one (group commit) and keeps SQLite to a
single writer per process; alone, a request is committed at once.

Each operation reads what it needs inside the transaction (policies and decisions are
locked on PostgreSQL), so several API processes may share a database. An operation that
fails with a domain error (unknown id, already rewarded, divergence) changes nothing and
does not disturb the others; if the transaction itself fails, each operation is run again
in a transaction of its own, so one bad write cannot sink its neighbours.
"""

from __future__ import annotations

import asyncio
import contextvars
import logging
import os
import queue
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np
from sqlalchemy import Engine

from service.auth.caller import ANONYMOUS, Caller
from service.db import utcnow
from service.errors import Conflict, DomainError, InvalidInput, NotFound, Unavailable
from service.policies.domain import LivePolicy, theta_to_bytes
from service.policies.repository import WriterConnection, WriteSql

log = logging.getLogger("service.writer")
BATCH_GATHER_TURNS = 8  # measured: 0 -> 1,690 decisions/s, 2 -> 1,900, 8 -> 1,980 (bench/http.py)


class UnitOfWork:
    """What one transaction of the writer has read and will write."""

    def __init__(self, sql: WriteSql) -> None:
        self.sql = sql
        self.policies: dict[str, LivePolicy] = {}
        self.decisions: dict[str, dict[str, Any]] = {}
        self.new_decisions: list[tuple[Any, ...]] = []
        self.rewarded: dict[str, tuple[float, int]] = {}

    def prefetch(self, decides: list[Decide], rewards: list[Reward]) -> None:
        """Read (and on PostgreSQL lock) every row the batch needs, in two statements."""
        decision_ids = [d for op in rewards for d, _ in op.items]
        if decision_ids:
            self.decisions = self.sql.load_decisions(decision_ids)
        policy_ids = {op.policy_id for op in decides} | {r["policy_id"] for r in self.decisions.values()}
        if policy_ids:
            self.policies = {
                row["id"]: LivePolicy.from_row(row) for row in self.sql.load_policies(list(policy_ids))
            }

    def policy(self, policy_id: str) -> LivePolicy:
        policy = self.policies.get(policy_id)
        if policy is None:
            raise NotFound(f"There is no policy {policy_id}.")
        return policy

    def flush(self) -> None:
        now = self.sql.time_param(utcnow())
        self.sql.write_policies(
            [(theta_to_bytes(p.theta), p.version, now, p.id) for p in self.policies.values() if p.dirty]
        )
        self.sql.insert_decisions([(*row, now) for row in self.new_decisions])
        self.sql.mark_rewarded([(reward, now, version, d) for d, (reward, version) in self.rewarded.items()])


def time_ordered_id() -> str:
    """A UUID version 7 (RFC 9562): 48 bits of Unix milliseconds, then 74 random bits.

    Decision ids are the primary key of the largest table. Random (version 4) ids put each new
    row on a random page of that index, so a batch of 16 decisions dirtied some 16 pages and
    every commit wrote and fsynced all of them (measured on a 32k-row table: COMMIT 0.8 ms; with
    these ids, which land at the index's right edge, 0.26 ms), and the gap grows with the table."""
    rand = int.from_bytes(os.urandom(10), "big")  # 80 bits, of which 74 are used
    value = (
        (time.time_ns() // 1_000_000) << 80
        | 0x7 << 76  # version 7
        | (rand >> 68) << 64  # 12 random bits
        | 0x2 << 62  # the RFC 4122 variant
        | (rand & 0x3FFF_FFFF_FFFF_FFFF)  # 62 random bits
    )
    # The canonical text, formatted directly (uuid.UUID would cost twice as much per decision).
    h = f"{value:032x}"
    return f"{h[:8]}-{h[8:12]}-{h[12:16]}-{h[16:20]}-{h[20:]}"


@dataclass
class Decide:
    policy_id: str
    state: list[float]
    greedy: bool
    record: bool
    caller: Caller = ANONYMOUS


def decide_together(uow: UnitOfWork, ops: list[Decide], rng: np.random.Generator) -> list[Any]:
    """Decisions of one policy, computed as one batch: the same answers as one by one."""
    try:
        policy = uow.policy(ops[0].policy_id)
    except NotFound as exc:
        return [exc] * len(ops)
    outcomes: list[Any] = [None] * len(ops)
    valid = []
    for i, op in enumerate(ops):
        if not op.caller.owns(policy.owner_id):
            outcomes[i] = NotFound(f"There is no policy {policy.id}.")  # another key's: not found either
            continue
        try:
            policy.check_state(op.state)
            valid.append(i)
        except InvalidInput as exc:
            outcomes[i] = exc
    if not valid:
        return outcomes
    states, greedy = [ops[i].state for i in valid], [ops[i].greedy for i in valid]
    ok, prs, actions, joint = policy.decide(states, greedy, rng)
    row = 0
    for i, fine in zip(valid, ok, strict=True):
        if not fine:
            outcomes[i] = InvalidInput("phi(state) @ theta overflows for this state; send smaller numbers.")
            continue
        op, chosen = ops[i], actions[row]
        decision_id = time_ordered_id() if op.record else None
        if op.record:
            uow.new_decisions.append(
                (
                    decision_id,
                    policy.id,
                    policy.version,
                    uow.sql.json_param(op.state),
                    uow.sql.json_param(chosen),
                    joint[row],
                )
            )
        outcomes[i] = {
            "id": decision_id, "policy_id": policy.id, "policy_version": policy.version,
            "recorded": op.record,
            "heads": [{"name": h["name"], "index": a, "label": h["actions"][a], "probabilities": pr}
                      for h, a, pr in zip(policy.heads, chosen, prs[row], strict=True)],
            "probability": joint[row],
        }  # fmt: skip
        row += 1
    return outcomes


@dataclass
class Reward:
    """Rewards for decisions of one policy, applied as ONE update averaged over them.

    One decision is the article's online step; several are its trajectory step."""

    items: list[tuple[str, float]]
    policy_id: str | None = None  # the batch form names its policy; every decision must belong to it
    caller: Caller = ANONYMOUS

    def apply(self, uow: UnitOfWork) -> dict[str, Any]:
        ids = [d for d, _ in self.items]
        rows = uow.decisions
        for decision_id in ids:
            row = rows.get(decision_id)
            owner = uow.policies.get(row["policy_id"]) if row is not None else None
            # Another key's decision is reported as missing, before anything that would reveal it.
            mine = owner is not None and self.caller.owns(owner.owner_id)
            if row is None or not mine or (self.policy_id is not None and row["policy_id"] != self.policy_id):
                where = "" if self.policy_id is None else f" of policy {self.policy_id}"
                raise NotFound(f"There is no decision {decision_id}{where}; nothing was applied.")
            if row["reward"] is not None or decision_id in uow.rewarded:
                raise Conflict(
                    f"Decision {decision_id} was already rewarded; each decision takes one reward. "
                    "Nothing was applied."
                )
        policy = uow.policy(rows[ids[0]]["policy_id"])
        if policy.locked:
            raise Conflict(
                f"Policy {policy.id} is being trained by a job; it takes no rewards until the job ends."
            )
        rewards = [r for _, r in self.items]
        policy.apply_rewards([rows[d]["state"] for d in ids], [rows[d]["actions"] for d in ids], rewards)
        policy.version += 1
        policy.dirty = True
        for decision_id, reward in self.items:
            uow.rewarded[decision_id] = (reward, policy.version)
        return {"policy_id": policy.id, "policy_version": policy.version, "count": len(self.items),
                "mean_reward": sum(rewards) / len(rewards)}  # fmt: skip


Operation = Decide | Reward
# Who waits for an operation handed to the writer thread: an event loop and its future.
Waiter = tuple[asyncio.AbstractEventLoop, asyncio.Future[Any]]


class Writer:
    """Owns the write path; requests hand it operations with `submit`."""

    def __init__(self, engine: Engine, *, batch_max: int = 256) -> None:
        self.engine = engine
        self.connection = WriterConnection(engine)
        self.batch_max = batch_max
        self.rng = np.random.default_rng()
        self._queue: queue.Queue[tuple[Operation, Waiter] | None] = queue.Queue()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()
        self._users = 0
        # SQLite: requests are served by a LoopWriter of their event loop; on PostgreSQL, whose
        # statements are network round trips, by the writer thread.
        self.sqlite = engine.dialect.name == "sqlite"
        self._loop_writers: dict[asyncio.AbstractEventLoop, LoopWriter] = {}

    def start(self) -> None:
        """Start the thread; nested starts (an app whose lifespan runs twice) share it."""
        with self._lock:
            self._users += 1
            if self._thread is None:
                self._thread = threading.Thread(target=self._loop, name="pgs-writer", daemon=True)
                self._thread.start()

    def stop(self) -> None:
        """At the last stop: finish every operation already handed over, then end the thread."""
        with self._lock:
            self._users = max(0, self._users - 1)
            if self._users or self._thread is None:
                return
            thread, self._thread = self._thread, None
            self._queue.put(None)
        thread.join()
        self.connection.close()
        for loop_writer in self._loop_writers.values():  # loops that ended without drain()
            loop_writer.executor.shutdown(wait=False)
            loop_writer.connection.close()
        self._loop_writers.clear()

    async def submit(self, op: Operation) -> Any:
        loop = asyncio.get_running_loop()
        if self.sqlite:
            if self._thread is None:
                raise Unavailable("The service is shutting down; try again.")
            loop_writer = self._loop_writers.get(loop)
            if loop_writer is None:
                loop_writer = self._loop_writers[loop] = LoopWriter(self, loop)
            return await loop_writer.submit(op)
        future: asyncio.Future[Any] = loop.create_future()
        self._put(op, (loop, future))
        return await future

    async def drain(self) -> None:
        """Commit and answer what this event loop handed over, and release its connection."""
        loop_writer = self._loop_writers.pop(asyncio.get_running_loop(), None)
        if loop_writer is not None:
            await loop_writer.drain()
            loop_writer.close()

    def _put(self, op: Operation, waiter: Waiter) -> None:
        if self._thread is None:
            raise Unavailable("The service is shutting down; try again.")
        self._queue.put((op, waiter))

    def _loop(self) -> None:
        while True:
            first = self._queue.get()
            if first is None:
                return
            batch = [first]
            stop = False
            while len(batch) < self.batch_max:
                try:
                    item = self._queue.get_nowait()
                except queue.Empty:
                    break
                if item is None:
                    stop = True
                    break
                batch.append(item)
            self._run_batch(batch)
            if stop:
                return

    def _run_batch(self, batch: list[tuple[Operation, Waiter]]) -> None:
        try:
            outcomes = self._transaction([op for op, _ in batch])
        except Exception as exc:
            if len(batch) > 1:
                for item in batch:
                    self._run_batch([item])
                return
            log.exception("a write failed")
            outcomes = [_refused(exc)]
        _answer([waiter for _, waiter in batch], outcomes)

    def _transaction(self, ops: list[Operation]) -> list[Any]:
        with self.connection.transaction() as sql:
            return self.apply(ops, sql)

    def apply(self, ops: list[Operation], sql: WriteSql) -> list[Any]:
        """Run a batch inside an open transaction: decisions first (grouped by policy, computed as
        batches), then rewards in arrival order. The operations of a batch were all in flight at
        once, so any order is a valid one."""
        outcomes: list[Any] = [None] * len(ops)
        decides: dict[str, list[tuple[int, Decide]]] = {}
        rewards: list[tuple[int, Reward]] = []
        for i, op in enumerate(ops):
            if isinstance(op, Decide):
                decides.setdefault(op.policy_id, []).append((i, op))
            else:
                rewards.append((i, op))
        uow = UnitOfWork(sql)
        uow.prefetch([op for group in decides.values() for _, op in group], [op for _, op in rewards])
        for group in decides.values():
            results = decide_together(uow, [op for _, op in group], self.rng)
            for (i, _), outcome in zip(group, results, strict=True):
                outcomes[i] = outcome
        for i, reward in rewards:
            try:
                outcomes[i] = reward.apply(uow)
            except DomainError as exc:
                outcomes[i] = exc
        uow.flush()
        return outcomes


class LoopWriter:
    """SQLite: the write batches of one event loop, run in the loop itself; only COMMIT (which
    waits for fsync) goes to a thread, and BEGIN when another connection holds the write lock
    (a job worker, another API process) and it must wait.

    With SQLite every statement between them is a local call of microseconds, and keeping the
    work on the loop's thread avoids handing each batch's Python work to another thread that
    then competes with the loop for the GIL (measured: about half the throughput)."""

    def __init__(self, writer: Writer, loop: asyncio.AbstractEventLoop) -> None:
        self.writer = writer
        self.loop = loop
        self.connection = WriterConnection(writer.engine)
        self.executor = ThreadPoolExecutor(1, thread_name_prefix="pgs-commit")
        self.pending: list[tuple[Operation, asyncio.Future[Any]]] = []
        self.wake = asyncio.Event()
        self.busy = False
        self.open: WriteSql | None = None  # a transaction begun for the next batch
        # A task copies the context it is created in: that of the first request to need the
        # writer. Its own log lines belong to no request, so it starts from an empty context.
        self.task = loop.create_task(self._run(), context=contextvars.Context())

    def submit(self, op: Operation) -> asyncio.Future[Any]:
        future: asyncio.Future[Any] = self.loop.create_future()
        self.pending.append((op, future))
        self.wake.set()
        return future

    async def _run(self) -> None:
        while True:
            await self.wake.wait()
            self.wake.clear()
            while self.pending:
                # Let the loop run the requests that are ready before taking the batch: their
                # work then shares this batch's transaction, statements and numpy calls.
                for _ in range(BATCH_GATHER_TURNS):
                    await asyncio.sleep(0)
                batch = self.pending[: self.writer.batch_max]
                del self.pending[: len(batch)]
                self.busy = True
                try:
                    await self._run_batch(batch)
                finally:
                    self.busy = False

    async def _run_batch(self, batch: list[tuple[Operation, asyncio.Future[Any]]]) -> None:
        try:
            outcomes = await self._transaction([op for op, _ in batch])
        except Exception as exc:
            if len(batch) > 1:
                for item in batch:
                    await self._run_batch([item])
                return
            log.exception("a write failed")
            outcomes = [_refused(exc)]
        for (_, future), outcome in zip(batch, outcomes, strict=True):
            _settle(future, outcome)

    async def _transaction(self, ops: list[Operation]) -> list[Any]:
        sql, self.open = self.open, None
        try:
            if sql is None:
                # Free write lock (the usual case): begin here; else wait for it in the thread.
                sql = self.connection.try_begin()
                if sql is None:
                    sql = await self.loop.run_in_executor(self.executor, self.connection.begin)
            outcomes = self.writer.apply(ops, sql)
            self.open = await self.loop.run_in_executor(self.executor, self._commit_then_begin)
        except BaseException:
            self.open = None
            self.connection.close()
            raise
        return outcomes

    def _commit_then_begin(self) -> WriteSql | None:
        """Commit; if more work is already waiting, open its transaction in the same hop."""
        self.connection.commit()
        return self.connection.begin() if self.pending else None

    async def drain(self) -> None:
        """Wait until every operation handed over is committed and answered."""
        while self.pending or self.busy:
            await asyncio.sleep(0.005)

    def close(self) -> None:
        self.task.cancel()
        self.executor.shutdown(wait=True)
        self.connection.close()


def _refused(exc: Exception) -> Unavailable:
    return Unavailable(
        f"The database refused the write ({type(exc).__name__}); nothing was changed. Try again."
    )


def _answer(waiters: list[Waiter], outcomes: list[Any]) -> None:
    """Hand each outcome to its waiter: one wake-up per event loop for the whole batch."""
    by_loop: dict[asyncio.AbstractEventLoop, list[tuple[asyncio.Future[Any], Any]]] = {}
    for (loop, future), outcome in zip(waiters, outcomes, strict=True):
        by_loop.setdefault(loop, []).append((future, outcome))
    for loop, settled in by_loop.items():
        loop.call_soon_threadsafe(_settle_all, settled)


def _settle_all(settled: list[tuple[asyncio.Future[Any], Any]]) -> None:
    for future, outcome in settled:
        _settle(future, outcome)


def _settle(future: asyncio.Future[Any], outcome: Any) -> None:
    if future.done():  # the client went away; its write is committed all the same
        return
    if isinstance(outcome, BaseException):
        future.set_exception(outcome)
    else:
        future.set_result(outcome)
