"""The evaluation's table: what was asked (the window and the candidates, snapshotted), how far
the worker got, and the result.

Its queue entry is a row of `jobs` (task `evaluation`, the same id): status, lease, attempts,
cancel, error and the result live there, so evaluations are claimed, leased, retried and cancelled
exactly as training jobs are. This row is written by the API when the evaluation is created and,
under the job's lease, by the worker (progress; the result goes into the job as it ends).
"""

from __future__ import annotations

from datetime import datetime
from typing import Any

from sqlalchemy import JSON, ForeignKey, Index, Integer
from sqlalchemy.orm import Mapped, mapped_column

from service.db import Base, UTCDateTime, utcnow


class Evaluation(Base):
    __tablename__ = "evaluations"

    id: Mapped[str] = mapped_column(ForeignKey("jobs.id", ondelete="CASCADE"), primary_key=True)
    # The policy whose logged decisions are read; deleted with it.
    policy_id: Mapped[str] = mapped_column(ForeignKey("policies.id", ondelete="CASCADE"))
    owner_id: Mapped[str | None] = mapped_column(ForeignKey("api_keys.id"))
    # The request as resolved at creation: the window with its defaults filled in, every
    # candidate's theta copied (so the evaluation scores what was asked, whatever happens to the
    # policies afterwards), the policy's shape and the seed. A retry reads the same thing.
    request: Mapped[dict[str, Any]] = mapped_column(JSON)
    # Progress as the engine reports it: decisions read so far, over every pass it makes of the
    # window (the doubly robust estimator's cross-fitting reads it twice), and that total (None
    # until the worker has counted the window).
    progress_done: Mapped[int] = mapped_column(Integer, default=0)
    progress_total: Mapped[int | None] = mapped_column(Integer)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)

    __table_args__ = (
        # A policy's evaluations, newest first (GET /v1/policies/{id}/evaluations).
        Index("ix_evaluations_policy_id_created_at", "policy_id", "created_at", "id"),
    )
