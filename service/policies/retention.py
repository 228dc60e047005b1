"""Retention: the workers delete closed decisions older than `PGS_DECISION_RETENTION_DAYS`.

Closed means nothing can happen to the decision any more: rewarded (by a client or by default),
or past its reward window with no default reward to come; a step of an episode, once its episode's
update is made or the episode was abandoned (an ended episode waiting for the others of its update
keeps its steps, whose states the update needs). A decision still waiting for its
reward (no window, a window still open, or not activated yet) is never deleted, however old.
Deleting takes the decision's state, mask and actions; its reward stays in `reward_log`, and
`policies.pruned_decisions` counts the deleted, so a policy's reward history and counts read the
same before and after. Each transaction deletes at most `PGS_RETENTION_BATCH` decisions, so the
write lock (SQLite) and the row locks (PostgreSQL, taken with SKIP LOCKED: a reward in flight is
left alone) are held only briefly.
"""

from __future__ import annotations

from collections import Counter
from datetime import datetime, timedelta
from typing import cast

from sqlalchemy import Connection, Engine, Table, and_, delete, or_, select, update

from service.config import Settings
from service.db import utcnow
from service.policies.models import Decision, Episode, Policy

decisions = cast(Table, Decision.__table__)
episodes = cast(Table, Episode.__table__)
policies = cast(Table, Policy.__table__)


def closed_decisions(
    conn: Connection, *, older_than: datetime, now: datetime, limit: int
) -> list[tuple[str, str]]:
    """(id, policy id) of up to `limit` closed decisions created before `older_than`."""
    lock = conn.dialect.name == "postgresql"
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
    if lock:
        rewarded = rewarded.with_for_update(skip_locked=True)
    found = [(str(i), str(p)) for i, p in conn.execute(rewarded).all()]
    windows = conn.execute(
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
        if lock:
            expired = expired.with_for_update(skip_locked=True)
        found += [(str(i), str(policy_id)) for i in conn.execute(expired).scalars().all()]
    return found


def prune_once(engine: Engine, *, retention_days: float, limit: int) -> int:
    """One transaction: delete up to `limit` closed decisions past retention, and count them."""
    now = utcnow()
    with engine.begin() as conn:
        found = closed_decisions(conn, older_than=now - timedelta(days=retention_days), now=now, limit=limit)
        if not found:
            return 0
        conn.execute(delete(decisions).where(decisions.c.id.in_([i for i, _ in found])))
        for policy_id, count in Counter(p for _, p in found).items():
            conn.execute(
                update(policies)
                .where(policies.c.id == policy_id)
                .values(pruned_decisions=policies.c.pruned_decisions + count)
            )
    return len(found)


def retention_chore(engine: Engine, settings: Settings) -> int:
    """The worker's chore: prune in small transactions until nothing is left to prune."""
    total = 0
    limit = settings.retention_batch
    while (pruned := prune_once(engine, retention_days=settings.decision_retention_days, limit=limit)) > 0:
        total += pruned
        if pruned < limit:
            break
    return total
