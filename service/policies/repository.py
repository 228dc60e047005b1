"""SQL of the policies domain.

The write path (decisions and rewards, see writer.py) runs hand-written statements on the
driver's cursor: it is the hot path, and SQLAlchemy's per-statement work there cost more than
the database. Where SQLite and PostgreSQL differ on that path (which thread runs a transaction,
how it begins) is `Transactions`, at the end of the write path's part. Reads and CRUD go
through the ORM session.
"""

from __future__ import annotations

import asyncio
import sqlite3
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager, suppress
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from functools import lru_cache
from itertools import chain, repeat
from typing import Any, TypeVar

import orjson
from sqlalchemy import Connection, Engine, func, select
from sqlalchemy.orm import Session

from service.errors import connection_lost
from service.policies.models import Decision, Policy, RewardLogEntry

_POLICY_COLUMNS = (
    "id, version, state_size, feature_map, bias, n_features, heads, learning_rate, objective, "
    "derivative, theta, training_job_id, owner_id, baseline_kind, baseline_rate, baseline_value, "
    "min_probability, reward_model_kind, reward_model_rate, reward_model_step, reward_model_weights, "
    "reward_to_go, gamma, episode_baseline, trajectories_per_update, learner, learner_state"
)
DECISION_COLUMNS = (
    "id, policy_id, state, actions, allowed, reward, reward_source, rewarded_at, activated_at, created_at, "
    "episode_id, step"
)


def stored_time(value: Any) -> datetime:
    """A stored time as an aware datetime (SQLite gives the text SQLAlchemy wrote, in UTC)."""
    if isinstance(value, str):
        return datetime.fromisoformat(value).replace(tzinfo=UTC)
    stamp: datetime = value if value.tzinfo is not None else value.replace(tzinfo=UTC)
    return stamp


INSERT_ROWS = 1000
"""Most rows of one INSERT: 11,000 parameters, within SQLite's 32,766 and PostgreSQL's 65,535."""
_DECISION_INSERT = (
    "INSERT INTO decisions (id, policy_id, policy_version, state, actions, allowed, probability, "
    "episode_id, step, activated_at, created_at) "
)


@dataclass(frozen=True, slots=True)
class NewDecisions:
    """Decisions to insert, column by column, all of one policy at one version: a batch decision's,
    or the single decisions of one policy in a transaction. The texts are JSON."""

    policy_id: str
    policy_version: int
    ids: list[str]
    states: list[str]
    actions: list[str]
    probabilities: list[float]
    allowed: list[str | None] | None = None  # None: every decision allowed every action
    episode_ids: list[str | None] | None = None  # None: no decision is an episode's step
    steps: list[int | None] | None = None  # given with episode_ids: None where that is None
    active: bool | list[bool] = True
    """Whether its reward window starts now (activated_at = created_at), for all or per decision."""

    def rows(self, now: Any) -> list[tuple[Any, ...]]:
        """The rows, in the INSERT's column order (PostgreSQL's statement takes them so)."""
        n = len(self.ids)
        active = [self.active] * n if isinstance(self.active, bool) else self.active
        return list(zip(
            self.ids, repeat(self.policy_id), repeat(self.policy_version), self.states, self.actions,
            repeat(None) if self.allowed is None else self.allowed, self.probabilities,
            repeat(None) if self.episode_ids is None else self.episode_ids,
            repeat(None) if self.steps is None else self.steps, [now if a else None for a in active],
            repeat(now), strict=False,
        ))  # fmt: skip


@lru_cache(maxsize=64)
def _insert_decisions_sql(n: int) -> str:
    """PostgreSQL: the text of an INSERT of `n` decisions (the sizes seen last are kept: a batch
    repeats its size)."""
    row = "(%s, %s, %s, CAST(%s AS JSON), CAST(%s AS JSON), CAST(%s AS JSON), %s, %s, %s, %s, %s)"
    return _DECISION_INSERT + "VALUES " + ", ".join([row] * n)


