"""Reading a policy's rewards after a cursor, in the reward log's (update_version, id) order (its
index ix_reward_log_policy_id_update_version), with their decisions; and the rollout rows the chore
and the API share.

Why the reward log's order: every update of a policy (a reward, a batch of them, a default reward)
takes the next version of the policy under the policy's row lock, so versions are committed in
their order, and a cursor on (update_version, id) is never passed by a reward committed late (a
cursor on the reward's time could be: the time is taken before the commit). And it needs no new
index on the decisions, whose writes are the service's hot path.
"""

from __future__ import annotations

from typing import Any

from sqlalchemy import Connection, and_, func, or_, select
from sqlalchemy.orm import Session

from service.db import utcnow
from service.policies.interface import Decision, LivePolicy, Policy, RewardLogEntry
from service.rollout.models import PolicyRollout, RolloutColumns, RolloutEvent
from service.rollout.offpolicy import LoggedDecision
from service.rollout.schemas import RolloutSettings
from service.rollout.scoring import Scale

Cursor = tuple[int | None, str | None]  # (update_version, decision id) of the last reward read


def rewarded_after(
    session: Session, policy_id: str, cursor: Cursor, limit: int
) -> list[tuple[LoggedDecision, Cursor]]:
    """At most `limit` rewards of lone decisions after `cursor`, in the log's order, each with its
    cursor. Episode steps are left out (their update is their episode's, made from returns), and so
    are decisions that retention has deleted (their state is gone; their reward stays in the log)."""
    version, last_id = cursor
    log = RewardLogEntry
    query = (
        select(
            Decision.id, Decision.state, Decision.actions, Decision.probability, Decision.mode,
            Decision.allowed, log.reward, log.update_version,
        )
        .join(Decision, Decision.id == log.id)
        .where(log.policy_id == policy_id, log.source != "episode", Decision.episode_id.is_(None))
    )  # fmt: skip
    if version is not None:
        query = query.where(
            or_(log.update_version > version, and_(log.update_version == version, log.id > (last_id or "")))
        )
    rows = session.execute(query.order_by(log.update_version, log.id).limit(limit)).all()
    return [
        (LoggedDecision(r.id, list(r.state), list(r.actions), r.probability, r.mode, r.allowed, r.reward),
         (r.update_version, r.id))
        for r in rows
    ]  # fmt: skip


def latest_reward(session: Session, policy_id: str) -> Cursor:
    """The cursor just past the policy's newest reward: where a new reader starts."""
    log = RewardLogEntry
    row = session.execute(
        select(log.update_version, log.id)
        .where(log.policy_id == policy_id)
        .order_by(log.update_version.desc(), log.id.desc())
        .limit(1)
    ).first()
    return (None, None) if row is None else (row.update_version, row.id)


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


def widen(rollout: RolloutColumns, rewards: list[float]) -> bool:
    """Widen an undeclared range to hold `rewards`; whether it changed (the scores then start
    afresh: their basis names the range)."""
    if rollout.reward_range_declared:
        return False
    new = range_holding(rollout.reward_low, rollout.reward_high, rewards)
    if new == (rollout.reward_low, rollout.reward_high):
        return False
    rollout.reward_low, rollout.reward_high = new
    return True


def scale_of(rollout: RolloutColumns, clip: float) -> Scale:
    return Scale(rollout.reward_low, rollout.reward_high, clip)


def events_of(
    session: Session, policy_id: str | None = None, *, loop_id: str | None = None, limit: int | None = None
) -> list[RolloutEvent]:
    """The audit log of a policy, or of a Personalizer loop (`loop_id`), newest first."""
    owner = RolloutEvent.policy_id == policy_id if loop_id is None else RolloutEvent.loop_id == loop_id
    query = select(RolloutEvent).where(owner).order_by(RolloutEvent.created_at.desc(), RolloutEvent.id.desc())
    return list(session.scalars(query if limit is None else query.limit(limit)))


def latest_event(
    session: Session, policy_id: str | None = None, *, loop_id: str | None = None
) -> RolloutEvent | None:
    """The newest promotion or rollback of a policy or a loop: what a rollback undoes."""
    newest = events_of(session, policy_id, loop_id=loop_id, limit=1)
    return newest[0] if newest else None


def basis_of(session: Session, rollout: PolicyRollout) -> str:
    """What a scoreboard was started against: the champion (the newest promotion or rollback, if
    any) and the rollout's range and confidence. A board whose basis is not the current one is
    started afresh, so a change of champion or of settings never needs to touch other rows."""
    event = latest_event(session, rollout.policy_id)
    return (
        f"{event.id if event else '-'}|{rollout.reward_low!r}|{rollout.reward_high!r}|{rollout.confidence!r}"
    )


def apply_settings(rollout: RolloutColumns, body: RolloutSettings) -> None:
    """The settings `body` gives, on a policy's or a loop's rollout row (locked by the caller);
    omitted fields keep their value. A new range or confidence starts the challengers' scores afresh
    (their basis names them); a new guard applies from the next promotion, an armed one keeps
    watching with the new window and confidence, and removing it disarms it."""
    if body.rule is not None:
        rollout.rule = body.rule
    if body.confidence is not None:
        rollout.confidence = body.confidence
    if body.reward_range is not None:
        rollout.reward_low, rollout.reward_high = body.reward_range
        rollout.reward_range_declared = True
    if body.rollback_guard is not None:
        rollout.guard_window, rollout.guard_confidence = (
            body.rollback_guard.window,
            body.rollback_guard.confidence,
        )
    if body.remove_rollback_guard:
        rollout.guard_window = rollout.guard_confidence = rollout.guard_bound = None
        rollout.guard_score = None
    rollout.updated_at = utcnow()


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
