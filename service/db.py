"""The database layer shared by the API and the workers: metadata, engines, sessions.

SQLite is configured for concurrent use by several processes: WAL (readers never block
the writer), a busy timeout, foreign keys on, and every transaction opened with
`BEGIN IMMEDIATE`. pysqlite's default deferred transactions take the write lock only at
the first write, and two such transactions that both read first cannot both upgrade:
one fails with "database is locked" at once, whatever the timeout. Taking the lock at
BEGIN makes writers queue on the busy timeout instead.
"""

from __future__ import annotations

import math
import uuid
from collections import Counter
from collections.abc import Iterator
from contextlib import contextmanager
from datetime import UTC, datetime
from typing import Any, TypeVar, overload

from sqlalchemy import DateTime, Dialect, Engine, MetaData, TypeDecorator, create_engine, event, func, select
from sqlalchemy.orm import DeclarativeBase, Session, sessionmaker
from sqlalchemy.schema import Column
from sqlalchemy.sql import Select

NAMING_CONVENTION = {
    "ix": "ix_%(column_0_label)s",
    "uq": "uq_%(table_name)s_%(column_0_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}


class Base(DeclarativeBase):
    metadata = MetaData(naming_convention=NAMING_CONVENTION)


def new_id() -> str:
    return str(uuid.uuid4())


def utcnow() -> datetime:
    return datetime.now(UTC)


@overload
def as_utc(value: datetime) -> datetime: ...
@overload
def as_utc(value: None) -> None: ...
def as_utc(value: datetime | None) -> datetime | None:
    """`value` in UTC; a naive time is taken as UTC already, as the service's own times are."""
    if value is None:
        return None
    return value.replace(tzinfo=UTC) if value.tzinfo is None else value.astimezone(UTC)


@overload
def iso_z(value: datetime) -> str: ...
@overload
def iso_z(value: None) -> None: ...
def iso_z(value: datetime | None) -> str | None:
    """An aware UTC time as the API writes it: ISO 8601 ending in ``Z`` (None stays None)."""
    return None if value is None else value.isoformat().replace("+00:00", "Z")


class UTCDateTime(TypeDecorator[datetime]):
    """A timezone-aware UTC datetime on every backend (SQLite would hand back naive ones)."""

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        return value.astimezone(UTC) if value is not None and value.tzinfo else value

    def process_result_value(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        if value is not None and value.tzinfo is None:
            return value.replace(tzinfo=UTC)
        return value


def make_engine(
    url: str,
    *,
    busy_timeout_ms: int = 30_000,
    pre_ping: bool = True,
    timeout_seconds: float = 5.0,
    **kwargs: Any,
) -> Engine:
    """An engine for `url`, with the SQLite set-up described in the module docstring.

    PostgreSQL: `pre_ping` (the default, the API's pool) tests each connection with a round trip
    at checkout, so a request never meets a connection the server closed (restart, idle
    timeout). A queue worker passes `pre_ping=False`: that round trip comes on top of every
    claim, job end and checkpoint transaction (an empty job is about 7 round trips). It stays
    safe without it: its connections are recycled after 5 minutes
    (`pool_recycle`, below server and proxy idle timeouts), a dead one raises a disconnect
    error that invalidates the whole pool (SQLAlchemy then reconnects every pooled connection),
    and the worker retries its claim after a poll interval (service/queue/worker.py) while the
    heartbeat and the task's writes already retry or fail the attempt.

    `timeout_seconds` (PGS_DATABASE_TIMEOUT_SECONDS) bounds how long anything waits to get a
    PostgreSQL connection: libpq's `connect_timeout` (whole seconds, at least 2: libpq's own
    floor) and the pool's wait for a free connection. A stopped or restarting server refuses at
    once; the bound is for one that does not answer (a host gone, a network dropping packets),
    where TCP keepalives also notice a connection whose server vanished mid-query, within about
    the same time.
    """
    if not url.startswith("sqlite"):
        whole = max(2, math.ceil(timeout_seconds))
        connect_args = {
            "connect_timeout": whole,
            "keepalives": 1,
            "keepalives_idle": whole,
            "keepalives_interval": 1,
            "keepalives_count": 3,
            **kwargs.pop("connect_args", {}),
        }
        kwargs = {"pool_timeout": timeout_seconds, "connect_args": connect_args, **kwargs}
        if pre_ping:
            return create_engine(url, pool_pre_ping=True, **kwargs)
        return create_engine(url, pool_pre_ping=False, **{"pool_recycle": 300, **kwargs})
    engine = create_engine(
        url,
        # The driver's own transaction handling is switched off so that we issue BEGIN ourselves.
        connect_args={"check_same_thread": False, "isolation_level": None, "timeout": busy_timeout_ms / 1000},
        **kwargs,
    )

    @event.listens_for(engine, "connect")
    def _sqlite_pragmas(dbapi_connection: Any, _record: Any) -> None:
        cursor = dbapi_connection.cursor()
        cursor.execute("PRAGMA journal_mode=WAL")
        cursor.execute(f"PRAGMA busy_timeout={int(busy_timeout_ms)}")
        cursor.execute("PRAGMA foreign_keys=ON")
        # In WAL mode NORMAL is durable against process crashes, which is our failure model;
        # FULL also survives power loss. We choose FULL: "impossible to lose data with".
        cursor.execute("PRAGMA synchronous=FULL")
        cursor.close()

    @event.listens_for(engine, "begin")
    def _begin_immediate(conn: Any) -> None:
        conn.exec_driver_sql("BEGIN IMMEDIATE")

    return engine


def make_sessionmaker(engine: Engine) -> sessionmaker[Session]:
    return sessionmaker(engine, expire_on_commit=False)


def newest_first_page(
    session: Session, model: Any, where: list[Any], *, limit: int, offset: int
) -> tuple[list[Any], int]:
    """A page of `model`'s rows matching `where`, newest first (`created_at`, then `id`), and the total."""
    total = session.scalar(select(func.count()).select_from(model).where(*where)) or 0
    order = (model.created_at.desc(), model.id)
    items = session.scalars(select(model).where(*where).order_by(*order).limit(limit).offset(offset)).all()
    return list(items), total


@contextmanager
def transaction(factory: sessionmaker[Session]) -> Iterator[Session]:
    """A session whose work is committed on success and rolled back on any error."""
    with factory() as session, session.begin():
        yield session


# The two lock rules of the workers' chores (service/chores/runner.py says why).
S = TypeVar("S", bound=Select[Any])


def take(session: Session, query: S) -> S:
    """`query` locking what it reads, skipping what another transaction holds (PostgreSQL)."""
    if session.get_bind().dialect.name == "postgresql":
        return query.with_for_update(skip_locked=True)
    return query


def add_counts(session: Session, column: Column[Any], counts: Counter[str]) -> None:
    """`column += n` for each (parent id, n) of `counts`, one parent at a time in id order."""
    table = column.table
    for parent_id, n in sorted(counts.items()):
        session.execute(table.update().where(table.c.id == parent_id).values({column: column + n}))
