"""SQL of the Personalizer loops: the statements of the loop's operations, each a function that
takes the caller's session and returns rows or values. The callers (service.py and the modules of
each endpoint's logic) hold the transaction and the lock order: a function that locks says so.

The rank path is the exception: ranks.py writes on the shared writer's cursor (service/writes) with
hand-written statements, which multislot/ranks.py uses for its own table too; they stay there.
"""

from __future__ import annotations

from collections.abc import Sequence
from datetime import datetime
from typing import Any, TypeVar

from sqlalchemy import Row, String, Text, and_, bindparam, case, cast, delete, func, or_, select, type_coerce
from sqlalchemy.dialects.postgresql import insert as pg_insert
from sqlalchemy.dialects.sqlite import insert as sqlite_insert
from sqlalchemy.orm import Session, defer, undefer

from service.db import take, utcnow
from service.personalizer.evaluation_models import PersonalizerEvaluation
from service.personalizer.models import PersonalizerEvent, PersonalizerLoop, PersonalizerSlotEvent
from service.rollout.interface import Challenger, LoopRollout

DueEvent = TypeVar("DueEvent", PersonalizerEvent, PersonalizerSlotEvent)
LogEvent = type[PersonalizerEvent] | type[PersonalizerSlotEvent]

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

_LOCK_EVENT: dict[LogEvent, Any] = {
    model: select(model)
    .where(model.loop_id == bindparam("loop_id"), model.event_id == bindparam("event_id"))
    .with_for_update()
    for model in (PersonalizerEvent, PersonalizerSlotEvent)
}  # built once: every reward and activation runs one


def lock_event(session: Session, model: type[DueEvent], loop_id: str, event_id: str) -> DueEvent | None:
    """The loop's event of `model` (a rank event, or a multi-slot one), locked (`FOR UPDATE`: before
    its loop's lock); None when none."""
    return session.scalars(_LOCK_EVENT[model], {"loop_id": loop_id, "event_id": event_id}).one_or_none()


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


def loop_version(session: Session, loop_id: str) -> int | None:
    """The loop's version (its champion's), read alone."""
    return session.scalar(select(PersonalizerLoop.version).where(PersonalizerLoop.id == loop_id))


def auto_optimization(session: Session, loop_id: str) -> bool | None:
    """The loop's `isAutoOptimizationEnabled`, read alone (not the blobs)."""
    return session.scalar(select(PersonalizerLoop.auto_optimization).where(PersonalizerLoop.id == loop_id))


def learned_events_after(
    session: Session, loop_id: str, cursor: tuple[datetime | None, str | None], until: datetime, limit: int
) -> Sequence[Any]:
    """At most `limit` learned-from rank events of the loop after `cursor` in (applied_at, event_id)
    order, applied by `until`: the columns a challenger's scoring reads."""
    e = PersonalizerEvent
    after, last = cursor
    columns = (e.event_id, e.applied_at, e.context, e.actions, e.excluded, e.chosen, e.probability,
               e.learning_mode, e.applied_reward)  # fmt: skip
    learned = (e.applied_at.is_not(None), e.applied_at <= until, e.applied_reward.is_not(None))
    # `loop_id || ''`: not the loop's index (loop_id, created_at), through which SQLite read the
    # loop's whole log each sweep, but the one on applied_at (ix_personalizer_events_open), which
    # reads only what was applied since the cursor, every loop's.
    query = select(*columns).where((e.loop_id + "") == loop_id, *learned)
    if after is not None:  # the keyset, with its time as the index range's lower bound
        query = query.where(e.applied_at >= after, or_(e.applied_at > after, e.event_id > (last or "")))
    return session.execute(query.order_by(e.applied_at, e.event_id).limit(limit)).all()


def learned_slot_events_after(
    session: Session, loop_id: str, cursor: tuple[datetime | None, str | None], until: datetime, limit: int
) -> Sequence[Any]:
    """At most `limit` learned-from multi-slot events of the loop after `cursor` in (applied_at,
    event_id) order, applied by `until`: the columns a challenger's scoring reads."""
    e = PersonalizerSlotEvent
    after, last = cursor
    columns = (e.event_id, e.applied_at, e.context, e.actions, e.slots, e.rewards, e.learning_mode)
    # `loop_id || ''`: the index on applied_at, as `learned_events_after` says why.
    query = select(*columns).where(
        (e.loop_id + "") == loop_id, e.applied_at.is_not(None), e.applied_at <= until
    )
    if after is not None:
        query = query.where(e.applied_at >= after, or_(e.applied_at > after, e.event_id > (last or "")))
    return session.execute(query.order_by(e.applied_at, e.event_id).limit(limit)).all()


