"""Reading a policy's rewarded decisions after a cursor, in (rewarded_at, id) order (the index
ix_decisions_policy_id_rewarded_at), and the rollout rows the chore and the API share."""

from __future__ import annotations

from datetime import datetime
from typing import Any

from sqlalchemy import Connection, and_, func, or_, select
from sqlalchemy.orm import Session

from service.policies.interface import Decision, LivePolicy, Policy
from service.rollout.models import PolicyRollout, RolloutEvent
from service.rollout.offpolicy import LoggedDecision
from service.rollout.scoring import Scale

Cursor = tuple[datetime | None, str | None]


def rewarded_after(
    session: Session, policy_id: str, cursor: Cursor, limit: int, horizon: datetime | None
) -> list[tuple[LoggedDecision, datetime]]:
    """At most `limit` lone rewarded decisions after `cursor` (rewarded no later than `horizon`),
    oldest reward first, each with its reward's time (the next cursor). Episode steps are left out:
    their update is their episode's, made from returns, not from each step's reward."""
    at, last_id = cursor
    query = select(
        Decision.id, Decision.state, Decision.actions, Decision.probability, Decision.mode,
        Decision.allowed, Decision.reward, Decision.rewarded_at,
    ).where(
        Decision.policy_id == policy_id,
        Decision.rewarded_at.is_not(None),
        Decision.episode_id.is_(None),
        Decision.reward.is_not(None),
    )  # fmt: skip
    if at is not None:
        query = query.where(
            or_(Decision.rewarded_at > at, and_(Decision.rewarded_at == at, Decision.id > (last_id or "")))
        )
    if horizon is not None:
        query = query.where(Decision.rewarded_at <= horizon)
    rows = session.execute(query.order_by(Decision.rewarded_at, Decision.id).limit(limit)).all()
    return [
        (LoggedDecision(r.id, list(r.state), list(r.actions), r.probability, r.mode, r.allowed, r.reward),
         r.rewarded_at)
        for r in rows
    ]  # fmt: skip


def latest_reward(session: Session, policy_id: str) -> Cursor:
    """The cursor just past the policy's newest rewarded decision: where a new reader starts."""
    row = session.execute(
        select(Decision.rewarded_at, Decision.id)
        .where(Decision.policy_id == policy_id, Decision.rewarded_at.is_not(None))
        .order_by(Decision.rewarded_at.desc(), Decision.id.desc())
        .limit(1)
    ).first()
    return (None, None) if row is None else (row.rewarded_at, row.id)


def live_policy(policy: Policy) -> LivePolicy:
    """The policy row as the maths reads it (service/policies/domain.py)."""
    row: dict[str, Any] = {c.key: getattr(policy, c.key) for c in Policy.__table__.columns}
    return LivePolicy.from_row(row)


def range_holding(low: float, high: float, rewards: list[float]) -> tuple[float, float]:
    """The smallest of [0, 1], [-1, 1] and [min, max] (of the rewards and the current range) that
    holds the current range and every reward: the range assumed while none is declared."""
    lo, hi = min([low, *rewards]), max([high, *rewards])
    for a, b in ((0.0, 1.0), (-1.0, 1.0)):
        if a <= lo and hi <= b:
            return a, b
    return lo, hi


def widen(rollout: PolicyRollout, rewards: list[float]) -> bool:
    """Widen an undeclared range to hold `rewards`; whether it changed (the scores then start
    afresh: their basis names the range)."""
    if rollout.reward_range_declared:
        return False
    new = range_holding(rollout.reward_low, rollout.reward_high, rewards)
    if new == (rollout.reward_low, rollout.reward_high):
        return False
    rollout.reward_low, rollout.reward_high = new
    return True


def scale_of(rollout: PolicyRollout, clip: float) -> Scale:
    return Scale(rollout.reward_low, rollout.reward_high, clip)


def latest_event(session: Session, policy_id: str) -> RolloutEvent | None:
    return session.scalars(
        select(RolloutEvent)
        .where(RolloutEvent.policy_id == policy_id)
        .order_by(RolloutEvent.created_at.desc(), RolloutEvent.id.desc())
        .limit(1)
    ).first()


def basis_of(session: Session, rollout: PolicyRollout) -> str:
    """What a scoreboard was started against: the champion (the newest promotion or rollback, if
    any) and the rollout's range and confidence. A board whose basis is not the current one is
    started afresh, so a change of champion or of settings never needs to touch other rows."""
    event = latest_event(session, rollout.policy_id)
    return (
        f"{event.id if event else '-'}|{rollout.reward_low!r}|{rollout.reward_high!r}|{rollout.confidence!r}"
    )


EVENT_KINDS = (("promotion", "manual"), ("promotion", "auto"), ("rollback", "manual"), ("rollback", "guard"))


def event_counts(conn: Connection) -> dict[tuple[str, str], int]:
    """Promotions and rollbacks of every policy, by kind and trigger (what /metrics reports)."""
    rows = conn.execute(
        select(RolloutEvent.kind, RolloutEvent.trigger, func.count()).group_by(
            RolloutEvent.kind, RolloutEvent.trigger
        )
    ).all()
    counts = dict.fromkeys(EVENT_KINDS, 0)
    counts.update({(kind, trigger): n for kind, trigger, n in rows})
    return counts
