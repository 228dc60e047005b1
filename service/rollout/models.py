"""Tables of safe rollout: a policy's or loop's challengers, rollout settings and guard; the audit log."""

from __future__ import annotations

from datetime import datetime
from typing import Any

from sqlalchemy import JSON, Boolean, CheckConstraint, Float, ForeignKey, Index, Integer, LargeBinary, String
from sqlalchemy.orm import Mapped, mapped_column

from service.db import Base, UTCDateTime, new_id, utcnow

MAX_CHALLENGERS = 10
"""Active challengers per policy (or loop): each costs the chore a pass over the log."""


class Challenger(Base):
    """A learner setting that is never served: it learns off-policy from its champion's log (its own
    theta and learner state, `version` counting its updates) and is scored on it (`score`: its
    confidence sequence and its champion's over the same decisions; service/rollout/scoring.py).

    Its champion is a /v1 policy's or a Personalizer loop's (exactly one of `policy_id` and
    `loop_id`; migration 0026). A loop's challenger (service/personalizer/challengers.py) is a
    Personalizer `arguments` string and the loop settings it gives (`settings`, its running
    baseline included); its theta and state are sparse as the loop's, and its cursor is in the
    loop's log (`cursor_time`, `cursor_event`), not the reward log's."""

    __tablename__ = "challengers"

    id: Mapped[str] = mapped_column(String(36), primary_key=True, default=new_id)
    policy_id: Mapped[str | None] = mapped_column(ForeignKey("policies.id", ondelete="CASCADE"))
    loop_id: Mapped[str | None] = mapped_column(ForeignKey("personalizer_loops.id", ondelete="CASCADE"))
    arguments: Mapped[str | None] = mapped_column(String(1024))  # a loop's: its VW command line
    settings: Mapped[dict[str, Any] | None] = mapped_column(JSON)  # a loop's: what it would install
    cursor_time: Mapped[datetime | None] = mapped_column(UTCDateTime())  # a loop's: the last event read
    cursor_event: Mapped[str | None] = mapped_column(String(256))
    # A loop's: the last multi-slot event read, in the loop's multi-slot log (migration 0028).
    slot_cursor_time: Mapped[datetime | None] = mapped_column(UTCDateTime())
    slot_cursor_event: Mapped[str | None] = mapped_column(String(256))
    name: Mapped[str | None] = mapped_column(String(200))
    learner: Mapped[dict[str, Any]] = mapped_column(JSON)  # a LearnerSpec (service/learners.py)
    min_probability: Mapped[float] = mapped_column(Float, default=0.0)
    # Stored as the policy's are (policies.interface: theta_to_bytes, state_to_bytes, its shape).
    theta: Mapped[bytes] = mapped_column(LargeBinary)
    learner_state: Mapped[bytes | None] = mapped_column(LargeBinary)
    # A policy's challenger's article-rule baseline and reward model, as the policy's own columns
    # (service/policies/models.py: b and W learned off the log with theta; migration 0029).
    baseline_kind: Mapped[str] = mapped_column(String(40), default="none", server_default="none")
    baseline_rate: Mapped[float] = mapped_column(Float, default=0.1, server_default="0.1")
    baseline_value: Mapped[float] = mapped_column(Float, default=0.0, server_default="0")
    reward_model_kind: Mapped[str] = mapped_column(String(40), default="none", server_default="none")
    reward_model_rate: Mapped[float] = mapped_column(Float, default=0.3, server_default="0.3")
    reward_model_step: Mapped[str] = mapped_column(String(40), default="natural", server_default="natural")
    reward_model_weights: Mapped[bytes | None] = mapped_column(LargeBinary)
    # A policy's challenger's article-rule alpha (migration 0030), installed as the policy's
    # learning_rate by its promotion; None: a normalised learner's (its rate is in `learner`), a
    # loop's, or an article challenger's from before 0030, which learns with the champion's.
    learning_rate: Mapped[float | None] = mapped_column(Float)
    version: Mapped[int] = mapped_column(Integer, default=0)
    auto_promote: Mapped[bool] = mapped_column(Boolean, default=False)
    status: Mapped[str] = mapped_column(String(16), default="active")  # "active" or "promoted"
    # The last reward it read, in the reward log's (update_version, id) order; None: none yet.
    cursor_version: Mapped[int | None] = mapped_column(Integer)
    cursor_id: Mapped[str | None] = mapped_column(String(36))
    learned: Mapped[int] = mapped_column(Integer, default=0)  # decisions it learned from
    score: Mapped[dict[str, Any]] = mapped_column(JSON)  # service/rollout/scoring.py's Scoreboard
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
    updated_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)

    __table_args__ = (
        Index("ix_challengers_policy_id_status", "policy_id", "status"),
        Index("ix_challengers_loop_id_status", "loop_id", "status"),
        CheckConstraint("(policy_id IS NULL) <> (loop_id IS NULL)", name="one_owner"),
    )


