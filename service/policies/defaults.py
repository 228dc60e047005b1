"""Default rewards: the workers close the reward windows that clients left open.

A policy with `reward_wait_seconds` and a `default_reward` gets that reward for every decision
that had none for the wait after its activation, applied as if a client had sent it: the same
update (service.policies.writes), one per decision, exactly once. It is a chore of the worker
processes (service.queue.worker), so it happens with no API process running, and with several
workers: each sweep is one transaction that takes the due decisions with `FOR UPDATE SKIP
LOCKED` on PostgreSQL (another worker's sweep, or a client's reward in flight, is skipped, not
waited for) and under SQLite's single writer; an update is written only `WHERE reward IS NULL`,
and a client's reward that finds the default already applied gets 409 saying so.

A decision of a policy that a training job holds is left for later (the job gives it back).
"""

from __future__ import annotations

import logging

import numpy as np
from sqlalchemy import Engine

from service.config import Settings
from service.db import utcnow
from service.policies.repository import WriterConnection
from service.policies.writes import Operation, Reward, RewardsApplied, apply_batch

log = logging.getLogger("service.defaults")


def apply_due_defaults(engine: Engine, *, limit: int, rng: np.random.Generator | None = None) -> int:
    """One sweep: apply the default reward to up to `limit` decisions whose window closed, in one
    transaction; the number applied."""
    connection = WriterConnection(engine)
    try:
        with connection.transaction() as sql:
            due = sql.due_for_default(utcnow(), limit)
            if not due:
                return 0
            ops: list[Operation] = [
                Reward(items=[(d, reward)], policy_id=p, source="default") for d, p, reward in due
            ]
            outcomes = apply_batch(ops, sql, rng or np.random.default_rng())
    finally:
        connection.close()
    applied = sum(isinstance(outcome, RewardsApplied) for outcome in outcomes)
    if applied < len(ops):  # a diverging update, say: that decision stays open, and it is logged
        log.warning("%d of %d default rewards were refused", len(ops) - applied, len(ops))
    return applied


def default_rewards_chore(engine: Engine, settings: Settings) -> int:
    """The worker's chore: sweeps until none is due (each at most `default_reward_batch`)."""
    total = 0
    while (applied := apply_due_defaults(engine, limit=settings.default_reward_batch)) > 0:
        total += applied
        if applied < settings.default_reward_batch:
            break
    return total
