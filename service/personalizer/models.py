"""Tables of the Personalizer loops: one loop per API key, and the rank events it served."""

from __future__ import annotations

from datetime import datetime
from typing import Any

from sqlalchemy import JSON, Boolean, Float, ForeignKey, Index, Integer, LargeBinary, String, false
from sqlalchemy.orm import Mapped, mapped_column

from service.db import Base, UTCDateTime, new_id, utcnow

ANONYMOUS_OWNER = ""
"""The owner of the one loop served with authentication disabled."""


class PersonalizerLoop(Base):
    """A Personalizer resource: its settings, theta and baseline.

    `theta` is sparse (service/personalizer/theta.py): int32 indices then float64 values of the
    non-zero weights of the ``2**bits`` vector; `version` counts its changes (the per-process cache
    of the dense vector is keyed by it).
    """

    __tablename__ = "personalizer_loops"

    id: Mapped[str] = mapped_column(String(36), primary_key=True, default=new_id)
    # The API key's id (`pgs keys`), or "" with authentication disabled: one loop per key.
    owner: Mapped[str] = mapped_column(String(32), unique=True)
    bits: Mapped[int] = mapped_column(Integer)
    interactions: Mapped[list[list[str]]] = mapped_column(JSON)
    learning_rate: Mapped[float] = mapped_column(Float)
    objective: Mapped[str] = mapped_column(String(40))
    baseline_kind: Mapped[str] = mapped_column(String(40))
    baseline_rate: Mapped[float] = mapped_column(Float)
    baseline_value: Mapped[float] = mapped_column(Float, default=0.0)
    exploration_percentage: Mapped[float] = mapped_column(Float)
    reward_wait_seconds: Mapped[float] = mapped_column(Float)
    default_reward: Mapped[float] = mapped_column(Float)
    reward_aggregation: Mapped[str] = mapped_column(String(16))
    learning_mode: Mapped[str] = mapped_column(String(16))
    log_retention_days: Mapped[int] = mapped_column(Integer)
    theta: Mapped[bytes] = mapped_column(LargeBinary)
    version: Mapped[int] = mapped_column(Integer, default=0)
    rewards_applied: Mapped[int] = mapped_column(Integer, default=0)
    # The learning settings' name and the Vowpal Wabbit arguments kept but not used, as the last
    # `PUT configurations/policy` gave them (None: the defaults); service/personalizer/policy.py.
    policy_name: Mapped[str | None] = mapped_column(String(256))
    policy_extra: Mapped[str | None] = mapped_column(String(1024))
    # The learner (service/learners.py's LearnerSpec as JSON; NULL: the article's rule, as every
    # loop stored before learners existed) and its state (theta.py's sparse form of
    # service/rl/learner.py's LearnerState; NULL until a reward moves it).
    learner: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    learner_state: Mapped[bytes | None] = mapped_column(LargeBinary)
    # Personalizer's isAutoOptimizationEnabled: the loop's challengers promote themselves when the
    # rule allows (service/personalizer/challengers.py; migration 0026).
    auto_optimization: Mapped[bool] = mapped_column(Boolean, default=False, server_default=false())
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
    configured_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
    # When the current theta started (a reset or an import; None: at the loop's creation).
    model_created_at: Mapped[datetime | None] = mapped_column(UTCDateTime())


