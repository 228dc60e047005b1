"""PostgreSQL's connection-lost errors are 503 with Retry-After (service.errors.database_refusal),
read from the driver's own exceptions, wrapped by SQLAlchemy or not; the writer reconnects by
itself, and a COMMIT whose connection was lost is answered as of unknown outcome, not run again.

The whole service under restarts is tests/test_postgres_outage.py; these are its parts, each alone.
"""

from __future__ import annotations

import sqlite3
import time
from typing import Any

import psycopg
import psycopg.errors
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import create_engine, text
from sqlalchemy.exc import IntegrityError, OperationalError
from sqlalchemy.exc import TimeoutError as PoolTimeout

from service.app import create_app
from service.config import Settings
from service.errors import InsufficientStorage, Unavailable, connection_lost, database_refusal
from service.migrate import upgrade
from service.writes.transactions import WriterConnection
from tests.private_postgres import PrivatePostgres

BOUND = Settings.model_fields["database_timeout_seconds"].default  # the longest wait for a connection
MARGIN = 10  # a refusal takes a fraction of BOUND; a loaded machine must not make it fail the test


def test_connection_lost_errors_are_503_with_retry_after_and_other_errors_are_not() -> None:
    closed = psycopg.OperationalError("consuming input failed: server closed the connection unexpectedly")
    gone = {
        "admin_shutdown 57P01 (pg_ctl -m fast)": psycopg.errors.AdminShutdown("terminating connection"),
        "crash_shutdown 57P02": psycopg.errors.CrashShutdown("terminating connection"),
        "cannot_connect_now 57P03 (starting up)": psycopg.errors.CannotConnectNow("starting up"),
        "connection_failure 08006": psycopg.errors.ConnectionFailure("connection failure"),
        "unable to connect 08001": psycopg.errors.SqlclientUnableToEstablishSqlconnection("no"),
        "no SQLSTATE: closed without a word (-m immediate)": closed,
        "no SQLSTATE: refused": psycopg.OperationalError("connection failed: Connection refused"),
        "wrapped by SQLAlchemy": OperationalError("SELECT 1", {}, closed),
        "SQLAlchemy saw a disconnect": OperationalError(
            "SELECT 1", {}, Exception("?"), connection_invalidated=True
        ),
        "the pool's timeout": PoolTimeout("QueuePool limit of size 5 overflow 10 reached"),
    }
    for name, exc in gone.items():
        assert connection_lost(exc), name
        refusal = database_refusal(exc, retry_after=4)
        assert type(refusal) is Unavailable, name
        assert refusal.headers == {"Retry-After": "4"}, name
        assert "cannot be reached" in refusal.detail and "nothing was changed" in refusal.detail, name
    # Errors a server sent, not about the connection: a bug (500) or another refusal, as before.
    others: dict[str, BaseException] = {
        "query_canceled 57014 (an OperationalError with a SQLSTATE)": psycopg.errors.QueryCanceled("timeout"),
        "unique_violation": IntegrityError("INSERT", {}, psycopg.errors.UniqueViolation("dup")),
        "an interface error": psycopg.InterfaceError("bad use"),
        "SQLite's own OperationalError": sqlite3.OperationalError("no such table: x"),
        "the builtin TimeoutError": TimeoutError("not the pool's"),
    }
    for name, exc in others.items():
        assert not connection_lost(exc), name
        assert database_refusal(exc, retry_after=4) is None, name
    assert type(database_refusal(psycopg.errors.DiskFull("full"), retry_after=4)) is InsufficientStorage


@pytest.mark.slow  # a PostgreSQL of its own
def test_the_drivers_errors_of_a_stopped_server_are_connection_lost(
    private_postgres: PrivatePostgres,
) -> None:
    pg = private_postgres
    for mode in ("fast", "immediate"):
        conn = psycopg.connect(pg.libpq_url(), connect_timeout=2)
        conn.execute("SELECT 1")
        pg.stop(mode)  # type: ignore[arg-type]
        with pytest.raises(psycopg.OperationalError) as on_dead:
            conn.execute("SELECT 1")
        with pytest.raises(psycopg.OperationalError) as on_connect:
            psycopg.connect(pg.libpq_url(), connect_timeout=2)
        engine = create_engine(pg.url(), pool_pre_ping=True)
        with pytest.raises(OperationalError) as through_sqlalchemy, engine.connect():
            pass
        engine.dispose()
        for exc in (on_dead.value, on_connect.value, through_sqlalchemy.value):
            assert type(database_refusal(exc, retry_after=1)) is Unavailable, (mode, repr(exc))
        conn.close()
        pg.start()