@lru_cache(maxsize=64)
def _insert_sqlite_sql(n: int, allowed: bool, episodes: bool, active: bool | None) -> str:
    """SQLite: the text of an INSERT of `n` decisions of one `NewDecisions`, whose policy, version
    and time are bound once (?1, ?2, ?3) and the rest row by row from a VALUES list: id, state,
    actions, probability, then (if given) allowed, episode id and step, and whether it is active.

    Binding the shared values on every row, and binding NULLs at all, were two thirds of the
    statement's own time (measured without indexes: 8.3 us a row, against 2.9 this way; Python's
    sqlite3 adapts every parameter that is not exactly an int, a float or a str, None included).
    A column given for some rows only binds a sentinel no value of it can be ('' for a text, -1
    for a step) where it is NULL, and NULLIF turns it back."""
    columns = ["column1", "?1", "?2", "column2", "column3", "NULL", "column4", "NULL", "NULL",
               "?3" if active else "NULL", "?3"]  # fmt: skip
    width = 4
    if allowed:
        columns[5], width = f"NULLIF(column{width + 1}, '')", width + 1
    if episodes:
        columns[7] = f"NULLIF(column{width + 1}, '')"
        columns[8], width = f"NULLIF(column{width + 2}, -1)", width + 2
    if active is None:  # given per row
        columns[9], width = f"CASE column{width + 1} WHEN 1 THEN ?3 END", width + 1
    row = "(" + ", ".join(["?"] * width) + ")"
    return _DECISION_INSERT + f"SELECT {', '.join(columns)} FROM (VALUES {', '.join([row] * n)})"


def _sqlite_params(block: NewDecisions, at: int, n: int, now: str) -> list[Any]:
    """The parameters of `_insert_sqlite_sql` for rows at..at+n of `block`: the shared three, then
    the rows' columns interleaved by slice assignment (no tuple per row)."""
    end = at + n
    columns: list[list[Any]] = [block.ids[at:end], block.states[at:end], block.actions[at:end],
                                block.probabilities[at:end]]  # fmt: skip
    if block.allowed is not None:
        columns.append(["" if a is None else a for a in block.allowed[at:end]])
    if block.episode_ids is not None and block.steps is not None:
        columns.append(["" if e is None else e for e in block.episode_ids[at:end]])
        columns.append([-1 if s is None else s for s in block.steps[at:end]])
    if not isinstance(block.active, bool):
        columns.append([int(a) for a in block.active[at:end]])
    width = len(columns)
    params: list[Any] = [None] * (3 + width * n)
    params[:3] = [block.policy_id, block.policy_version, now]
    for j, column in enumerate(columns):
        params[3 + j :: width] = column
    return params


