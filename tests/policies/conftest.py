from __future__ import annotations

from datetime import datetime
from typing import Any

from sqlalchemy import text

from service.models import Base
from tests.engines import engine_for


def snapshot(database_url: str) -> dict[str, list[tuple[Any, ...]]]:
    """Every row of every table, to prove that a refused request changed nothing."""
    with engine_for(database_url, plain=True).connect() as conn:
        return {
            t.name: sorted(tuple(map(repr, r)) for r in conn.execute(text(f'SELECT * FROM "{t.name}"')))
            for t in Base.metadata.sorted_tables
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