# --- the log (both tables of rank events) --------------------------------------------------------


def created_range(session: Session, model: LogEvent, loop_id: str) -> tuple[datetime | None, datetime | None]:
    """The rank times of the loop's first and last event in `model` (both None: it has none)."""
    first, last = session.execute(
        select(func.min(model.created_at), func.max(model.created_at)).where(model.loop_id == loop_id)
    ).one()
    return first, last


def delete_loop_events(session: Session, model: LogEvent, loop_id: str) -> int:
    """DELETE every event of the loop in `model`; the number deleted."""
    result = session.execute(delete(model).where(model.loop_id == loop_id))
    return int(getattr(result, "rowcount", 0) or 0)


def agreement_counts(
    session: Session, loop_id: str, mode: str, *, since: datetime | None, until: datetime | None
) -> tuple[int, int, int, float]:
    """Of the loop's rank events served in learning mode `mode` in [since, until): how many, how
    many had the policy's own choice equal to the one served, how many were rewarded, and the sum
    of their rewards."""
    e = PersonalizerEvent
    where = [e.loop_id == loop_id, e.learning_mode == mode]
    if since is not None:
        where.append(e.created_at >= since)
    if until is not None:
        where.append(e.created_at < until)
    events, agreed, rewarded, reward_sum = session.execute(
        select(
            func.count(),
            func.coalesce(func.sum(case((e.policy_choice == e.chosen, 1), else_=0)), 0),
            func.count(e.applied_reward),
            # SUM over no rewarded event is NULL: 0 instead, so the mean is None only by `rewarded`
            func.coalesce(func.sum(e.applied_reward), 0.0),
        ).where(*where)
    ).one()
    return int(events), int(agreed), int(rewarded), float(reward_sum)


def owners_and_loops(session: Session) -> Sequence[Row[str, str]]:
    """(owner, loop id) of every loop."""
    return session.execute(select(PersonalizerLoop.owner, PersonalizerLoop.id)).all()


def loops_with_retention(session: Session) -> Sequence[Row[str, int]]:
    """(loop id, logRetentionDays) of the loops that delete old events (days > 0), by id."""
    return session.execute(
        select(PersonalizerLoop.id, PersonalizerLoop.log_retention_days)
        .where(PersonalizerLoop.log_retention_days > 0)
        .order_by(PersonalizerLoop.id)
    ).all()


def take_closed_events(
    session: Session, model: LogEvent, loop_id: str, *, before: datetime, limit: int
) -> list[str]:
    """The ids of up to `limit` of the loop's closed events in `model` ranked before `before`,
    oldest first, locked and skipped as `take` says."""
    expired = (
        select(model.event_id)
        .where(
            model.loop_id == loop_id,
            model.created_at < before,
            # closed: learned from, or never activated (no reward window, no reward to wait for)
            or_(
                model.applied_at.is_not(None), and_(model.activated_at.is_(None), model.applied_at.is_(None))
            ),
        )
        .order_by(model.created_at)
        .limit(limit)
    )
    return list(session.scalars(take(session, expired)))


def delete_events(session: Session, model: LogEvent, loop_id: str, ids: list[str]) -> None:
    """DELETE the loop's events `ids` in `model`."""
    session.execute(delete(model).where(model.loop_id == loop_id, model.event_id.in_(ids)))


# --- evaluations (evaluation_models.py) and the log they read ------------------------------------


def find_evaluation(session: Session, loop_id: str, evaluation_id: str) -> PersonalizerEvaluation | None:
    return session.scalars(
        select(PersonalizerEvaluation).where(
            PersonalizerEvaluation.loop_id == loop_id, PersonalizerEvaluation.evaluation_id == evaluation_id
        )
    ).one_or_none()


def evaluation_of_job(session: Session, job_id: str) -> PersonalizerEvaluation | None:
    """The evaluation that job `job_id` computes (its row id is the job's); None: deleted."""
    return session.get(PersonalizerEvaluation, job_id)


def evaluations_of(session: Session, loop_id: str) -> list[PersonalizerEvaluation]:
    """The loop's evaluations, newest first."""
    return list(
        session.scalars(
            select(PersonalizerEvaluation)
            .where(PersonalizerEvaluation.loop_id == loop_id)
            .order_by(PersonalizerEvaluation.created_at.desc(), PersonalizerEvaluation.id)
        )
    )


