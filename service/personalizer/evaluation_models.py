"""The table of a loop's offline evaluations (`POST /personalizer/v1.0/evaluations`,
`PUT /personalizer/evaluations/{evaluationId}?api-version=2022-09-01-preview`).

`id` is the row's own (a UUID); `evaluation_id` is the one the API speaks, unique per loop: the
preview's client chooses it (up to 256 characters, so two keys may both call theirs "week-1"),
and /v1.0 creation, where the service chooses, gives it the row's `id`.

An evaluation is worked by the worker processes' chore (service/personalizer/evaluations.py), not
by the job queue: the queue's jobs belong to policies (`jobs.policy_id`), and a loop is not one.
"""

from __future__ import annotations

from datetime import datetime
from typing import Any

from sqlalchemy import JSON, ForeignKey, Index, String, Text, UniqueConstraint
from sqlalchemy.orm import Mapped, mapped_column

from service.db import Base, UTCDateTime, new_id, utcnow

PENDING, COMPLETED, FAILED = "pending", "completed", "failed"
"""Personalizer v1.0's `EvaluationJobStatus` values that this service uses (queued or running is
`pending`)."""


class PersonalizerEvaluation(Base):
    __tablename__ = "personalizer_evaluations"

    id: Mapped[str] = mapped_column(String(36), primary_key=True, default=new_id)
    loop_id: Mapped[str] = mapped_column(ForeignKey("personalizer_loops.id", ondelete="CASCADE"))
    evaluation_id: Mapped[str] = mapped_column(String(256))
    name: Mapped[str] = mapped_column(String(256))
    start_time: Mapped[datetime] = mapped_column(UTCDateTime())
    end_time: Mapped[datetime] = mapped_column(UTCDateTime())
    status: Mapped[str] = mapped_column(String(16), default=PENDING)
    # The request as resolved at creation: the candidates (with the loop's theta copied, sparse),
    # the window's reward cut-off and the bootstrap's seed; every attempt scores the same thing.
    request: Mapped[dict[str, Any]] = mapped_column(JSON)
    result: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    error: Mapped[str | None] = mapped_column(Text)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
    # Set by the worker that took it; another takes it over when this is older than the lease.
    claimed_at: Mapped[datetime | None] = mapped_column(UTCDateTime())
    finished_at: Mapped[datetime | None] = mapped_column(UTCDateTime())

    __table_args__ = (
        UniqueConstraint("loop_id", "evaluation_id"),
        Index("ix_personalizer_evaluations_loop_id_created_at", "loop_id", "created_at"),
        Index("ix_personalizer_evaluations_status", "status", "claimed_at"),
    )
