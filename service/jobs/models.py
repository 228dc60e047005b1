"""The jobs package's own tables: a training job's figures (`training_jobs`, one row per job of the
`training` task) and its per-epoch history. The job's queue entry, its executions and the workers
are the queue's tables (service/queue/models.py); the job's training configuration is its payload.
"""

from __future__ import annotations

from datetime import datetime

from sqlalchemy import BigInteger, Boolean, Float, ForeignKey, Integer, String
from sqlalchemy.orm import Mapped, mapped_column

from service.db import Base, UTCDateTime


class TrainingJob(Base):
    """What a training job trains and how far it got; written by the API at creation and, under the
    job's lease, by its worker at every checkpoint (service/jobs/task.py).

    Where the checkpoint lives: theta goes into the job's policy (`policies.theta`, with a version
    bump, so decisions see it), the rest of the trainer's state (generator, epoch, running-mean
    window) into the queue's `jobs.checkpoint`, the figures here; all in the same transaction.
    """

    __tablename__ = "training_jobs"

    job_id: Mapped[str] = mapped_column(ForeignKey("jobs.id", ondelete="CASCADE"), primary_key=True)
    policy_id: Mapped[str] = mapped_column(ForeignKey("policies.id", ondelete="CASCADE"), index=True)
    from_policy_id: Mapped[str | None] = mapped_column(String(36))
    environment: Mapped[str] = mapped_column(String(40))
    seed: Mapped[int] = mapped_column(BigInteger)
    epochs: Mapped[int] = mapped_column(Integer)
    progress_epoch: Mapped[int] = mapped_column(Integer, default=0)
    mean_return_10: Mapped[float | None] = mapped_column(Float)
    # Training time over every attempt (checkpoints included), as the worker measured it.
    elapsed_seconds: Mapped[float] = mapped_column(Float, default=0.0)
    checkpointed_at: Mapped[datetime | None] = mapped_column(UTCDateTime())


class JobEpoch(Base):
    """One point of a job's history. The primary key makes a doubled epoch impossible."""

    __tablename__ = "job_history"

    job_id: Mapped[str] = mapped_column(ForeignKey("jobs.id", ondelete="CASCADE"), primary_key=True)
    epoch: Mapped[int] = mapped_column(Integer, primary_key=True)
    return_: Mapped[float] = mapped_column("return", Float)
    steps: Mapped[int] = mapped_column(Integer)
    reached: Mapped[bool] = mapped_column(Boolean)
    mean_return_10: Mapped[float] = mapped_column(Float)
