"""The writer's connection and its transactions: what differs between SQLite and PostgreSQL.

A `Transactions` runs one event loop's batches (writer.Batcher), each in one transaction on one
DB-API connection (`WriterConnection`), kept across batches and dropped after any error. Which
thread runs the statements is the one thing that differs between the databases (see the
subclasses). A feature may also run its own writes in a transaction of `WriterConnection`
(service/personalizer/service.py: a rank without the group commit).
"""

from __future__ import annotations

import asyncio
import sqlite3
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager, suppress
from typing import Any, TypeVar

from sqlalchemy import Engine

from service.errors import connection_lost
from service.writes.sql import WriteSql


class CommitOutcomeUnknown(Exception):
    """The connection was lost while COMMIT was under way: the server may have committed before it
    went away. Nothing can tell the writer which without reading the rows back, so the batch is
    neither answered as written nor run again (which could apply it twice)."""


WRITER_CACHE_SIZE = -65536
"""SQLite: the page cache of the writer's connection, in KiB when negative (64 MiB, as much as the
arrays the policies keep between its transactions, writes.KeptArrays). SQLite's default, 2 MiB, held
less than the row of one 100,000-parameter policy (2.4 MB with its learner's state), so every batch
read the row's 600 pages again to update it: the UPDATE of that row took 11.3 ms with 2 MiB and
2.0 ms with 64 MiB (docs/benchmarks.md, issue 24). In WAL mode the pages stay valid between the
connection's transactions while no other connection writes; memory is taken only as pages are."""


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
        self._cache_size = 0  # SQLite: the pool's page cache, restored when the connection goes back
        self.reused = False  # the transaction under way runs on a connection an earlier one used
        # What the features keep between this connection's transactions (WriteSql.kept); emptied
        # with the connection after any error, so it holds only what committed transactions saw.
        self.kept: dict[str, Any] = {}

    def _connect(self) -> Any:
        self.reused = self._raw is not None
        if self._raw is None:
            self._raw = self.engine.raw_connection()
            if not self.postgres:
                # Ours waits for the write lock only in `begin`; `try_begin` must not wait at all.
                cursor = self._raw.cursor()
                self._busy_timeout_ms = int(cursor.execute("PRAGMA busy_timeout").fetchone()[0])
                self._cache_size = int(cursor.execute("PRAGMA cache_size").fetchone()[0])
                cursor.execute("PRAGMA busy_timeout = 0")
                cursor.execute(f"PRAGMA cache_size = {WRITER_CACHE_SIZE}")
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
        return WriteSql(self._cursor, postgres=self.postgres, kept=self.kept)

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
        return WriteSql(self._cursor, postgres=False, kept=self.kept)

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
        self.kept.clear()  # a failed transaction may have changed what is kept, uncommitted
        if raw is not None and dead:
            raw.invalidate()
        elif raw is not None:
            # End a transaction left open by an error; the connection is discarded either way, and
            # the error that got us here has been reported already.
            with suppress(Exception):
                raw.rollback()
            if not self.postgres:  # the connection goes back to the engine's pool as it came
                with suppress(Exception):
                    cursor = raw.cursor()
                    cursor.execute(f"PRAGMA busy_timeout = {self._busy_timeout_ms}")
                    cursor.execute(f"PRAGMA cache_size = {self._cache_size}")
                    cursor.close()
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
    writer's thread (one hand-off per batch, not per request), and the event loop gathers the next
    batch meanwhile.

    psycopg's pipeline mode (the writes after a batch's SELECTs sent without waiting for each
    other) was measured and not kept: a batch of decisions has one write after its SELECT, so
    nothing to save, and it cost them a quarter of their rate (667 against 845 decisions/s, 528
    against 407 us of CPU each); for rewards it was within the noise (bench/http.py --database
    postgresql, docs/benchmarks.md, issue 24). Tried again with the connection kept in it and COMMIT
    sent with the writes (decisions 3 round trips instead of 4, rewards 4 instead of 7; psycopg
    waits for BEGIN alone even there): a transaction of 4 statements cost the driver 178-198
    against 123-126 us of CPU and 669-840 against 485-504 us of wall time, in process, one thread:
    its per-statement work (a poll and a generator step per statement, a flush per read) costs more
    than the round trips it saves on the loopback. The batch's writes are one statement per table
    instead (service/policies/repository.py)."""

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
