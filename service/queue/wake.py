"""How an idle worker waits for work: at most `poll_interval` (<= 0.5 s), less when a job may be there.

PostgreSQL: a job's creation (and a job handed back at shutdown) runs `NOTIFY pgs_jobs` in its
transaction, delivered when it commits; an idle worker waits on its own LISTEN connection and
claims as soon as one arrives. SQLite has no notifications: the idle worker looks at the
database and WAL files' size and modification time every 25 ms (a `stat`, no database access)
and claims when they changed, at most every 50 ms. A claim that finds nothing writes nothing,
so idle workers do not wake each other. Both fall back to the plain poll: a job whose retry
delay or lease ran out sends no notification, and a broken LISTEN connection is dropped
(and made again at the next wait).
"""

from __future__ import annotations

import contextlib
import logging
import os
import threading
import time
from typing import Any

from sqlalchemy import Connection, Engine, text

log = logging.getLogger("service.worker")
CHANNEL = "pgs_jobs"


def notify(conn: Connection) -> None:
    """Tell idle workers (PostgreSQL) that a job became claimable, when this transaction commits."""
    if conn.dialect.name == "postgresql":
        conn.execute(text(f"NOTIFY {CHANNEL}"))


class Waiter:
    """The plain poll: sleep the interval, or until `stop` is set."""

    def __init__(self, stop: threading.Event) -> None:
        self.stop = stop

    def start(self) -> None:
        """Begin watching; called before the worker's first claim, so no job is missed between."""

    def wait(self, timeout: float) -> None:
        self.stop.wait(timeout)

    def close(self) -> None:
        pass


class PostgresWaiter(Waiter):
    def __init__(self, engine: Engine, stop: threading.Event) -> None:
        super().__init__(stop)
        self._url = engine.url.set(drivername="postgresql").render_as_string(hide_password=False)
        self._conn: Any = None

    def start(self) -> None:
        import psycopg

        try:
            self._conn = psycopg.connect(self._url, autocommit=True)
            self._conn.execute(f"LISTEN {CHANNEL}")
        except psycopg.Error as exc:
            log.warning("LISTEN %s failed (%s); polling", CHANNEL, exc)
            self.close()

    def wait(self, timeout: float) -> None:
        import psycopg

        if self._conn is None:
            self.start()  # notifications are received from here on; this wait is a plain poll
            super().wait(timeout)
            return
        try:
            for _ in self._conn.notifies(timeout=timeout, stop_after=1):
                pass
            for _ in self._conn.notifies(timeout=0):
                pass  # the others already queued: one claim serves them
        except psycopg.Error as exc:
            log.warning("LISTEN connection lost (%s); polling", exc)
            self.close()
            super().wait(timeout)

    def close(self) -> None:
        if self._conn is not None:
            with contextlib.suppress(Exception):
                self._conn.close()
            self._conn = None


class SqliteWaiter(Waiter):
    STEP = 0.025
    MIN_GAP = 0.05

    def __init__(self, engine: Engine, stop: threading.Event) -> None:
        super().__init__(stop)
        database = engine.url.database or ""
        self._paths = (database, database + "-wal")
        self._last_wake = 0.0
        self._seen = self._signature()

    def start(self) -> None:
        self._seen = self._signature()

    def _signature(self) -> tuple[tuple[int, int], ...]:
        out = []
        for path in self._paths:
            try:
                st = os.stat(path)
                out.append((st.st_mtime_ns, st.st_size))
            except OSError:
                out.append((0, 0))
        return tuple(out)

    def wait(self, timeout: float) -> None:
        """Compared with the files as they were at the end of the last wait, before the claim that
        found nothing: a job created during that claim wakes this wait at once."""
        deadline = time.monotonic() + timeout
        while not self.stop.is_set():
            now = time.monotonic()
            current = self._signature()
            if now >= deadline or (now - self._last_wake >= self.MIN_GAP and current != self._seen):
                self._seen, self._last_wake = current, now
                return
            self.stop.wait(min(self.STEP, deadline - now))


def make_waiter(engine: Engine, stop: threading.Event) -> Waiter:
    name = engine.dialect.name
    if name == "postgresql":
        return PostgresWaiter(engine, stop)
    if name == "sqlite":
        return SqliteWaiter(engine, stop)
    return Waiter(stop)
