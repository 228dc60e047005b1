"""Domain errors: what code below the HTTP layer raises when a client caused an error or can act on it.

It imports no web framework, so the worker processes can raise and log these without loading
FastAPI; `service.api.problems` turns them (and every other error) into RFC 9457 problem+json.
"""

from __future__ import annotations

from http import HTTPStatus
from typing import Any

PROBLEM_JSON = "application/problem+json"


class DomainError(Exception):
    """An error a client caused or can act on. Subclasses fix the status and the type."""

    status: int = 400
    slug: str = "bad-request"

    def __init__(
        self,
        detail: str,
        *,
        errors: list[dict[str, Any]] | None = None,
        headers: dict[str, str] | None = None,
    ) -> None:
        super().__init__(detail)
        self.detail = detail
        self.errors = errors
        self.headers = headers


class Unauthorized(DomainError):
    """401, with the `WWW-Authenticate: Bearer` challenge RFC 9110 asks of it."""

    status, slug = 401, "unauthorized"

    def __init__(self, detail: str) -> None:
        super().__init__(detail, headers={"WWW-Authenticate": "Bearer"})


class NotFound(DomainError):
    status, slug = 404, "not-found"


class Conflict(DomainError):
    status, slug = 409, "conflict"


class PreconditionFailed(DomainError):
    status, slug = 412, "precondition-failed"


class PreconditionRequired(DomainError):
    status, slug = 428, "precondition-required"


class InvalidInput(DomainError):
    status, slug = 422, "invalid-input"


class PayloadTooLarge(DomainError):
    status, slug = 413, "payload-too-large"


class TooManyRequests(DomainError):
    status, slug = 429, "too-many-requests"


class Unavailable(DomainError):
    status, slug = 503, "unavailable"


class InsufficientStorage(DomainError):
    """507: the database cannot grow (disk or size limit full); waiting alone does not cure it."""

    status, slug = 507, "insufficient-storage"


# What a database error means to the client who met it, by the driver's error code.
# SQLite: the primary result code (the low byte of the extended one Python's sqlite3 reports).
SQLITE_BUSY, SQLITE_LOCKED, SQLITE_FULL = 5, 6, 13
# PostgreSQL: SQLSTATE. 53100 disk_full; 53300 too_many_connections, 55P03 lock_not_available.
PG_FULL = frozenset({"53100"})
PG_TRY_AGAIN = frozenset({"53300", "55P03"})
# The server went away: class 08 (connection_exception), and the sessions it ends as it stops or
# restarts: 57P01 admin_shutdown (`pg_ctl stop -m fast`, pg_terminate_backend), 57P02 crash_shutdown
# (another backend crashed; `-m immediate`), 57P03 cannot_connect_now (starting up, shutting down).
PG_CONNECTION_CLASS = "08"
PG_GONE = frozenset({"57P01", "57P02", "57P03"})


def _named(exc: BaseException, module: str, name: str) -> bool:
    """Whether `exc` is an instance of a class `name` defined in package `module` (by name, so
    that this module imports no database library)."""
    return any(cls.__name__ == name and cls.__module__.split(".")[0] == module for cls in type(exc).__mro__)


def connection_lost(exc: BaseException) -> bool:
    """Whether `exc` says the database cannot be reached: the server stopped, restarted, or is not
    accepting connections yet, or no pooled connection came free in time.

    psycopg raises `OperationalError` with no SQLSTATE when there is no server to send one: a
    connection refused or timed out, a connection the server closed without a word (`pg_ctl stop -m
    immediate`, a crash, the network), one already closed. Every error a server sends has one."""
    if _named(exc, "sqlalchemy", "TimeoutError"):  # the pool's: no connection free in time
        return True
    if getattr(exc, "connection_invalidated", False):  # SQLAlchemy saw a disconnect
        return True
    cause = getattr(exc, "orig", None) or exc
    sqlstate = getattr(cause, "sqlstate", None)
    if isinstance(sqlstate, str):
        return sqlstate.startswith(PG_CONNECTION_CLASS) or sqlstate in PG_GONE
    return _named(cause, "psycopg", "OperationalError")


def database_refusal(exc: BaseException, *, retry_after: int) -> DomainError | None:
    """The domain error for a database error a client can act on, or None for any other.

    Either path may meet these: the writer's driver cursor raises the driver's exception, the ORM
    wraps it (SQLAlchemy's `DBAPIError.orig`, read here by name so that this module imports no
    database library). A full database is 507 (no Retry-After: it takes an operator, not time); a
    database locked beyond the busy timeout, out of connections, or gone (stopped, restarting,
    unreachable: `connection_lost`) is 503 with `Retry-After`. Either way the transaction was
    rolled back: nothing was changed. (The one exception, a connection lost during COMMIT, is the
    writer's to tell: `commit_unknown`.)"""
    cause = getattr(exc, "orig", None) or exc
    sqlite_code = getattr(cause, "sqlite_errorcode", None)
    primary = sqlite_code & 0xFF if isinstance(sqlite_code, int) else None
    sqlstate = getattr(cause, "sqlstate", None)
    if primary == SQLITE_FULL or sqlstate in PG_FULL:
        return InsufficientStorage(
            "The database is full (no space left on its disk, or at its size limit); nothing was "
            "changed. Reads still work; writes will succeed again once the operator makes room."
        )
    if primary in (SQLITE_BUSY, SQLITE_LOCKED) or sqlstate in PG_TRY_AGAIN:
        return Unavailable(
            "The database is busy (another process holds its write lock beyond the busy timeout, "
            f"or it has no connection free); nothing was changed. Try again in {retry_after} s.",
            headers={"Retry-After": str(retry_after)},
        )
    if connection_lost(exc):
        return Unavailable(
            "The database cannot be reached (it is stopped, restarting, or not answering); nothing "
            f"was changed. Try again in {retry_after} s.",
            headers={"Retry-After": str(retry_after)},
        )
    return None


def commit_unknown(*, retry_after: int) -> Unavailable:
    """503 for a write whose connection was lost while its COMMIT was under way: the server may have
    committed it before it went away, and only reading it back can tell."""
    return Unavailable(
        "The connection to the database was lost while this write was being committed, so it may or "
        "may not have been applied. Look before sending it again: a reward sent again gets 409 if the "
        f"first one was applied. Try again in {retry_after} s.",
        headers={"Retry-After": str(retry_after)},
    )


def problem_body(
    status: int, detail: str, *, slug: str | None = None, errors: list[dict[str, Any]] | None = None
) -> dict[str, Any]:
    """The RFC 9457 object: type, title, status, detail, and the field errors when there are any."""
    title = HTTPStatus(status).phrase
    body: dict[str, Any] = {
        "type": f"/problems/{slug or title.lower().replace(' ', '-')}",
        "title": title,
        "status": status,
        "detail": detail,
    }
    if errors:
        body["errors"] = errors
    return body
