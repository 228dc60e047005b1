"""Making, finding and revoking API keys.

A key is `pgs_<id>_<secret>`: 16 hex characters of id and 43 of secret (32 random bytes,
URL-safe base64). The id finds the row; the secret is compared with the stored SHA-256 by
`hmac.compare_digest`, in constant time. A plain hash (not a slow password hash) is enough
because the secret is 256 random bits, not something a person chose.
"""

from __future__ import annotations

import hashlib
import hmac
import re
import secrets
from dataclasses import dataclass

from sqlalchemy import Engine, select
from sqlalchemy.orm import Session

from service.auth.models import ApiKey
from service.db import utcnow
from service.errors import NotFound

KEY_PATTERN = re.compile(r"^pgs_([0-9a-f]{16})_([A-Za-z0-9_-]{43})$")


def _digest(secret: str) -> str:
    return hashlib.sha256(secret.encode()).hexdigest()


@dataclass(frozen=True)
class NewKey:
    key: ApiKey
    token: str  # shown once; only its hash is kept


def create_key(session: Session, name: str) -> NewKey:
    key_id = secrets.token_hex(8)
    secret = secrets.token_urlsafe(32)
    key = ApiKey(id=key_id, name=name, secret_sha256=_digest(secret), created_at=utcnow())
    session.add(key)
    session.flush()
    return NewKey(key=key, token=f"pgs_{key_id}_{secret}")


def list_keys(session: Session) -> list[ApiKey]:
    return list(session.scalars(select(ApiKey).order_by(ApiKey.created_at, ApiKey.id)))


def revoke_key(session: Session, key_id_or_name: str) -> ApiKey:
    """Revoke by id (`pgs_<id>` is accepted too) or by name, when exactly one live key has it."""
    wanted = key_id_or_name.removeprefix("pgs_")
    key = session.get(ApiKey, wanted)
    if key is None:
        named = list(session.scalars(select(ApiKey).where(ApiKey.name == key_id_or_name)))
        live = [k for k in named if k.revoked_at is None]
        if len(live) > 1:
            raise NotFound(f"{len(live)} live keys are named {key_id_or_name!r}; revoke one by its id.")
        key = live[0] if live else (named[0] if named else None)
    if key is None:
        raise NotFound(f"There is no API key {key_id_or_name!r}.")
    if key.revoked_at is None:
        key.revoked_at = utcnow()
    return key


def is_live(session: Session, key_id: str) -> bool:
    """Whether the key still exists and is not revoked (for requests that outlive their check)."""
    key = session.get(ApiKey, key_id)
    return key is not None and key.revoked_at is None


class KeyLookup:
    """Checks presented tokens against the database, on every request: a revoked key is refused
    at once, by every API process, with no cache to expire.

    The read runs on a raw DB-API connection outside any transaction on SQLite (our SQLAlchemy
    engine opens every transaction with BEGIN IMMEDIATE, which would queue this read behind the
    writer), and in a short transaction that is rolled back on PostgreSQL.
    """

    def __init__(self, engine: Engine) -> None:
        self.engine = engine
        mark = "?" if engine.dialect.paramstyle == "qmark" else "%s"
        self.sql = f"SELECT secret_sha256, revoked_at FROM api_keys WHERE id = {mark}"

    def key_id_for(self, token: str) -> str | None:
        """The key's id if `token` is a live key, else None (unknown, malformed, wrong or revoked)."""
        match = KEY_PATTERN.match(token)
        if match is None:
            return None
        key_id, secret = match.groups()
        raw = self.engine.raw_connection()
        try:
            cursor = raw.cursor()
            cursor.execute(self.sql, (key_id,))
            row = cursor.fetchone()
            cursor.close()
            raw.rollback()
        finally:
            raw.close()
        # Hash and compare also for an unknown id, so the time taken does not tell which ids exist.
        expected, revoked = (row[0], row[1]) if row is not None else ("0" * 64, None)
        matches = hmac.compare_digest(_digest(secret), expected)
        return key_id if matches and row is not None and revoked is None else None
