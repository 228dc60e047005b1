"""The idempotency keys' SQL: claim a key, store its answer, release it, prune the expired.

Every function runs its own short transaction (the claim and the answer are commits of their
own, apart from the request's write); `hold_in_session` and `prune_expired` are the exceptions:
they run in the session they are given, a route's write (so that the key is marked applied in the
same transaction as the write) or a batch of the workers' chore runner. It imports no web
framework: the workers prune with it.
"""

from __future__ import annotations

import uuid
from dataclasses import dataclass
from datetime import timedelta
from typing import Any, cast

from sqlalchemy import Connection, Engine, Table, delete, select, tuple_, update
from sqlalchemy.dialects.postgresql import insert as pg_insert
from sqlalchemy.dialects.sqlite import insert as sqlite_insert
from sqlalchemy.orm import Session

from service.db import take, utcnow
from service.errors import Conflict
from service.idempotency.fence import TAKEN_OVER, Fence
from service.idempotency.models import IdempotencyKey

keys = cast(Table, IdempotencyKey.__table__)
Headers = list[tuple[bytes, bytes]]


@dataclass(frozen=True, slots=True)
class Claimed:
    """The key is this attempt's: run the request under `fence`."""

    fence: Fence


@dataclass(frozen=True, slots=True)
class Answered:
    """The key's first request was answered: this is the answer, again."""

    status: int
    headers: Headers
    body: bytes


@dataclass(frozen=True, slots=True)
class Mismatch:
    """The key was used for another request (another body, or another route)."""

    request: str


@dataclass(frozen=True, slots=True)
class InFlight:
    """Another attempt holds the key. `applied`: its write committed (its answer is coming, or was
    lost in a crash if the lease is over too)."""

    applied: bool
    lease_over: bool


Claim = Claimed | Answered | Mismatch | InFlight


def claim(
    engine: Engine, *, owner: str, key: str, fingerprint: str, request: str, ttl: timedelta, lease: timedelta
) -> Claim:
    """One transaction: take a new (or expired) key, or say what holds it. An in-flight attempt whose
    lease is over and that wrote nothing is taken over (its late write, if any, is fenced off)."""
    while True:
        with engine.begin() as conn:
            now = utcnow()
            query = select(keys).where(keys.c.owner == owner, keys.c.key == key)
            if conn.dialect.name == "postgresql":
                query = query.with_for_update()
            row = conn.execute(query).mappings().first()
            fence = Fence(owner, key, str(uuid.uuid4()))
            fresh = {
                "fingerprint": fingerprint, "request": request, "token": fence.token,
                "locked_until": now + lease, "applied_at": None, "status": None, "headers": None,
                "body": None, "created_at": now, "expires_at": now + ttl,
            }  # fmt: skip
            if row is None:
                if _insert_new(conn, {"owner": owner, "key": key, **fresh}):
                    return Claimed(fence)
                continue  # another process inserted it meanwhile (PostgreSQL): read it
            where = (keys.c.owner == owner, keys.c.key == key, keys.c.token == row["token"])
            if row["expires_at"] <= now:  # expired, not pruned yet: as good as absent
                conn.execute(update(keys).where(*where).values(**fresh))
                return Claimed(fence)
            if row["fingerprint"] != fingerprint:
                return Mismatch(row["request"])
            if row["status"] is not None:
                headers = [(k.encode("latin-1"), v.encode("latin-1")) for k, v in row["headers"] or []]
                return Answered(row["status"], headers, bytes(row["body"] or b""))
            lease_over = row["locked_until"] <= now
            if lease_over and row["applied_at"] is None:
                conn.execute(update(keys).where(*where).values(token=fence.token, locked_until=now + lease))
                return Claimed(fence)
            return InFlight(applied=row["applied_at"] is not None, lease_over=lease_over)


def _insert_new(conn: Connection, values: dict[str, Any]) -> bool:
    insert = pg_insert if conn.dialect.name == "postgresql" else sqlite_insert
    statement = insert(keys).values(**values).on_conflict_do_nothing(index_elements=["owner", "key"])
    return bool(conn.execute(statement).rowcount)


def store_answer(engine: Engine, fence: Fence, status: int, headers: Headers, body: bytes) -> bool:
    """Keep the answer of the attempt that holds the key; False if a retry took it over."""
    stored = [[k.decode("latin-1"), v.decode("latin-1")] for k, v in headers]
    with engine.begin() as conn:
        done = conn.execute(
            update(keys).where(*_held(fence)).values(status=status, headers=stored, body=body)
        )
    return bool(done.rowcount)


def renew(engine: Engine, fence: Fence, lease: timedelta) -> bool:
    """The attempt is alive: extend its hold on the key by `lease` from now; False if it no longer
    holds it (taken over) or its answer is kept already."""
    with engine.begin() as conn:
        done = conn.execute(
            update(keys).where(*_held(fence), keys.c.status.is_(None)).values(locked_until=utcnow() + lease)
        )
    return bool(done.rowcount)


def release(engine: Engine, fence: Fence) -> None:
    """The attempt ends with no answer to keep (5xx, 408, 429, or an error): a key whose write did
    not commit is deleted (a retry runs afresh); one whose write did is left to say so (409)."""
    with engine.begin() as conn:
        conn.execute(delete(keys).where(*_held(fence), keys.c.applied_at.is_(None)))
        conn.execute(update(keys).where(*_held(fence)).values(locked_until=utcnow()))


def hold_in_session(session: Session, fence: Fence) -> None:
    """In the transaction of a route's write: mark the key applied, if this attempt still holds it;
    else refuse the write (409, rolled back), since a retry runs it instead."""
    done = session.execute(update(keys).where(*_held(fence)).values(applied_at=utcnow()))
    if not done.rowcount:  # type: ignore[attr-defined]
        raise Conflict(TAKEN_OVER)


def _held(fence: Fence) -> tuple[Any, ...]:
    return (keys.c.owner == fence.owner, keys.c.key == fence.key, keys.c.token == fence.token)


def prune_expired(session: Session, batch: int) -> int:
    """Delete up to `batch` keys past their time (a sweep of the workers' idempotency chore). A key
    a claim holds is skipped, and re-checked at the delete: a claim may just have renewed it."""
    now = utcnow()
    oldest = select(keys.c.owner, keys.c.key).where(keys.c.expires_at <= now).order_by(keys.c.expires_at)
    found = [tuple(row) for row in session.execute(take(session, oldest.limit(batch))).all()]
    if not found:
        return 0
    done = session.execute(
        delete(keys).where(tuple_(keys.c.owner, keys.c.key).in_(found), keys.c.expires_at <= now)
    )
    return int(done.rowcount)  # type: ignore[attr-defined]
