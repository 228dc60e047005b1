"""Abandoned episodes: the workers close the episodes that clients left open.

An open episode with no activity (no decision joined it, no reward was attached to one of its
steps) for `PGS_EPISODE_TIMEOUT_SECONDS` is abandoned: its status becomes `abandoned`, no update is
made from it, and its policy's `abandoned_episodes` counts it. Its decisions are closed with it:
they take no reward any more (409 naming the abandonment), never get a default reward (an
episode's decisions have no reward window), and retention deletes them like rewarded ones once
they are older than `PGS_DECISION_RETENTION_DAYS` (service/policies/retention.py). Nothing else
about them changes: their states, actions and probabilities stay as logged.

A sweep of the workers' abandonment chore (service/chores/schedule.py): one transaction of at
most `PGS_EPISODE_ABANDON_BATCH` episodes, taken with `FOR UPDATE SKIP LOCKED` on PostgreSQL: an
episode a request holds (a decision joining it, its end) is skipped, and looked at again by the
next sweep; the writer, which locks the episode row before it reads its status, then sees
`abandoned` and answers 409. On SQLite the single writer serialises the two. Lock order as the
writer's (service/policies/episode_sql.py): the episode, then its policy.
"""

from __future__ import annotations

from collections import Counter
from datetime import timedelta
from typing import cast

from sqlalchemy import Table, select, update
from sqlalchemy.orm import Session

from service.db import add_counts, take, utcnow
from service.policies.models import Episode, Policy

episodes = cast(Table, Episode.__table__)
policies = cast(Table, Policy.__table__)


def abandon_idle_episodes(session: Session, batch: int, *, timeout_seconds: float) -> int:
    """Abandon up to `batch` open episodes idle longer than `timeout_seconds`; the number abandoned."""
    now = utcnow()
    idle = (
        select(episodes.c.id, episodes.c.policy_id)
        .where(
            episodes.c.status == "open",
            episodes.c.last_activity_at < now - timedelta(seconds=timeout_seconds),
        )
        .order_by(episodes.c.last_activity_at)  # ix_episodes_status_last_activity_at
        .limit(batch)
    )
    found = [(str(i), str(p)) for i, p in session.execute(take(session, idle)).all()]
    if found:
        session.execute(
            update(episodes)
            .where(episodes.c.id.in_([i for i, _ in found]))
            .values(status="abandoned", ended_at=now)
        )
        add_counts(session, policies.c.abandoned_episodes, Counter(p for _, p in found))
    return len(found)
