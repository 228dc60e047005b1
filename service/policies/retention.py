"""Retention: the workers delete closed decisions older than `PGS_DECISION_RETENTION_DAYS`.

Closed means nothing can happen to the decision any more: rewarded (by a client or by default),
or past its reward window with no default reward to come; a step of an episode, once its episode's
update is made or the episode was abandoned (an ended episode waiting for the others of its update
keeps its steps, whose states the update needs). A decision still waiting for its
reward (no window, a window still open, or not activated yet) is never deleted, however old.
Deleting takes the decision's state, mask and actions; its reward stays in `reward_log`, and
`policies.pruned_decisions` counts the deleted, so a policy's reward history and counts read the
same before and after. It is a sweep of the workers' retention chore
(service/chores/schedule.py): at most `PGS_RETENTION_BATCH` decisions a transaction, taken with
SKIP LOCKED on PostgreSQL (a reward in flight is left alone), the counts in policy id order.
"""

from __future__ import annotations

from collections import Counter
from datetime import datetime, timedelta
from typing import cast

from sqlalchemy import Table, and_, delete, or_, select
from sqlalchemy.orm import Session

from service.db import add_counts, take, utcnow
from service.policies.models import Decision, Episode, Policy

decisions = cast(Table, Decision.__table__)
episodes = cast(Table, Episode.__table__)
policies = cast(Table, Policy.__table__)


def closed_decisions(
    session: Session, *, older_than: datetime, now: datetime, limit: int
) -> list[tuple[str, str]]:
    """(id, policy id) of up to `limit` closed decisions created before `older_than`, taken."""
    episode_closed = (
        select(episodes.c.id)
        .where(episodes.c.id == decisions.c.episode_id, episodes.c.status.in_(("applied", "abandoned")))
        .exists()
    )
    rewarded = (
        select(decisions.c.id, decisions.c.policy_id)
        .where(
            decisions.c.created_at < older_than,
            or_(
                and_(decisions.c.episode_id.is_(None), decisions.c.reward.is_not(None)),
                and_(decisions.c.episode_id.is_not(None), episode_closed),
            ),
        )
        .order_by(decisions.c.created_at)  # ix_decisions_created_at: no scan when nothing is old
        .limit(limit)
    )
    found = [(str(i), str(p)) for i, p in session.execute(take(session, rewarded)).all()]
    windows = session.execute(
        select(policies.c.id, policies.c.reward_wait_seconds).where(
            policies.c.default_reward.is_(None), policies.c.reward_wait_seconds.is_not(None)
        )
    ).all()
    for policy_id, wait in windows:
        if len(found) >= limit:
            break
        expired = (
            select(decisions.c.id)
            .where(
                decisions.c.policy_id == policy_id,
                decisions.c.reward.is_(None),
                decisions.c.activated_at.is_not(None),
                decisions.c.activated_at <= now - timedelta(seconds=wait),
                decisions.c.created_at < older_than,
            )
            .limit(limit - len(found))
        )
        found += [(str(i), str(policy_id)) for i in session.execute(take(session, expired)).scalars().all()]
    return found


def prune_closed_decisions(session: Session, batch: int, *, retention_days: float) -> int:
    """Delete up to `batch` closed decisions past retention, and count them on their policies."""
    now = utcnow()
    found = closed_decisions(session, older_than=now - timedelta(days=retention_days), now=now, limit=batch)
    if found:
        session.execute(delete(decisions).where(decisions.c.id.in_([i for i, _ in found])))
        add_counts(session, policies.c.pruned_decisions, Counter(p for _, p in found))
    return len(found)