_e = PersonalizerEvent
# created_at untyped: SQLite's text of the UTC time (numpy parses a chunk of them at once, 40x
# cheaper than SQLAlchemy's parse of each row), PostgreSQL's driver's datetime.
EVENT_LOG_COLUMNS = (
    type_coerce(_e.created_at, String).label("created_at"),
    *(cast(c, Text) for c in (_e.context, _e.actions, _e.excluded, _e.ranking)),
    _e.chosen, _e.probability, _e.applied_reward, _e.event_id,
)  # fmt: skip
"""What an offline evaluation reads of a rank event (offline.py's LoggedRow)."""
_s = PersonalizerSlotEvent
SLOT_LOG_COLUMNS = (_s.created_at, _s.context, _s.actions, _s.slots, _s.rewards, _s.event_id)
"""What an offline evaluation reads of a multi-slot rank event (their JSON parsed by the columns' type)."""


def log_chunk(
    session: Session,
    table: LogEvent,
    columns: Sequence[Any],
    where: Sequence[Any],
    window: tuple[str, datetime, datetime, datetime],
    after: tuple[datetime, str] | None,
    limit: int,
) -> Sequence[Row[Any]]:
    """The `columns` of at most `limit` of the loop's rows of `table` (also matching `where`) ranked
    in the window and learned from by the time given, oldest first, after the keyset `after`
    (created_at, event_id): `window` is (loop id, start, end, learned by). Core rows: no ORM
    bookkeeping per row."""
    e = table
    loop_id, start, end, rewarded_before = window
    query = (
        select(*columns)
        .where(
            e.loop_id == loop_id,
            e.created_at < end,
            e.applied_at.is_not(None),
            e.applied_at <= rewarded_before,
            *where,
        )
        .order_by(e.created_at, e.event_id)
        .limit(limit)
    )
    if after is None:
        query = query.where(e.created_at >= start)
    else:  # the keyset, column by column (each bound takes its column's type); its time is the
        # statement's only lower bound on created_at, so the index range starts there: with the
        # window's start beside it, SQLite ranged from the start and every chunk scanned the
        # index entries of the chunks before it (0.38 s a chunk 900,000 events in).
        query = query.where(e.created_at >= after[0], or_(e.created_at > after[0], e.event_id > after[1]))
    return session.connection().execute(query).all()


# --- challengers (service/rollout's `challengers`, a loop's) --------------------------------------


def count_active_challengers(session: Session, loop_id: str) -> int | None:
    return session.scalar(
        select(func.count())
        .select_from(Challenger)
        .where(Challenger.loop_id == loop_id, Challenger.status == "active")
    )


def challenger(
    session: Session, loop_id: str, challenger_id: str, *, lock: bool = False
) -> Challenger | None:
    """The loop's challenger `challenger_id`; with `lock`, locked (`FOR UPDATE`). None: it has none."""
    query = select(Challenger).where(Challenger.id == challenger_id, Challenger.loop_id == loop_id)
    if lock:
        query = query.with_for_update()
    return session.scalars(query).one_or_none()


def active_challengers(session: Session, loop_id: str) -> Sequence[Challenger]:
    """The loop's active challengers, oldest first."""
    return session.scalars(
        select(Challenger)
        .where(Challenger.loop_id == loop_id, Challenger.status == "active")
        .order_by(Challenger.created_at, Challenger.id)
    ).all()


def take_active_challengers(session: Session) -> Sequence[Challenger]:
    """Every loop's active challengers by id, locked and skipped as `take` says (the chore's)."""
    return session.scalars(
        take(
            session,
            select(Challenger)
            .where(Challenger.status == "active", Challenger.loop_id.is_not(None))
            .order_by(Challenger.id),
        )
    ).all()


def challengers_of(session: Session, loop_id: str, challenger_id: str | None = None) -> Sequence[Challenger]:
    """The loop's challengers, active or promoted (or only `challenger_id`), oldest first."""
    query = select(Challenger).where(Challenger.loop_id == loop_id)
    if challenger_id is not None:
        query = query.where(Challenger.id == challenger_id)
    return session.scalars(query.order_by(Challenger.created_at, Challenger.id)).all()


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


def take_armed_rollout_rows(session: Session) -> Sequence[LoopRollout]:
    """The rollout rows whose guard is armed, by loop id, locked and skipped as `take` says."""
    armed = (LoopRollout.guard_bound.is_not(None), LoopRollout.guard_window.is_not(None))
    return session.scalars(
        take(session, select(LoopRollout).where(*armed).order_by(LoopRollout.loop_id))
    ).all()
