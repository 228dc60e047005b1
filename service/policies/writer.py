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
import logging
import queue
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from sqlalchemy import Connection, Engine

from service.db import new_id, utcnow
from service.errors import Conflict, DomainError, NotFound, Unavailable
from service.policies import repository as repo
from service.policies.domain import LivePolicy, theta_to_bytes

log = logging.getLogger("service.writer")


class UnitOfWork:
    """What one transaction of the writer has read and will write."""

    def __init__(self, conn: Connection) -> None:
        self.conn = conn
        self.policies: dict[str, tuple[LivePolicy, bool]] = {}
        self.new_decisions: list[dict[str, Any]] = []
        self.rewarded: dict[str, dict[str, Any]] = {}

    def policy(self, policy_id: str, *, for_update: bool = False) -> LivePolicy:
        cached = self.policies.get(policy_id)
        if cached is not None and (cached[1] or not for_update):
            return cached[0]
        row = repo.load_policy_row(self.conn, policy_id, for_update=for_update)
        if row is None:
            raise NotFound(f"There is no policy {policy_id}.")
        live = LivePolicy.from_row(row)
        self.policies[policy_id] = (live, for_update)
        return live

    def flush(self) -> None:
        now = utcnow()
        dirty = [p for p, _ in self.policies.values() if p.dirty]
        repo.write_policies(
            self.conn,
            [
                {
                    "b_id": p.id,
                    "b_theta": theta_to_bytes(p.theta),
                    "b_version": p.version,
                    "b_updated_at": now,
                }
                for p in dirty
            ],
        )
        repo.insert_decisions(self.conn, self.new_decisions)
        repo.mark_rewarded(self.conn, [{**r, "b_rewarded_at": now} for r in self.rewarded.values()])


class Operation(Protocol):
    def apply(self, uow: UnitOfWork) -> Any: ...


@dataclass
class Decide:
    policy_id: str
    state: list[float]
    greedy: bool
    record: bool
    rng: np.random.Generator

    def apply(self, uow: UnitOfWork) -> dict[str, Any]:
        policy = uow.policy(self.policy_id)
        policy.check_state(self.state)
        phi = policy.features(np.asarray(self.state, dtype=np.float64))
        pr = policy.probabilities(phi)
        actions = policy.math.sample(policy.theta, phi, self.rng, greedy=self.greedy)
        probability = float(np.prod([p[a] for p, a in zip(pr, actions, strict=True)]))
        decision_id = new_id() if self.record else None
        if self.record:
            uow.new_decisions.append(
                {
                    "id": decision_id,
                    "policy_id": policy.id,
                    "policy_version": policy.version,
                    "state": self.state,
                    "actions": [int(a) for a in actions],
                    "probability": probability,
                    "created_at": utcnow(),
                }
            )
        return {
            "id": decision_id,
            "policy_id": policy.id,
            "policy_version": policy.version,
            "recorded": self.record,
            "probability": probability,
            "heads": [
                {
                    "name": h["name"],
                    "index": int(a),
                    "label": h["actions"][int(a)],
                    "probabilities": p.tolist(),
                }
                for h, a, p in zip(policy.heads, actions, pr, strict=True)
            ],
        }


@dataclass
class Reward:
    """Rewards for decisions of one policy, applied as ONE update averaged over them.

    One decision is the article's online step; several are its trajectory step."""

    items: list[tuple[str, float]]
    policy_id: str | None = None  # the batch form names its policy; every decision must belong to it

    def apply(self, uow: UnitOfWork) -> dict[str, Any]:
        ids = [d for d, _ in self.items]
        rows = {r.id: r for r in repo.load_decision_rows(uow.conn, ids)}
        for decision_id in ids:
            row = rows.get(decision_id)
            if row is None or (self.policy_id is not None and row.policy_id != self.policy_id):
                where = "" if self.policy_id is None else f" of policy {self.policy_id}"
                raise NotFound(f"There is no decision {decision_id}{where}; nothing was applied.")
            if row.reward is not None or decision_id in uow.rewarded:
                raise Conflict(
                    f"Decision {decision_id} was already rewarded; each decision takes one reward. "
                    "Nothing was applied."
                )
        policy_ids = {rows[d].policy_id for d in ids}
        if len(policy_ids) != 1:
            raise Conflict("All decisions of one batch must belong to one policy; nothing was applied.")
        policy = uow.policy(policy_ids.pop(), for_update=True)
        if policy.locked:
            raise Conflict(
                f"Policy {policy.id} is being trained by a job; rewards are refused until it ends."
            )
        states = np.asarray([rows[d].state for d in ids], dtype=np.float64)
        actions = np.asarray([rows[d].actions for d in ids], dtype=np.int64)
        rewards = np.asarray([r for _, r in self.items], dtype=np.float64)
        policy.theta = policy.reward_update(states, actions, rewards)
        policy.version += 1
        policy.dirty = True
        for decision_id, reward in self.items:
            uow.rewarded[decision_id] = {
                "b_id": decision_id,
                "b_reward": reward,
                "b_update_version": policy.version,
            }
        return {
            "policy_id": policy.id,
            "policy_version": policy.version,
            "count": len(self.items),
            "mean_reward": float(rewards.mean()),
        }


Resolve = Callable[[Any], None]


class Writer:
    """Owns the write thread. `submit` from async code, `run` from sync code."""

    def __init__(self, engine: Engine, *, batch_max: int = 256) -> None:
        self.engine = engine
        self.batch_max = batch_max
        self.rng = np.random.default_rng()
        self._queue: queue.Queue[tuple[Operation, Resolve] | None] = queue.Queue()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()
        self._users = 0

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

    async def submit(self, op: Operation) -> Any:
        loop = asyncio.get_running_loop()
        future: asyncio.Future[Any] = loop.create_future()

        def resolve(outcome: Any) -> None:
            loop.call_soon_threadsafe(_settle, future, outcome)

        self._put(op, resolve)
        return await future

    def run(self, op: Operation) -> Any:
        done = threading.Event()
        box: list[Any] = []

        def resolve(outcome: Any) -> None:
            box.append(outcome)
            done.set()

        self._put(op, resolve)
        done.wait()
        if isinstance(box[0], BaseException):
            raise box[0]
        return box[0]

    def _put(self, op: Operation, resolve: Resolve) -> None:
        if self._thread is None:
            raise Unavailable("The service is shutting down; try again.")
        self._queue.put((op, resolve))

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

    def _run_batch(self, batch: list[tuple[Operation, Resolve]]) -> None:
        try:
            outcomes = self._transaction([op for op, _ in batch])
        except Exception as exc:
            if len(batch) > 1:
                for item in batch:
                    self._run_batch([item])
                return
            log.exception("a write failed")
            outcomes = [
                Unavailable(
                    f"The database refused the write ({type(exc).__name__}); nothing was changed. Try again."
                )
            ]
        for (_, resolve), outcome in zip(batch, outcomes, strict=True):
            resolve(outcome)

    def _transaction(self, ops: list[Operation]) -> list[Any]:
        with self.engine.begin() as conn:
            uow = UnitOfWork(conn)
            outcomes: list[Any] = []
            for op in ops:
                try:
                    outcomes.append(op.apply(uow))
                except DomainError as exc:
                    outcomes.append(exc)
            uow.flush()
        return outcomes


def _settle(future: asyncio.Future[Any], outcome: Any) -> None:
    if future.done():  # the client went away; its write is committed all the same
        return
    if isinstance(outcome, BaseException):
        future.set_exception(outcome)
    else:
        future.set_result(outcome)
