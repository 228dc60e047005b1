"""Tables of the online-learning loop: policies and the decisions they made."""

from __future__ import annotations

from datetime import datetime
from typing import Any

from sqlalchemy import JSON, Boolean, Float, ForeignKey, Index, Integer, LargeBinary, String, text
from sqlalchemy.orm import Mapped, mapped_column

from service.db import Base, UTCDateTime, new_id, utcnow


class Policy(Base):
    """A softmax-linear policy. `theta` is little-endian float64 bytes of shape (n_features,
    n_outputs): exact, compact, and read without parsing; in C order up to 512 numbers, by output
    above (domain.by_output: a reward rewrites the pages of the columns it moves), and so are the
    reward model's W and the learner state's scales and accumulators. `version` counts the changes
    to theta."""

    __tablename__ = "policies"

    id: Mapped[str] = mapped_column(String(36), primary_key=True, default=new_id)
    name: Mapped[str] = mapped_column(String(200))
    template: Mapped[str | None] = mapped_column(String(40))
    state_size: Mapped[int] = mapped_column(Integer)
    feature_map: Mapped[str] = mapped_column(String(40))
    bias: Mapped[bool] = mapped_column(default=False)
    n_features: Mapped[int] = mapped_column(Integer)
    heads: Mapped[list[dict[str, Any]]] = mapped_column(JSON)
    theta: Mapped[bytes] = mapped_column(LargeBinary)
    learning_rate: Mapped[float] = mapped_column(Float)
    objective: Mapped[str] = mapped_column(String(40))
    derivative: Mapped[str] = mapped_column(String(40))
    version: Mapped[int] = mapped_column(Integer, default=0)
    # The reward baseline (b, updated with theta by every reward) and the exploration floor.
    baseline_kind: Mapped[str] = mapped_column(String(40), default="none", server_default="none")
    baseline_rate: Mapped[float] = mapped_column(Float, default=0.1, server_default="0.1")
    baseline_value: Mapped[float] = mapped_column(Float, default=0.0, server_default="0")
    min_probability: Mapped[float] = mapped_column(Float, default=0.0, server_default="0")
    # The reward model (service/rl/reward_model.py): its options, and W (theta's shape and bytes,
    # updated with theta by every reward; NULL until a reward fits it).
    reward_model_kind: Mapped[str] = mapped_column(String(40), default="none", server_default="none")
    reward_model_rate: Mapped[float] = mapped_column(Float, default=0.3, server_default="0.3")
    reward_model_step: Mapped[str] = mapped_column(String(40), default="natural", server_default="natural")
    reward_model_weights: Mapped[bytes | None] = mapped_column(LargeBinary)
    # The learner (service/learners.py's LearnerSpec as JSON; NULL: the article's rule, as every row
    # stored before learners existed) and its state (service/rl/learner.py's LearnerState bytes,
    # updated with theta by every reward; NULL until a reward moves it).
    learner: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    learner_state: Mapped[bytes | None] = mapped_column(LargeBinary)
    # The reward window: a decision unrewarded this long after its activation gets the default
    # reward, applied by the workers (service/policies/defaults.py). None: wait forever / no default.
    reward_wait_seconds: Mapped[float | None] = mapped_column(Float)
    default_reward: Mapped[float | None] = mapped_column(Float)
    # How an episode's rewards become one update (service/policies/episodes.py, docs/engine.md): the
    # returns (R_t, or the discounted reward to go), the baseline over the update's steps, and how
    # many ended episodes one update averages. An episode's end may override the first three.
    reward_to_go: Mapped[bool] = mapped_column(Boolean, default=True, server_default=text("true"))
    gamma: Mapped[float] = mapped_column(Float, default=1.0, server_default="1")
    episode_baseline: Mapped[str] = mapped_column(String(16), default="none", server_default="none")
    trajectories_per_update: Mapped[int] = mapped_column(Integer, default=1, server_default="1")
    # Episodes left idle past PGS_EPISODE_TIMEOUT_SECONDS (no update was made from them).
    abandoned_episodes: Mapped[int] = mapped_column(Integer, default=0, server_default="0")
    # Decisions that retention deleted (their rewards stay in reward_log).
    pruned_decisions: Mapped[int] = mapped_column(Integer, default=0, server_default="0")
    # Rewards applied by source, for /metrics (a sum over policies, not a scan of the rewards).
    client_rewards: Mapped[int] = mapped_column(Integer, default=0, server_default="0")
    default_rewards: Mapped[int] = mapped_column(Integer, default=0, server_default="0")
    # Set while a training job owns this policy (queued or running): rewards are refused then.
    training_job_id: Mapped[str | None] = mapped_column(String(36))
    # The API key that created it (None: made with authentication disabled). Only it sees the policy.
    owner_id: Mapped[str | None] = mapped_column(ForeignKey("api_keys.id"))
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
    updated_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)

    __table_args__ = (
        Index("ix_policies_created_at_id", "created_at", "id"),
        Index("ix_policies_owner_id_created_at", "owner_id", "created_at", "id"),
    )