class WriteSql:
    """The writer's statements, run on a DB-API cursor in the dialect of its connection."""

    def __init__(self, cursor: Any, *, postgres: bool) -> None:
        self.cursor = cursor
        self.postgres = postgres
        self.mark = "%s" if postgres else "?"

    def _marks(self, n: int) -> str:
        return ", ".join([self.mark] * n)

    def rows(self) -> list[dict[str, Any]]:
        names = [d[0] for d in self.cursor.description]
        return [dict(zip(names, row, strict=True)) for row in self.cursor.fetchall()]

    def json_param(self, value: Any) -> str:
        return orjson.dumps(value).decode()

    def time_param(self, value: datetime) -> Any:
        # SQLAlchemy stores SQLite datetimes as this text; PostgreSQL takes the aware datetime.
        return value if self.postgres else value.strftime("%Y-%m-%d %H:%M:%S.%f")

    def load_policies(self, policy_ids: Sequence[str]) -> list[dict[str, Any]]:
        """Policy rows, locked (PostgreSQL) in id order so that two writers never deadlock.
        NO KEY UPDATE keeps out other updaters but not inserts of decisions that reference them."""
        ids = sorted(set(policy_ids))
        lock = " ORDER BY id FOR NO KEY UPDATE" if self.postgres else ""
        self.cursor.execute(
            f"SELECT {_POLICY_COLUMNS} FROM policies WHERE id IN ({self._marks(len(ids))}){lock}", ids
        )
        out = self.rows()
        for record in out:
            for key in ("heads", "learner"):
                if isinstance(record[key], str):
                    record[key] = orjson.loads(record[key])
            record["theta"] = bytes(record["theta"])
        return out

    def load_decisions(
        self, decision_ids: Sequence[str], episode_ids: Sequence[str] = (), *, lock: bool = True
    ) -> dict[str, dict[str, Any]]:
        """Decisions by id, and every decision of the episodes named, in one statement (locked on
        PostgreSQL unless `lock` is false: one lock order, decisions before episodes and policies)."""
        ids, episodes = sorted(set(decision_ids)), sorted(set(episode_ids))
        where = " OR ".join(
            [f"id IN ({self._marks(len(ids))})"] * bool(ids)
            + [f"episode_id IN ({self._marks(len(episodes))})"] * bool(episodes)
        )
        locked = " ORDER BY id FOR UPDATE" if self.postgres and lock else ""
        self.cursor.execute(f"SELECT {DECISION_COLUMNS} FROM decisions WHERE {where}{locked}", ids + episodes)
        out = {}
        for record in self.rows():
            for key in ("state", "actions", "allowed"):
                if isinstance(record[key], str):
                    record[key] = orjson.loads(record[key])
            out[record["id"]] = record
        return out

    def write_policies(
        self, rows: list[tuple[bytes, float, bytes | None, bytes | None, int, int, int, Any, str]]
    ) -> None:
        """(theta, baseline_value, reward_model_weights, learner_state, version, client rewards
        added, default rewards added, updated_at, id) per policy."""
        if rows:
            m = self.mark
            self.cursor.executemany(
                f"UPDATE policies SET theta = {m}, baseline_value = {m}, reward_model_weights = {m}, "
                f"learner_state = {m}, version = {m}, "
                f"client_rewards = client_rewards + {m}, default_rewards = default_rewards + {m}, "
                f"updated_at = {m} WHERE id = {m}",
                rows,
            )

    def insert_decisions(self, blocks: Sequence[NewDecisions], now: datetime) -> None:
        """The decisions of `blocks`, created at `now`: a multi-row INSERT per block and per
        `INSERT_ROWS` rows (executemany stepped the statement once a row)."""
        time = self.time_param(now)
        for block in blocks:
            if self.postgres:
                rows = block.rows(time)
                for at in range(0, len(rows), INSERT_ROWS):
                    chunk = rows[at : at + INSERT_ROWS]
                    self.cursor.execute(_insert_decisions_sql(len(chunk)), list(chain.from_iterable(chunk)))
                continue
            active = block.active if isinstance(block.active, bool) else None
            for at in range(0, len(block.ids), INSERT_ROWS):
                n = min(INSERT_ROWS, len(block.ids) - at)
                sql = _insert_sqlite_sql(n, block.allowed is not None, block.episode_ids is not None, active)
                self.cursor.execute(sql, _sqlite_params(block, at, n, time))

    def hold_key(self, owner: str, key: str, token: str, now: datetime) -> bool:
        """Mark an Idempotency-Key applied in this transaction, if the attempt `token` still holds it
        (service.idempotency.fence); False if a retry took it over."""
        m = self.mark
        self.cursor.execute(
            f"UPDATE idempotency_keys SET applied_at = {m} WHERE owner = {m} AND key = {m} AND token = {m}",
            (self.time_param(now), owner, key, token),
        )
        return bool(self.cursor.rowcount)

    def unhold_key(self, owner: str, key: str, token: str) -> None:
        """The attempt's write was refused (a domain error): nothing of it commits, so neither does
        the mark."""
        m = self.mark
        self.cursor.execute(
            f"UPDATE idempotency_keys SET applied_at = NULL WHERE owner = {m} AND key = {m} AND token = {m}",
            (owner, key, token),
        )

    def due_for_default(self, now: datetime, limit: int) -> list[tuple[str, str, float]]:
        """(decision id, policy id, default reward) of up to `limit` decisions whose reward window
        closed: active, unrewarded, older than their policy's wait, of a policy with a default and
        not being trained. On PostgreSQL they are locked, and ones another transaction holds are
        skipped (another worker's sweep, a client's reward in flight)."""
        self.cursor.execute(
            "SELECT id, reward_wait_seconds, default_reward FROM policies "
            "WHERE default_reward IS NOT NULL AND reward_wait_seconds IS NOT NULL AND training_job_id IS NULL"
        )
        due: list[tuple[str, str, float]] = []
        lock = " FOR UPDATE SKIP LOCKED" if self.postgres else ""
        for policy_id, wait, default in self.cursor.fetchall():
            if len(due) >= limit:
                break
            cutoff = self.time_param(now - timedelta(seconds=wait))
            self.cursor.execute(
                f"SELECT id FROM decisions WHERE policy_id = {self.mark} AND reward IS NULL "
                f"AND activated_at IS NOT NULL AND activated_at <= {self.mark} AND episode_id IS NULL "
                f"ORDER BY activated_at LIMIT {int(limit - len(due))}{lock}",
                (policy_id, cutoff),
            )
            due += [(row[0], policy_id, float(default)) for row in self.cursor.fetchall()]
        return due

    def log_rewards(self, rows: list[tuple[str, str, int, float, str, Any]]) -> None:
        """(decision id, policy id, update_version, reward, source, rewarded_at) per reward."""
        if rows:
            m = self.mark
            self.cursor.executemany(
                "INSERT INTO reward_log (id, policy_id, update_version, reward, source, rewarded_at) "
                f"VALUES ({m}, {m}, {m}, {m}, {m}, {m})",
                rows,
            )

    def mark_rewarded(self, rows: list[tuple[float, str, Any, int | None, str]]) -> None:
        """(reward, source, rewarded_at, update_version, id) per decision (version None: a reward
        kept on an episode's step, whose update is the episode's)."""
        if rows:
            m = self.mark
            self.cursor.executemany(
                f"UPDATE decisions SET reward = {m}, reward_source = {m}, rewarded_at = {m}, "
                f"update_version = {m} "
                f"WHERE id = {m} AND reward IS NULL",
                rows,
            )


