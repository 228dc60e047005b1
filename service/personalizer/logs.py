"""The loop's log of rank events: its date range, its deletion, apprentice agreement, retention.

* `GET logs/properties`: `dateRange {from, to}`, the first and last kept event's rank time (both
  null when the log is empty).
* `DELETE logs`: every event of the loop, including those still waiting for their reward. The
  usual reason to delete a log is to forget what it holds, and an open event holds the same
  context and actions as a closed one; a reward sent for a deleted event then gets 404. What theta
  learned stays (`DELETE model` forgets that); evaluations already computed stay.
* Apprentice agreement (`GET apprentice`, this service's own: Personalizer showed it only in its
  portal): of the events served in Apprentice mode, how many had the policy's own first choice
  equal to the baseline that was served (`personalizer_events.policy_choice`).
* Retention (a chore of the worker processes): an event ranked more than `logRetentionDays` ago is
  deleted once it is closed (learned from, or never activated, so it has no reward window); an
  event whose window is open, or whose window closed but whose default reward a worker has not
  applied yet, is kept until it is closed. `-1` keeps every event.
"""

from __future__ import annotations

from datetime import datetime, timedelta
from typing import Any

from sqlalchemy import Engine, and_, case, delete, func, or_, select
from sqlalchemy.orm import Session

from service.config import Settings
from service.db import iso_z, make_sessionmaker, transaction, utcnow
from service.personalizer.learning import APPRENTICE
from service.personalizer.models import PersonalizerEvent, PersonalizerLoop
from service.personalizer.service import Personalizer

RETENTION_BATCH = 5_000
"""Events deleted per statement by the retention chore (one short transaction each)."""


def log_properties(loops: Personalizer, owner: str) -> dict[str, Any]:
    loop_id = loops.loop(owner).id
    with transaction(loops.sessions) as session:
        first, last = session.execute(
            select(func.min(PersonalizerEvent.created_at), func.max(PersonalizerEvent.created_at)).where(
                PersonalizerEvent.loop_id == loop_id
            )
        ).one()
    return {"dateRange": {"from": iso_z(first), "to": iso_z(last)}}


def delete_logs(loops: Personalizer, owner: str) -> int:
    """Deletes every event of the owner's loop; the number deleted."""
    loop_id = loops.loop(owner).id
    with transaction(loops.sessions) as session:
        result = session.execute(delete(PersonalizerEvent).where(PersonalizerEvent.loop_id == loop_id))
    return int(getattr(result, "rowcount", 0) or 0)


def apprentice_agreement(
    loops: Personalizer, owner: str, since: datetime | None = None, until: datetime | None = None
) -> dict[str, Any]:
    """Agreement of the policy with the baseline over the kept Apprentice events in [since, until)."""
    loop = loops.loop(owner)
    e = PersonalizerEvent
    where = [e.loop_id == loop.id, e.learning_mode == APPRENTICE]
    if since is not None:
        where.append(e.created_at >= since)
    if until is not None:
        where.append(e.created_at < until)
    with transaction(loops.sessions) as session:
        events, agreed, rewarded, reward_sum = session.execute(
            select(
                func.count(),
                func.coalesce(func.sum(case((e.policy_choice == e.chosen, 1), else_=0)), 0),
                func.count(e.applied_reward),
                # SUM over no rewarded event is NULL: 0 instead, so the mean below is None only by `rewarded`
                func.coalesce(func.sum(e.applied_reward), 0.0),
            ).where(*where)
        ).one()
    return {
        "learningMode": loop.learning_mode,
        "events": int(events),
        "agreements": int(agreed),
        "agreementRate": int(agreed) / int(events) if events else None,
        "rewardedEvents": int(rewarded),
        "baselineAverageReward": float(reward_sum) / int(rewarded) if rewarded else None,
    }


def loops_by_owner(session: Session) -> dict[str, str]:
    """Each API key's loop id (`pgs keys list`); the anonymous loop has no key."""
    rows = session.execute(select(PersonalizerLoop.owner, PersonalizerLoop.id)).all()
    return {owner: loop_id for owner, loop_id in rows if owner}


def delete_expired_events(engine: Engine, *, now: datetime | None = None, limit: int | None = None) -> int:
    """One pass over the loops: deletes up to `limit` closed events per loop that are older than the
    loop's `logRetentionDays`, in one transaction per loop; the number deleted."""
    sessions = make_sessionmaker(engine)
    now = now or utcnow()
    limit = RETENTION_BATCH if limit is None else limit
    with transaction(sessions) as session:
        kept = list(
            session.execute(
                select(PersonalizerLoop.id, PersonalizerLoop.log_retention_days).where(
                    PersonalizerLoop.log_retention_days > 0
                )
            ).all()
        )
    total = 0
    e = PersonalizerEvent
    for loop_id, days in kept:
        cutoff = now - timedelta(days=int(days))
        expired = (
            select(e.event_id)
            .where(
                e.loop_id == loop_id,
                e.created_at < cutoff,
                # closed: learned from, or never activated (no reward window, no reward to wait for)
                or_(e.applied_at.is_not(None), and_(e.activated_at.is_(None), e.applied_at.is_(None))),
            )
            .order_by(e.created_at)
            .limit(limit)
        )
        with transaction(sessions) as session:
            ids = list(session.scalars(expired))
            if ids:
                session.execute(delete(e).where(e.loop_id == loop_id, e.event_id.in_(ids)))
        total += len(ids)
    return total


def personalizer_retention_chore(engine: Engine, settings: Settings) -> int:
    """The worker's chore: passes until no loop has an expired closed event left."""
    total = 0
    while (deleted := delete_expired_events(engine)) > 0:
        total += deleted
    return total
