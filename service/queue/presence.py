"""Each worker's row in `workers`: written at start, on every heartbeat, removed at a clean stop.

It is what /metrics reports as worker heartbeats. Only its own worker writes a row, so the
update-then-insert below never races with another writer of the same row.
"""

from __future__ import annotations

from datetime import timedelta

from sqlalchemy import Connection, delete, insert, update

from service.db import utcnow
from service.queue.tables import workers

FORGET_AFTER = timedelta(days=1)  # rows of workers that died without removing them


def register(conn: Connection, name: str) -> None:
    now = utcnow()
    conn.execute(delete(workers).where(workers.c.heartbeat_at < now - FORGET_AFTER))
    conn.execute(delete(workers).where(workers.c.name == name))
    conn.execute(insert(workers).values(name=name, started_at=now, heartbeat_at=now, jobs_done=0))


def beat(conn: Connection, name: str, *, job_id: str | None, jobs_done: int) -> None:
    values = {"heartbeat_at": utcnow(), "current_job_id": job_id, "jobs_done": jobs_done}
    if conn.execute(update(workers).where(workers.c.name == name).values(**values)).rowcount == 0:
        conn.execute(insert(workers).values(name=name, started_at=utcnow(), **values))


def unregister(conn: Connection, name: str) -> None:
    conn.execute(delete(workers).where(workers.c.name == name))