class CommitOutcomeUnknown(Exception):
    """The connection was lost while COMMIT was under way: the server may have committed before it
    went away. Nothing can tell the writer which without reading the rows back, so the batch is
    neither answered as written nor run again (which could apply it twice)."""


class WriterConnection:
    """One DB-API connection kept by the writer thread; a transaction per batch.

    The writer is the hot path: holding its connection and driving the driver directly skips
    the pool checkout and SQLAlchemy's per-statement work. After any error the connection is
    dropped and a fresh one is taken for the next batch."""

    def __init__(self, engine: Engine) -> None:
        self.engine = engine
        self.postgres = engine.dialect.name == "postgresql"
        self._raw: Any = None
        self._cursor: Any = None
        self._busy_timeout_ms = 0  # SQLite: the pool's setting, restored whenever we wait for the lock
        self.reused = False  # the transaction under way runs on a connection an earlier one used

    def _connect(self) -> Any:
        self.reused = self._raw is not None
        if self._raw is None:
            self._raw = self.engine.raw_connection()
            if not self.postgres:
                # Ours waits for the write lock only in `begin`; `try_begin` must not wait at all.
                cursor = self._raw.cursor()
                self._busy_timeout_ms = int(cursor.execute("PRAGMA busy_timeout").fetchone()[0])
                cursor.execute("PRAGMA busy_timeout = 0")
                cursor.close()
        return self._raw

    def begin(self) -> WriteSql:
        """Open a transaction (on SQLite this may wait for the write lock: call it off the loop)."""
        self._cursor = self._connect().cursor()
        if not self.postgres:
            self._cursor.execute(f"PRAGMA busy_timeout = {self._busy_timeout_ms}")
            try:
                self._cursor.execute("BEGIN IMMEDIATE")  # the driver is in autocommit mode (see db.py)
            finally:
                self._cursor.execute("PRAGMA busy_timeout = 0")
        return WriteSql(self._cursor, postgres=self.postgres)

    def try_begin(self) -> WriteSql | None:
        """SQLite: open a transaction if no other connection holds the write lock, without
        waiting (microseconds: fine on the event loop); None if one does."""
        self._cursor = self._connect().cursor()
        try:
            self._cursor.execute("BEGIN IMMEDIATE")
        except sqlite3.OperationalError as exc:
            if "locked" not in str(exc) and "busy" not in str(exc):
                raise
            self._cursor.close()
            return None
        return WriteSql(self._cursor, postgres=False)

    def commit(self) -> None:
        if self.postgres:
            try:
                self._raw.commit()
            except Exception as exc:
                if connection_lost(exc):
                    raise CommitOutcomeUnknown(f"connection lost during COMMIT: {exc}") from exc
                raise
        else:
            self._cursor.execute("COMMIT")
        self._cursor.close()

    @contextmanager
    def transaction(self) -> Iterator[WriteSql]:
        try:
            yield self.begin()
            self.commit()
        except BaseException as exc:
            self.close(dead=isinstance(exc, CommitOutcomeUnknown) or connection_lost(exc))
            raise

    def close(self, *, dead: bool = False) -> None:
        """Give the connection back; `dead` (the server closed it) discards it without the
        rollback the pool would try on it, and log as a failed reset."""
        raw, self._raw = self._raw, None
        if raw is not None and dead:
            raw.invalidate()
        elif raw is not None:
            # End a transaction left open by an error; the connection is discarded either way, and
            # the error that got us here has been reported already.
            with suppress(Exception):
                raw.rollback()
            if not self.postgres:  # the connection goes back to the engine's pool as it came
                with suppress(Exception):
                    raw.cursor().execute(f"PRAGMA busy_timeout = {self._busy_timeout_ms}").close()
            raw.close()


