"""A real `pgs serve` for the client's tests, one per backend for the whole session, on a database of
its own (other tests empty the shared PostgreSQL one before each test), with API keys required.

With `--workers 0` jobs stay queued (the job endpoints are exercised, a 429 is reachable with two
jobs); bodies are capped at 64 KiB so that a 413 is too.
"""

from __future__ import annotations

import shutil
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from pgs_client import Client, Retry
from service.auth.keys import create_key
from service.db import make_engine, make_sessionmaker, transaction
from tests.conftest import BACKENDS, Server, create_postgres_database, drop_postgres_database

MAX_BODY_BYTES = 64 * 1024
MAX_ACTIVE_JOBS = 2
QUICK = Retry(attempts=3, backoff=0.05, max_backoff=2.0)


@dataclass(frozen=True)
class Live:
    """A running server, its database, and a key of its own."""

    server: Server
    database_url: str
    api_key: str

    @property
    def url(self) -> str:
        return self.server.url

    def client(self, *, api_key: str | None = None, retry: Retry = QUICK) -> Client:
        """A client with this server's key (`api_key=""`: none)."""
        return Client(self.url, api_key=self.api_key if api_key is None else api_key, retry=retry)


def own_database(backend: str, folder: Path, sqlite_template: Path) -> tuple[str, str | None]:
    """A migrated database for this session's server: its URL, and a PostgreSQL name to drop."""
    if backend == "sqlite":
        path = folder / "client.db"
        shutil.copy(sqlite_template, path)
        return f"sqlite:///{path}", None
    return create_postgres_database("pgs_client")


def new_key(database_url: str, name: str) -> str:
    engine = make_engine(database_url)
    try:
        with transaction(make_sessionmaker(engine)) as session:
            return create_key(session, name).token
    finally:
        engine.dispose()


@pytest.fixture(scope="session", params=BACKENDS)
def live(
    request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory, sqlite_template: Path
) -> Iterator[Live]:
    folder = tmp_path_factory.mktemp(f"live-{request.param}")
    database_url, pg_name = own_database(request.param, folder, sqlite_template)
    env = {
        "PGS_AUTH": "required",
        "PGS_MAX_BODY_BYTES": str(MAX_BODY_BYTES),
        "PGS_MAX_ACTIVE_JOBS_PER_KEY": str(MAX_ACTIVE_JOBS),
    }
    server = Server(database_url, env=env, args=["--workers", "0"], log=folder / "server.log").start()
    try:
        yield Live(server, database_url, new_key(database_url, "client-tests"))
    finally:
        server.stop()
        if pg_name is not None:
            drop_postgres_database(pg_name)