@pytest.mark.slow  # a PostgreSQL of its own
def test_the_service_refuses_within_the_bound_while_postgres_is_down_and_reconnects_by_itself(
    private_postgres: PrivatePostgres,
) -> None:
    pg = private_postgres
    url = pg.create_database("pgs")
    upgrade(url)
    with TestClient(create_app(Settings(database_url=url)), raise_server_exceptions=False) as client:
        policy = client.post("/v1/policies", json={"template": "hello_world"}).json()["id"]
        decide = f"/v1/policies/{policy}/decisions"
        first = client.post(decide, json={"state": [1.0]}).json()["id"]

        # The writer's connection died with the restart; the first batch after it is not refused.
        pg.restart("fast")
        assert client.post(decide, json={"state": [1.0]}).status_code == 201

        pg.stop("immediate")
        requests = {
            "decision (writer)": lambda: client.post(decide, json={"state": [1.0]}),
            "reward (writer)": lambda: client.post(f"/v1/decisions/{first}/reward", json={"reward": 1.0}),
            "read (ORM)": lambda: client.get(f"/v1/policies/{policy}"),
            "create (ORM)": lambda: client.post("/v1/policies", json={"template": "hello_world"}),
            "job (ORM)": lambda: client.post("/v1/jobs", json={"environment": "hello_world", "epochs": 1}),
            "readyz": lambda: client.get("/readyz"),
            "metrics": lambda: client.get("/metrics"),
        }
        for name, send in requests.items():
            start = time.monotonic()
            response = send()
            assert response.status_code == 503, (name, response.text)
            assert response.headers["content-type"] == "application/problem+json", name
            assert response.headers["retry-after"] == "1", name
            assert time.monotonic() - start < MARGIN * BOUND, name  # refused, not left hanging

        pg.start()  # the same app, not restarted, serves again
        assert client.get("/readyz").status_code == 200
        assert client.post(f"/v1/decisions/{first}/reward", json={"reward": 1.0}).status_code == 200
        assert client.post(decide, json={"state": [1.0]}).status_code == 201
        assert client.get(f"/v1/policies/{policy}").json()["version"] == 1  # the refused reward did nothing


class LosesTheConnectionAfterCommit:
    """A DB-API connection whose COMMIT succeeds, then reports the connection lost, as when the
    server went away before its answer reached the client."""

    def __init__(self, raw: Any) -> None:
        self.raw = raw

    def commit(self) -> None:
        self.raw.commit()
        raise psycopg.OperationalError("consuming input failed: server closed the connection unexpectedly")

    def __getattr__(self, name: str) -> Any:
        return getattr(self.raw, name)


def test_a_commit_whose_connection_was_lost_is_answered_as_unknown_and_not_run_again(
    database_url: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    if not database_url.startswith("postgresql"):
        pytest.skip("a COMMIT's connection lost: a network database's fault")
    with TestClient(create_app(Settings(database_url=database_url)), raise_server_exceptions=False) as client:
        policy = client.post("/v1/policies", json={"template": "hello_world"}).json()["id"]
        connect = WriterConnection._connect

        def connect_lossy(self: WriterConnection) -> Any:
            raw = connect(self)
            if not isinstance(raw, LosesTheConnectionAfterCommit):
                self._raw = raw = LosesTheConnectionAfterCommit(raw)
            return raw

        monkeypatch.setattr(WriterConnection, "_connect", connect_lossy)
        response = client.post(f"/v1/policies/{policy}/decisions", json={"state": [1.0]})
        monkeypatch.undo()
        assert response.status_code == 503 and response.headers["retry-after"] == "1"
        assert "may or may not have been applied" in response.json()["detail"]
        assert client.post(f"/v1/policies/{policy}/decisions", json={"state": [1.0]}).status_code == 201
    engine = create_engine(database_url)
    with engine.connect() as conn:
        count = conn.execute(text("SELECT count(*) FROM decisions WHERE policy_id = :p"), {"p": policy})
        # The unknown one had been committed (once: it was not run again), and the next one.
        assert count.scalar_one() == 2
    engine.dispose()
