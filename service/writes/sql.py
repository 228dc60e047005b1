"""The writer's statements, run on the driver's cursor: what every kind of write shares.

The write path runs hand-written statements on the DB-API cursor: it is the hot path, and
SQLAlchemy's per-statement work there cost more than the database. A feature's own statements take
a `WriteSql` (service/policies/repository.py, service/personalizer/ranks.py); the ones here are
the parameters' dialect and the Idempotency-Key's fence (service.idempotency.fence), which the
writer marks in the transaction of a keyed request's write.
"""

from __future__ import annotations

from datetime import datetime
from typing import Any

import orjson


class WriteSql:
    """A DB-API cursor in the dialect of its connection, inside an open transaction.

    `kept` is what a feature keeps between the transactions of one connection (the policies keep
    the large arrays of the rows they read and wrote, service/policies/writes.py): it lives as long
    as the connection, and the writer empties it whenever a transaction fails, so that it only ever
    holds what committed transactions read or wrote. A feature must check each entry against the
    row it reads (another connection may have changed the row since). Without a connection of the
    writer (a chore's transaction), it is a fresh dict."""

    def __init__(self, cursor: Any, *, postgres: bool, kept: dict[str, Any] | None = None) -> None:
        self.cursor = cursor
        self.postgres = postgres
        self.mark = "%s" if postgres else "?"
        self.kept: dict[str, Any] = {} if kept is None else kept

    def marks(self, n: int) -> str:
        """`n` parameter marks, separated by commas (an IN list)."""
        return ", ".join([self.mark] * n)

    def rows(self) -> list[dict[str, Any]]:
        rows = self.cursor.fetchall()  # first: in psycopg's pipeline mode, the fetch brings the description
        names = [d[0] for d in self.cursor.description]
        return [dict(zip(names, row, strict=True)) for row in rows]

    def json_param(self, value: Any) -> str:
        return orjson.dumps(value).decode()

    def time_param(self, value: datetime) -> Any:
        # SQLAlchemy stores SQLite datetimes as this text; PostgreSQL takes the aware datetime.
        return value if self.postgres else value.strftime("%Y-%m-%d %H:%M:%S.%f")

    def hold_key(self, owner: str, key: str, token: str, now: datetime) -> bool:
        """Mark an Idempotency-Key applied in this transaction, if the attempt `token` still holds it
        (service.idempotency.fence); False if a retry took it over."""
        m = self.mark
        self.cursor.execute(
            f"UPDATE idempotency_keys SET applied_at = {m} WHERE owner = {m} AND key = {m} AND token = {m} "
            "RETURNING key",  # the row read back: a rowcount is not known yet in psycopg's pipeline mode
            (self.time_param(now), owner, key, token),
        )
        return self.cursor.fetchone() is not None

    def unhold_key(self, owner: str, key: str, token: str) -> None:
        """The attempt's write was refused (a domain error): nothing of it commits, so neither does
        the mark."""
        m = self.mark
        self.cursor.execute(
            f"UPDATE idempotency_keys SET applied_at = NULL WHERE owner = {m} AND key = {m} AND token = {m}",
            (owner, key, token),
        )