class Decision(Base):
    """An action a policy chose for a state, and the reward it got (at most one)."""

    __tablename__ = "decisions"

    id: Mapped[str] = mapped_column(String(36), primary_key=True, default=new_id)
    policy_id: Mapped[str] = mapped_column(ForeignKey("policies.id", ondelete="CASCADE"))
    policy_version: Mapped[int] = mapped_column(Integer)
    state: Mapped[list[float]] = mapped_column(JSON)
    actions: Mapped[list[int]] = mapped_column(JSON)
    # The propensity: the probability with which `actions` were taken, what every estimator of the
    # log weighs by (the joint probability of a sampled decision; 1 for a greedy one).
    probability: Mapped[float] = mapped_column(Float)
    # How they were taken: "sample" or "greedy"; None for a decision made before migration 0022
    # (unknown: until then a greedy decision stored its action's probability under sampling).
    mode: Mapped[str | None] = mapped_column(String(6))
    # The allowed action indices of each head (None: every action was allowed).
    allowed: Mapped[list[list[int]] | None] = mapped_column(JSON)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
    # When its reward window started (None: made with "activate": false and not activated yet).
    activated_at: Mapped[datetime | None] = mapped_column(UTCDateTime())
    reward: Mapped[float | None] = mapped_column(Float)
    reward_source: Mapped[str | None] = mapped_column(String(16))  # "client" or "default"
    rewarded_at: Mapped[datetime | None] = mapped_column(UTCDateTime())
    # Rewards given together in one batch share an update; this names it. (An episode's decisions
    # keep None here: their update is the episode's `update_version`, and the reward log's.)
    update_version: Mapped[int | None] = mapped_column(Integer)
    # The episode the decision is a step of, and which step (0, 1, ...): None for a lone decision.
    episode_id: Mapped[str | None] = mapped_column(ForeignKey("episodes.id", ondelete="CASCADE"))
    step: Mapped[int | None] = mapped_column(Integer)

    __table_args__ = (
        # A policy's decisions in log order: offline evaluation reads them in chunks by keyset
        # (service/evaluation/reader.py). It replaced the index on policy_id alone, its prefix.
        Index("ix_decisions_policy_id_created_at", "policy_id", "created_at", "id"),
        Index("ix_decisions_created_at", "created_at"),  # retention: the oldest first
        # The open decisions of a policy by activation: what the default-reward sweep reads.
        Index(
            "ix_decisions_open", "policy_id", "activated_at",
            postgresql_where=text("reward IS NULL"), sqlite_where=text("reward IS NULL"),
        ),
        # An episode's steps in order; one decision per step. Partial: a lone decision (NULL
        # episode) has no entry, so writing one costs no index work (migration 0015). (The index
        # on (policy_id, update_version) was dropped then: nothing reads decisions by update.)
        Index(
            "ix_decisions_episode_id_step", "episode_id", "step", unique=True,
            postgresql_where=text("episode_id IS NOT NULL"), sqlite_where=text("episode_id IS NOT NULL"),
        ),
    )  # fmt: skip


class Episode(Base):
    """A client-side episode: decisions join it in order; its end turns their rewards into an update.

    `status`: `open` (taking decisions), `ended` (its rewards are in, waiting for the policy's
    `trajectories_per_update` episodes), `applied` (its update is made: `update_version`), or
    `abandoned` (idle past PGS_EPISODE_TIMEOUT_SECONDS: no update, its decisions closed)."""

    __tablename__ = "episodes"

    id: Mapped[str] = mapped_column(String(36), primary_key=True)
    policy_id: Mapped[str] = mapped_column(ForeignKey("policies.id", ondelete="CASCADE"))
    status: Mapped[str] = mapped_column(String(16), default="open")
    steps: Mapped[int] = mapped_column(Integer, default=0)
    metadata_: Mapped[dict[str, Any] | None] = mapped_column("metadata", JSON)
    # The options its end used (the policy's, or the end's overrides); None until it ends.
    reward_to_go: Mapped[bool | None] = mapped_column(Boolean)
    gamma: Mapped[float | None] = mapped_column(Float)
    baseline: Mapped[str | None] = mapped_column(String(16))
    total_reward: Mapped[float | None] = mapped_column(Float)  # sum_t r_t, once ended
    update_version: Mapped[int | None] = mapped_column(Integer)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
    # Its creation, its last decision or attached reward: what the idle timeout counts from.
    last_activity_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
    ended_at: Mapped[datetime | None] = mapped_column(UTCDateTime())  # ended or abandoned

    __table_args__ = (
        # The ended episodes of a policy waiting for their update, oldest first.
        Index("ix_episodes_policy_id_status_ended_at", "policy_id", "status", "ended_at"),
        # The abandoning sweep: open episodes by their last activity.
        Index("ix_episodes_status_last_activity_at", "status", "last_activity_at"),
    )


class RewardLogEntry(Base):
    """One reward applied, kept when its decision is pruned: the policy's reward history."""

    __tablename__ = "reward_log"

    id: Mapped[str] = mapped_column(String(36), primary_key=True)  # the decision's id
    policy_id: Mapped[str] = mapped_column(ForeignKey("policies.id", ondelete="CASCADE"))
    update_version: Mapped[int] = mapped_column(Integer)
    reward: Mapped[float] = mapped_column(Float)
    source: Mapped[str] = mapped_column(String(16))  # "client" or "default"
    rewarded_at: Mapped[datetime] = mapped_column(UTCDateTime())

    __table_args__ = (Index("ix_reward_log_policy_id_update_version", "policy_id", "update_version"),)
