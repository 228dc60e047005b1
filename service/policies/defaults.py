"""Default rewards: the workers close the reward windows that clients left open.

A policy with `reward_wait_seconds` and a `default_reward` gets that reward for every decision
that had none for the wait after its activation, applied as if a client had sent it: the same
update (service.policies.writes), one per decision, exactly once. It is a sweep of the workers'
default-reward chore (service/chores/schedule.py), so it happens with no API process running, and
with several workers: each batch is one transaction that takes the due decisions with `FOR UPDATE
SKIP LOCKED` on PostgreSQL (another worker's sweep, or a client's reward in flight, is skipped, not
waited for) and under SQLite's single writer; an update is written only `WHERE reward IS NULL`,
and a client's reward that finds the default already applied gets 409 saying so.

A decision of a policy that a training job holds is left for later (the job gives it back).
"""

from __future__ import annotations

import logging

import numpy as np
from sqlalchemy.orm import Session

from service.db import utcnow
from service.policies.repository import due_for_default
from service.policies.writes import Operation, Reward, RewardsApplied, apply_batch
from service.writes.sql import WriteSql

log = logging.getLogger("service.defaults")


def apply_due_defaults(session: Session, batch: int, rng: np.random.Generator | None = None) -> int:
    """Apply the default reward to up to `batch` decisions whose window closed, in the session's
    transaction (through the writer's statements, on its connection); the number applied."""
    conn = session.connection()
    sql = WriteSql(conn.connection.cursor(), postgres=conn.dialect.name == "postgresql")
    due = due_for_default(sql, utcnow(), batch)
    if not due:
        return 0
    ops: list[Operation] = [
        Reward(items=[(d, reward)], policy_id=p, source="default") for d, p, reward in due
    ]
    outcomes = apply_batch(ops, sql, rng or np.random.default_rng())
    applied = sum(isinstance(outcome, RewardsApplied) for outcome in outcomes)
    if applied < len(ops):  # a diverging update, say: that decision stays open, and it is logged
        log.warning("%d of %d default rewards were refused", len(ops) - applied, len(ops))
    return applied
