"""SQL of the Personalizer loops: the statements of the loop's operations, each a function that
takes the caller's session and returns rows or values. The callers (service.py and the modules of
each endpoint's logic) hold the transaction and the lock order: a function that locks says so.

The rank paths (ranks.py, fast_rank.py, multislot/ranks.py) write on the shared writer's cursor
(service/writes), and the offline evaluation reads the log in chunks of its own (offline*.py):
their statements stay beside them.
"""

from __future__ import annotations

from datetime import datetime
from typing import Any, TypeVar

from sqlalchemy import bindparam, func, select
from sqlalchemy.dialects.postgresql import insert as pg_insert
from sqlalchemy.dialects.sqlite import insert as sqlite_insert
from sqlalchemy.orm import Session, defer, undefer

from service.db import take, utcnow
from service.personalizer.models import PersonalizerEvent, PersonalizerLoop, PersonalizerSlotEvent
from service.rollout.interface import LoopRollout

DueEvent = TypeVar("DueEvent", PersonalizerEvent, PersonalizerSlotEvent)

# --- loops ---------------------------------------------------------------------------------------

# The statements of a reward, built once (with bound parameters): building a select with its
# options and computing its cache key took 90-170 us of CPU a statement, each time (measured at
# load 13), a tenth of a reward's work on the database.
_BLOBS = (PersonalizerLoop.theta, PersonalizerLoop.learner_state)
_FIND_LOOP = (
    select(PersonalizerLoop)
    .where(PersonalizerLoop.owner == bindparam("owner"))
    .options(*(defer(b) for b in _BLOBS))
)
_LOCK_LOOP = {
    arrays: select(PersonalizerLoop)
    .where(PersonalizerLoop.id == bindparam("loop_id"))
    .options(*(undefer(b) if arrays else defer(b) for b in _BLOBS))
    # NO KEY UPDATE on PostgreSQL: excludes the other updaters, not the inserts of events that
    # reference the loop (the writer's batches of ranks, which read it without a lock).
    .with_for_update(key_share=True)
    .execution_options(populate_existing=True)
    for arrays in (False, True)
}


def find_loop(session: Session, owner: str) -> PersonalizerLoop | None:
    """The owner's loop without its blobs (theta and the learner's state), not locked."""
    return session.scalars(_FIND_LOOP, {"owner": owner}).one_or_none()


def lock_loop(session: Session, loop_id: str, *, arrays: bool = False) -> PersonalizerLoop:
    """The loop, locked for an update, read afresh; with `arrays`, its theta and learner state too
    (an update's, in the same statement)."""
    return session.scalars(_LOCK_LOOP[arrays], {"loop_id": loop_id}).one()


def read_loop(session: Session, loop_id: str) -> PersonalizerLoop:
    """The loop, not locked (its deferred columns load when read)."""
    return session.scalars(select(PersonalizerLoop).where(PersonalizerLoop.id == loop_id)).one()


def lock_loop_fully(session: Session, loop_id: str) -> PersonalizerLoop:
    """The loop, locked for writing and read afresh: `FOR UPDATE` on PostgreSQL, the full row lock
    that a model's import and reset take (SQLite's writer lock is the transaction's)."""
    query = (
        select(PersonalizerLoop)
        .where(PersonalizerLoop.id == loop_id)
        .with_for_update()
        .execution_options(populate_existing=True)
    )
    return session.scalars(query).one()


# --- rank events ---------------------------------------------------------------------------------

_LOCK_EVENT = (
    select(PersonalizerEvent)
    .where(
        PersonalizerEvent.loop_id == bindparam("loop_id"), PersonalizerEvent.event_id == bindparam("event_id")
    )
    .with_for_update()
)


def lock_event(session: Session, loop_id: str, event_id: str) -> PersonalizerEvent | None:
    """The loop's rank event, locked (`FOR UPDATE`: before its loop's lock); None when none."""
    return session.scalars(_LOCK_EVENT, {"loop_id": loop_id, "event_id": event_id}).one_or_none()


def last_applied_at(session: Session, loop_id: str, *, since: datetime) -> datetime | None:
    """When the loop's last rank event applied since `since` was applied (None: none was)."""
    return session.scalar(
        select(func.max(PersonalizerEvent.applied_at)).where(
            PersonalizerEvent.loop_id == loop_id, PersonalizerEvent.applied_at >= since
        )
    )


def due_events(session: Session, model: type[DueEvent], batch: int, now: datetime | None) -> list[DueEvent]:
    """Up to `batch` events of `model` whose reward window closed by `now`, oldest first, locked and
    skipped as `take` says (PostgreSQL's `FOR UPDATE SKIP LOCKED`)."""
    due_now = select(model).where(model.applied_at.is_(None), model.due_at <= (now or utcnow()))
    return list(session.scalars(take(session, due_now.order_by(model.due_at).limit(batch))))


# --- the loop's rollout row (service/rollout's `loop_rollouts`) ----------------------------------


def rollout_row(session: Session, loop_id: str) -> LoopRollout | None:
    """The loop's rollout row, not locked (None: it has none)."""
    return session.get(LoopRollout, loop_id)


def insert_rollout_row(session: Session, values: dict[str, Any]) -> None:
    """INSERT the row `values` unless the loop has one already: on a conflict it does nothing, so
    two requests or workers making it at once never collide."""
    insert = pg_insert if session.get_bind().dialect.name == "postgresql" else sqlite_insert
    session.execute(insert(LoopRollout).values(**values).on_conflict_do_nothing(index_elements=["loop_id"]))


def lock_rollout_row(session: Session, loop_id: str) -> LoopRollout | None:
    """The loop's rollout row read afresh and locked (`FOR UPDATE`; None: it has none)."""
    query = select(LoopRollout).where(LoopRollout.loop_id == loop_id).with_for_update()
    return session.scalars(query.execution_options(populate_existing=True)).one_or_none()
