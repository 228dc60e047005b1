"""The table of a loop's offline evaluations (`POST /personalizer/v1.0/evaluations`,
`PUT /personalizer/evaluations/{evaluationId}?api-version=2022-09-01-preview`).

`id` is the row's own (a UUID); `evaluation_id` is the one the API speaks, unique per loop: the
preview's client chooses it (up to 256 characters, so two keys may both call theirs "week-1"),
and /v1.0 creation, where the service chooses, gives it the row's `id`.

An evaluation is a job of the queue (task `personalizer_evaluation`, the same id), worked by the
same workers as training and /v1 evaluations, with leases, heartbeats, attempts and cancel: its
status, result and error are the job's (service/personalizer/evaluations.py).
"""

from __future__ import annotations

from datetime import datetime
from typing import Any

from sqlalchemy import JSON, ForeignKey, Index, String, UniqueConstraint
from sqlalchemy.orm import Mapped, mapped_column, relationship

from service.db import Base, UTCDateTime, utcnow
from service.queue.models import Job, JobStatus

PENDING, COMPLETED, FAILED = "pending", "completed", "failed"
"""Personalizer v1.0's `EvaluationJobStatus` values that this service uses (queued or running is
`pending`; a job cancelled, which only a deletion does, would read `failed`)."""
STATUS = {
    JobStatus.QUEUED.value: PENDING,
    JobStatus.RUNNING.value: PENDING,
    JobStatus.SUCCEEDED.value: COMPLETED,
    JobStatus.FAILED.value: FAILED,
    JobStatus.CANCELLED.value: FAILED,
}


class PersonalizerEvaluation(Base):
    __tablename__ = "personalizer_evaluations"

    id: Mapped[str] = mapped_column(ForeignKey("jobs.id", ondelete="CASCADE"), primary_key=True)
    loop_id: Mapped[str] = mapped_column(ForeignKey("personalizer_loops.id", ondelete="CASCADE"))
    evaluation_id: Mapped[str] = mapped_column(String(256))
    name: Mapped[str] = mapped_column(String(256))
    start_time: Mapped[datetime] = mapped_column(UTCDateTime())
    end_time: Mapped[datetime] = mapped_column(UTCDateTime())
    # The request as resolved at creation: the candidates (with the loop's theta copied, sparse),
    # the window's reward cut-off and the bootstrap's seed; every attempt scores the same thing.
    request: Mapped[dict[str, Any]] = mapped_column(JSON)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
    # Its queue entry, read with it (one query): status, result and error live there.
    job: Mapped[Job] = relationship(lazy="joined", innerjoin=True)

    __table_args__ = (
        UniqueConstraint("loop_id", "evaluation_id"),
        Index("ix_personalizer_evaluations_loop_id_created_at", "loop_id", "created_at"),
    )

    @property
    def status(self) -> str:
        return STATUS[self.job.status]

    @property
    def result(self) -> dict[str, Any] | None:
        return self.job.result

    @property
    def error(self) -> str | None:
        return self.job.error
