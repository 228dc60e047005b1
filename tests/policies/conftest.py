from __future__ import annotations

from datetime import datetime
from typing import Any

from sqlalchemy import text

from service.models import Base
from tests.engines import engine_for


def snapshot(database_url: str) -> dict[str, list[Any]]:
    """Every row of every table, to prove that a refused request changed nothing (compare two
    snapshots of one database: each backend writes its rows its own way).

    PostgreSQL: one statement, each table's rows as `row_to_json` text, which writes every column
    exactly (floats round-trip, bytea in hex, times to the microsecond). A SELECT a table was a
    round trip each, 12 ms a snapshot for the 40-odd tables, taken twice by each of some 300 tests."""
    tables = [t.name for t in Base.metadata.sorted_tables]
    with engine_for(database_url, plain=True).connect() as conn:
        if conn.dialect.name == "postgresql":
            every = ", ".join(f'(SELECT array_agg(row_to_json(t)::text) FROM "{name}" t)' for name in tables)
            row = conn.execute(text(f"SELECT {every}")).one()
            return {name: sorted(rows or []) for name, rows in zip(tables, row, strict=True)}
        return {
            name: sorted(tuple(map(repr, r)) for r in conn.execute(text(f'SELECT * FROM "{name}"')))
            for name in tables
        }


def set_decision_times(
    database_url: str, column: str, times: dict[str, datetime] | datetime, where: str = "1 = 1"
) -> None:
    """Move a time column of decisions: to one time for those matching `where`, or per id.

    Tests close reward windows and age decisions this way rather than waiting for a clock."""
    engine = engine_for(database_url, plain=True)

    def param(at: datetime) -> Any:  # SQLite keeps the text SQLAlchemy writes; PostgreSQL a timestamp
        return at.strftime("%Y-%m-%d %H:%M:%S.%f") if engine.dialect.name == "sqlite" else at

    with engine.begin() as conn:
        if isinstance(times, datetime):
            conn.execute(text(f"UPDATE decisions SET {column} = :t WHERE {where}"), {"t": param(times)})
        else:
            for decision_id, at in times.items():
                conn.execute(
                    text(f"UPDATE decisions SET {column} = :t WHERE id = :id"),
                    {"t": param(at), "id": decision_id},
                )
