"""The table of idempotency keys: one row per (caller, key), with the answer once there is one."""

from __future__ import annotations

from datetime import datetime

from sqlalchemy import JSON, Index, Integer, LargeBinary, String, Text
from sqlalchemy.orm import Mapped, mapped_column

from service.db import Base, UTCDateTime


class IdempotencyKey(Base):
    """A key a caller sent with a write, and what became of its request.

    In flight: `status` is null and `token` names the attempt that holds the key until
    `locked_until`. `applied_at` is set in the same transaction as the write itself (see
    service.idempotency.fence), so after a crash a row says whether its write committed. Answered:
    `status`, `headers` and `body` are the answer every retry gets again until `expires_at`."""

    __tablename__ = "idempotency_keys"

    owner: Mapped[str] = mapped_column(String(64), primary_key=True)  # the API key's id, "" without auth
    key: Mapped[str] = mapped_column(String(255), primary_key=True)
    fingerprint: Mapped[str] = mapped_column(String(64))  # sha256 of method, path, query and body
    request: Mapped[str] = mapped_column(Text)  # "POST /v1/...", for the messages of a misused key
    token: Mapped[str] = mapped_column(String(36))
    locked_until: Mapped[datetime] = mapped_column(UTCDateTime())
    applied_at: Mapped[datetime | None] = mapped_column(UTCDateTime())
    status: Mapped[int | None] = mapped_column(Integer)
    headers: Mapped[list[list[str]] | None] = mapped_column(JSON)
    body: Mapped[bytes | None] = mapped_column(LargeBinary)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime())
    expires_at: Mapped[datetime] = mapped_column(UTCDateTime())

    __table_args__ = (Index("ix_idempotency_keys_expires_at", "expires_at"),)  # the pruning chore's order