T = TypeVar("T")
Work = Callable[[WriteSql], T]


class Transactions(ABC):
    """Runs the writer's batches, each in one transaction on one connection, from an event loop.

    `run(work)` begins, calls `work(sql)` and commits, and returns what `work` returned. Which
    thread does what is the one thing that differs between the databases; see the subclasses.
    A failed transaction is rolled back and its connection dropped (the next one is fresh)."""

    def __init__(self, engine: Engine, loop: asyncio.AbstractEventLoop) -> None:
        self.loop = loop
        self.connection = WriterConnection(engine)
        self.executor = ThreadPoolExecutor(1, thread_name_prefix="pgs-writer")

    @staticmethod
    def for_engine(engine: Engine, loop: asyncio.AbstractEventLoop) -> Transactions:
        if engine.dialect.name == "sqlite":
            return SqliteTransactions(engine, loop)
        return ThreadTransactions(engine, loop)

    @abstractmethod
    async def run(self, work: Work[T], *, more_waiting: Callable[[], bool]) -> T:
        """`work(sql)` in a committed transaction; `more_waiting()` says whether another batch is
        already queued behind this one."""

    def close(self) -> None:
        self.executor.shutdown(wait=True)
        self.connection.close()


class ThreadTransactions(Transactions):
    """PostgreSQL: each statement is a network round trip, so the whole transaction runs in the
    writer's thread, and the event loop gathers the next batch meanwhile."""

    async def run(self, work: Work[T], *, more_waiting: Callable[[], bool]) -> T:
        return await self.loop.run_in_executor(self.executor, self._run, work)

    def _run(self, work: Work[T]) -> T:
        try:
            with self.connection.transaction() as sql:
                return work(sql)
        except CommitOutcomeUnknown:
            raise
        except Exception as exc:
            if not (self.connection.reused and connection_lost(exc)):
                raise
            # The connection kept since an earlier batch was dead (the server restarted meanwhile, or
            # closed it): the error came before COMMIT, so nothing of this batch was written. Once
            # more on a fresh connection, so that the first batch after an outage is not refused.
        with self.connection.transaction() as sql:
            return work(sql)