class RolloutColumns:
    """The columns a policy's and a loop's rollout rows share: the promotion rule, the confidence, the
    reward range the bounds assume, the rollback guard, and the guard's state (service/rollout/guard.py
    reads and writes them for both)."""

    rule: Mapped[str] = mapped_column(String(16), default="lower_vs_upper")
    confidence: Mapped[float] = mapped_column(Float, default=0.95)
    reward_low: Mapped[float] = mapped_column(Float)
    reward_high: Mapped[float] = mapped_column(Float)
    # False: the range is the log's (widened by the chore when a reward falls outside it); True: declared.
    reward_range_declared: Mapped[bool] = mapped_column(Boolean, default=False)
    guard_window: Mapped[int | None] = mapped_column(Integer)
    guard_confidence: Mapped[float | None] = mapped_column(Float)
    # The guard, armed by a promotion: the previous champion's lower bound and the current window's
    # confidence sequence (None: disarmed); its cursor over the new champion's rewards is the owner's.
    guard_bound: Mapped[float | None] = mapped_column(Float)
    guard_score: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    guard_windows: Mapped[int] = mapped_column(Integer, default=0)  # windows looked at since armed
    updated_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)


class PolicyRollout(RolloutColumns, Base):
    """A policy's rollout settings and the guard's state. One row per policy that has had a challenger;
    the guard's cursor is in the reward log's (update_version, id) order."""

    __tablename__ = "policy_rollouts"

    policy_id: Mapped[str] = mapped_column(ForeignKey("policies.id", ondelete="CASCADE"), primary_key=True)
    guard_cursor_version: Mapped[int | None] = mapped_column(Integer)
    guard_cursor_id: Mapped[str | None] = mapped_column(String(36))


class LoopRollout(RolloutColumns, Base):
    """A Personalizer loop's rollout settings and the guard's state (migration 0027), as a policy's:
    one row per loop that has had a challenger or a `PATCH safe-rollout`; the guard's cursor is in
    the loop's log's (applied_at, event_id) order, as its challengers'
    (service/personalizer/challengers.py)."""

    __tablename__ = "loop_rollouts"

    loop_id: Mapped[str] = mapped_column(
        ForeignKey("personalizer_loops.id", ondelete="CASCADE"), primary_key=True
    )
    guard_cursor_time: Mapped[datetime | None] = mapped_column(UTCDateTime())
    guard_cursor_event: Mapped[str | None] = mapped_column(String(256))
    # ... and in its multi-slot log (migration 0028).
    guard_slot_cursor_time: Mapped[datetime | None] = mapped_column(UTCDateTime())
    guard_slot_cursor_event: Mapped[str | None] = mapped_column(String(256))


class RolloutEvent(Base):
    """The audit log: a promotion or a rollback, who or what made it, when, the estimates and the
    bound that allowed it, and the champion it replaced (what a rollback restores).

    The champion is a /v1 policy's or a Personalizer loop's (exactly one of `policy_id` and
    `loop_id`; migration 0026): a loop's event is written by service/personalizer/rollout.py, and
    keeps the replaced loop's settings in `previous_settings` (its theta and learner state are
    the loop's sparse blobs), where a policy's keeps its learner and floor."""

    __tablename__ = "rollout_events"

    id: Mapped[str] = mapped_column(String(36), primary_key=True, default=new_id)
    policy_id: Mapped[str | None] = mapped_column(ForeignKey("policies.id", ondelete="CASCADE"))
    loop_id: Mapped[str | None] = mapped_column(ForeignKey("personalizer_loops.id", ondelete="CASCADE"))
    kind: Mapped[str] = mapped_column(String(16))  # "promotion" or "rollback"
    trigger: Mapped[str] = mapped_column(String(16))  # "manual", "auto" (the chore) or "guard"
    actor: Mapped[str] = mapped_column(String(80))  # "key:<id>", "anonymous" or "worker"
    challenger_id: Mapped[str | None] = mapped_column(String(36))
    from_version: Mapped[int] = mapped_column(Integer)
    to_version: Mapped[int] = mapped_column(Integer)
    details: Mapped[dict[str, Any]] = mapped_column(JSON)  # the estimates, the rule and the bound
    # The replaced champion: its learner, floor, theta and state (stored as the policy's), and its
    # lower bound then.
    previous_learner: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    previous_min_probability: Mapped[float | None] = mapped_column(Float)  # None: a loop's
    previous_settings: Mapped[dict[str, Any] | None] = mapped_column(JSON)  # a loop's; None: a policy's
    previous_theta: Mapped[bytes] = mapped_column(LargeBinary)
    previous_learner_state: Mapped[bytes | None] = mapped_column(LargeBinary)
    # ... a policy's baseline {kind, rate, value} and reward model {kind, rate, step} and its W
    # (migration 0029; None: a loop's, or a policy's event from before it, whose rollback keeps the
    # policy's own).
    previous_baseline: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    previous_reward_model: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    previous_reward_model_weights: Mapped[bytes | None] = mapped_column(LargeBinary)
    # ... and its learning_rate (migration 0030; None: a loop's, or a policy's event from before it,
    # whose rollback keeps the policy's own).
    previous_learning_rate: Mapped[float | None] = mapped_column(Float)
    previous_lower: Mapped[float | None] = mapped_column(Float)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)

    __table_args__ = (
        Index("ix_rollout_events_policy_id_created_at", "policy_id", "created_at", "id"),
        Index("ix_rollout_events_loop_id_created_at", "loop_id", "created_at", "id"),
        CheckConstraint("(policy_id IS NULL) <> (loop_id IS NULL)", name="one_owner"),
    )
