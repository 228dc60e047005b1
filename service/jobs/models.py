"""The jobs package's own table: a job's per-epoch history. The job itself, its executions and
the workers are the queue's tables (service/queue/models.py)."""

from __future__ import annotations

from sqlalchemy import Boolean, Float, ForeignKey, Integer
from sqlalchemy.orm import Mapped, mapped_column

from service.db import Base


class JobEpoch(Base):
    """One point of a job's history. The primary key makes a doubled epoch impossible."""

    __tablename__ = "job_history"

    job_id: Mapped[str] = mapped_column(ForeignKey("jobs.id", ondelete="CASCADE"), primary_key=True)
    epoch: Mapped[int] = mapped_column(Integer, primary_key=True)
    return_: Mapped[float] = mapped_column("return", Float)
    steps: Mapped[int] = mapped_column(Integer)
    reached: Mapped[bool] = mapped_column(Boolean)
    mean_return_10: Mapped[float] = mapped_column(Float)
