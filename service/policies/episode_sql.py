"""The writer's statements on episodes, on the DB-API cursor of its transaction (as repository.py's).

Lock order, the same in every transaction that touches an episode (so that none deadlocks on
PostgreSQL): its decisions, then the episode row, then the policy row, then (an end completing an
update) the policy's other ended episodes. On SQLite the single writer serialises everything.
"""

from __future__ import annotations

from typing import Any

import orjson

from service.policies.repository import stored_time
from service.writes.sql import WriteSql

WRITTEN = (
    "status", "steps", "reward_to_go", "gamma", "baseline", "total_reward", "update_version",
    "last_activity_at", "ended_at",
)  # fmt: skip
"""The columns the writer changes."""
EPISODE_COLUMNS = ", ".join(("id", "policy_id", *WRITTEN, "metadata", "created_at"))


def _episodes(sql: WriteSql) -> list[dict[str, Any]]:
    out = sql.rows()
    for row in out:
        if isinstance(row["metadata"], str):
            row["metadata"] = orjson.loads(row["metadata"])
        row["created_at"] = stored_time(row["created_at"])
        row["last_activity_at"] = stored_time(row["last_activity_at"])
        row["ended_at"] = None if row["ended_at"] is None else stored_time(row["ended_at"])
        row["reward_to_go"] = None if row["reward_to_go"] is None else bool(row["reward_to_go"])
    return out


def load_episodes(sql: WriteSql, episode_ids: list[str]) -> dict[str, dict[str, Any]]:
    """Episode rows by id, locked on PostgreSQL (in id order)."""
    ids = sorted(set(episode_ids))
    lock = " ORDER BY id FOR UPDATE" if sql.postgres else ""
    sql.cursor.execute(
        f"SELECT {EPISODE_COLUMNS} FROM episodes WHERE id IN ({_marks(sql, len(ids))}){lock}", ids
    )
    return {row["id"]: row for row in _episodes(sql)}


def ended_episodes(sql: WriteSql, policy_id: str) -> list[dict[str, Any]]:
    """The policy's ended episodes waiting for their update, oldest end first, locked (PostgreSQL)."""
    lock = " FOR UPDATE" if sql.postgres else ""
    sql.cursor.execute(
        f"SELECT {EPISODE_COLUMNS} FROM episodes WHERE policy_id = {sql.mark} AND status = 'ended' "
        f"ORDER BY ended_at, id{lock}",
        (policy_id,),
    )
    return _episodes(sql)


def write_episodes(sql: WriteSql, rows: list[dict[str, Any]]) -> None:
    """Each changed episode's columns (all of them but its id and policy)."""
    if not rows:
        return
    m = sql.mark
    sets = ", ".join(f"{column} = {m}" for column in WRITTEN)
    times = ("last_activity_at", "ended_at")
    sql.cursor.executemany(
        f"UPDATE episodes SET {sets} WHERE id = {m}",
        [
            (
                *(sql.time_param(row[c]) if c in times and row[c] is not None else row[c] for c in WRITTEN),
                row["id"],
            )
            for row in rows
        ],
    )


def _marks(sql: WriteSql, n: int) -> str:
    return ", ".join([sql.mark] * n)