class PersonalizerEvent(Base):
    """One rank call: what was asked (so a reward recomputes phi), what was served, and its reward."""

    __tablename__ = "personalizer_events"

    loop_id: Mapped[str] = mapped_column(
        ForeignKey("personalizer_loops.id", ondelete="CASCADE"), primary_key=True
    )
    event_id: Mapped[str] = mapped_column(String(256), primary_key=True)
    context: Mapped[list[dict[str, Any]]] = mapped_column(JSON)
    actions: Mapped[list[dict[str, Any]]] = mapped_column(JSON)  # [{id, features}], as sent
    excluded: Mapped[list[str]] = mapped_column(JSON)
    ranking: Mapped[list[dict[str, Any]]] = mapped_column(JSON)  # [{id, probability}], as answered
    chosen: Mapped[int] = mapped_column(Integer)  # index into actions of rewardActionId
    probability: Mapped[float] = mapped_column(Float)
    min_probability: Mapped[float] = mapped_column(Float)  # the exploration floor it was served with
    learning_mode: Mapped[str] = mapped_column(String(16))
    # The policy's own first choice (apprentice mode: did it agree with the baseline served?).
    policy_choice: Mapped[int] = mapped_column(Integer)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
    # None while deferred (deferActivation and not activated yet): no window, no default reward.
    activated_at: Mapped[datetime | None] = mapped_column(UTCDateTime())
    due_at: Mapped[datetime | None] = mapped_column(UTCDateTime())  # activated_at + rewardWaitTime
    reward: Mapped[float | None] = mapped_column(Float)  # the first reward (earliest) or their sum
    reward_count: Mapped[int] = mapped_column(Integer, default=0)
    rewarded_at: Mapped[datetime | None] = mapped_column(UTCDateTime())
    # When its update was applied to theta (None: not yet); with what value and from whom.
    applied_at: Mapped[datetime | None] = mapped_column(UTCDateTime())
    applied_reward: Mapped[float | None] = mapped_column(Float)
    reward_source: Mapped[str | None] = mapped_column(String(16))  # "client" or "default"

    __table_args__ = (
        Index("ix_personalizer_events_open", "applied_at", "due_at"),
        # A loop's log by time: retention, the logs' date range, an evaluation's window (0014).
        Index("ix_personalizer_events_loop_id_created_at", "loop_id", "created_at", "event_id"),
    )


class PersonalizerSlotEvent(Base):
    """One multi-slot rank call (service/personalizer/multislot/): one row for all its slots, so that
    the event is inserted by one statement and a repeated eventId is refused whole.

    `slots` is what was asked and served, per slot in the request's order: ``{"id", "features",
    "excluded", "baseline", "chosen" (index into actions, None for a slot left empty), "probability",
    "probabilities" (the distribution it was sampled from, over every action), "minProbability",
    "allowed" (indices it was sampled among), "policyChoice"}``; it never changes.
    `rewards` is each slot's reward state, ``{"reward", "count", "applied", "source"}``, changed only
    under the event's row lock; `applied_at` is set once every slot has been learned from.
    """

    __tablename__ = "personalizer_slot_events"

    loop_id: Mapped[str] = mapped_column(
        ForeignKey("personalizer_loops.id", ondelete="CASCADE"), primary_key=True
    )
    event_id: Mapped[str] = mapped_column(String(256), primary_key=True)
    context: Mapped[list[dict[str, Any]]] = mapped_column(JSON)
    actions: Mapped[list[dict[str, Any]]] = mapped_column(JSON)  # [{id, features}], as sent
    slots: Mapped[list[dict[str, Any]]] = mapped_column(JSON)
    rewards: Mapped[list[dict[str, Any]]] = mapped_column(JSON)
    learning_mode: Mapped[str] = mapped_column(String(16))
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
    activated_at: Mapped[datetime | None] = mapped_column(UTCDateTime())  # None while deferred
    due_at: Mapped[datetime | None] = mapped_column(UTCDateTime())
    reward_count: Mapped[int] = mapped_column(Integer, default=0)  # slot rewards received, all slots
    rewarded_at: Mapped[datetime | None] = mapped_column(UTCDateTime())
    applied_at: Mapped[datetime | None] = mapped_column(UTCDateTime())  # every slot learned from

    __table_args__ = (
        Index("ix_personalizer_slot_events_open", "applied_at", "due_at"),
        Index("ix_personalizer_slot_events_loop_id_created_at", "loop_id", "created_at", "event_id"),
    )