class SqliteTransactions(Transactions):
    """SQLite: statements run on the event loop itself; only COMMIT (which waits for fsync) goes
    to the thread, and BEGIN when another connection holds the write lock (a job worker, another
    API process) and it must wait.

    With SQLite every statement is a local call of microseconds, and keeping the work on the
    loop's thread avoids handing each batch's Python work to another thread that then competes
    with the loop for the GIL (measured: about half the throughput)."""

    def __init__(self, engine: Engine, loop: asyncio.AbstractEventLoop) -> None:
        super().__init__(engine, loop)
        self.open: WriteSql | None = None  # a transaction begun for the next batch

    async def run(self, work: Work[T], *, more_waiting: Callable[[], bool]) -> T:
        sql, self.open = self.open, None
        try:
            if sql is None:
                # Free write lock (the usual case): begin here; else wait for it in the thread.
                sql = self.connection.try_begin()
                if sql is None:
                    sql = await self.loop.run_in_executor(self.executor, self.connection.begin)
            result = work(sql)
            self.open = await self.loop.run_in_executor(self.executor, self._commit_then_begin, more_waiting)
        except BaseException:
            self.open = None
            self.connection.close()
            raise
        return result

    def _commit_then_begin(self, more_waiting: Callable[[], bool]) -> WriteSql | None:
        """Commit; if more work is already waiting, open its transaction in the same hop."""
        self.connection.commit()
        if not more_waiting():
            return None
        try:
            return self.connection.begin()
        except sqlite3.OperationalError:
            # This batch is committed: its error must not be this batch's (it would be answered as
            # refused, and run again). The next batch begins itself, and meets the error there.
            return None


# Reads and CRUD, through the ORM session.


def get_policy(session: Session, policy_id: str) -> Policy | None:
    return session.get(Policy, policy_id)


def get_decision(session: Session, decision_id: str, *, for_update: bool = False) -> Decision | None:
    return session.get(Decision, decision_id, with_for_update=for_update or None)


def count_decisions(session: Session, policy_id: str) -> int:
    """The policy's recorded decisions, rewarded or not."""
    query = select(func.count()).select_from(Decision).where(Decision.policy_id == policy_id)
    pruned = session.scalar(select(Policy.pruned_decisions).where(Policy.id == policy_id)) or 0
    return (session.scalar(query) or 0) + pruned


def rewards_in_order(session: Session, policy_id: str) -> list[tuple[float, str]]:
    """The rewards a policy received and their sources, in the order they were applied (from the
    reward log, which retention keeps)."""
    rows = session.execute(
        select(RewardLogEntry.reward, RewardLogEntry.source)
        .where(RewardLogEntry.policy_id == policy_id)
        .order_by(RewardLogEntry.update_version, RewardLogEntry.rewarded_at, RewardLogEntry.id)
    ).all()
    return [(float(r), s) for r, s in rows]


def reward_counts(conn: Connection) -> tuple[int, int]:
    """All rewards applied so far, (by clients, by default), summed over the policies' counters."""
    client, default = conn.execute(
        select(
            func.coalesce(func.sum(Policy.client_rewards), 0),
            func.coalesce(func.sum(Policy.default_rewards), 0),
        )
    ).one()
    return int(client), int(default)
