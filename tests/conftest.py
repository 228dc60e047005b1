"""Fixtures: databases built by running the migrations, on SQLite and on PostgreSQL.

Every test that takes `database_url` runs once per backend in PGS_TEST_BACKENDS
(default "sqlite,postgresql"). SQLite tests get a fresh file copied from a migrated
template; PostgreSQL tests share one migrated database per test process (each pytest-xdist worker
has its own), emptied before each test.

Every commit waits for no disk: a test's files (pytest's temporary folders, so its SQLite files) are
in memory where the machine has a tmpfs at /dev/shm, and the PostgreSQL test databases are created
with `synchronous_commit = off`. An fsync took 3.4 ms per SQLite commit (`synchronous=FULL`, WAL)
and 3.2 ms per PostgreSQL commit on this machine's disk, against 0.01 and 0.2 ms without; the suite
commits tens of thousands of times. Neither changes what a commit means to the readers of the
database, only what a crash of the machine (or of the shared PostgreSQL server) would keep, which no
test here looks at: the tests that stop or kill a server use a private one (tests/private_postgres.py).

The `client` fixture's app is shared: building one (create_app, its lifespan, FastAPI's first
resolution of every route) costs about 150 ms, more than most tests. So each test process keeps the
apps it has built, one per distinct Settings (shared_apps), and a test that takes `client` gets its
database emptied instead of a new one: on SQLite the process's one shared file (DELETE of every
table's rows, as on PostgreSQL). Between tests the app's writer is drained and the client's
headers and cookies are reset, so a test sees an app in the state a new one would be in, its
process-wide caches aside (keyed by ids, which no two tests share).
"""

from __future__ import annotations

import functools
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
import uuid
from collections import OrderedDict
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pytest

# The service, FastAPI, SQLAlchemy and httpx are imported where they are used, not here: xdist's
# controller imports this module too, before it starts the workers, and never runs a test; with
# them here it took about 2 s more of one core before the workers began to collect.
if TYPE_CHECKING:
    from fastapi import FastAPI
    from fastapi.testclient import TestClient

    from service.config import Settings
    from tests.inprocess import InProcessClient
    from tests.private_postgres import PrivatePostgres


def pytest_collection_finish(session: pytest.Session) -> None:
    """Each test process collects its garbage as `pgs serve` does (service/gc_tuning.py): what
    importing and collecting the suite built is frozen out of the collector's sight, and the
    youngest generation is collected every 7,000 allocations. Without it the collector took
    10-13 % of a worker's CPU: every app a test process builds stays alive (FastAPI keeps its
    callables in module-level caches, about 6,800 objects an app), and each full collection
    walked them all again. Only how often the cycle search runs changes; tests of the tuning
    itself run in fresh interpreters (tests/test_gc_tuning.py)."""
    from service.gc_tuning import tune_for_serving

    tune_for_serving()


BACKENDS = [
    b.strip() for b in os.environ.get("PGS_TEST_BACKENDS", "sqlite,postgresql").split(",") if b.strip()
]
PG_SERVER = os.environ.get("PGS_TEST_POSTGRES", "postgresql+psycopg://postgres@127.0.0.1:5432")

IN_MEMORY = Path("/dev/shm")
if (
    not any(map(os.environ.get, ("TMPDIR", "TEMP", "TMP")))
    and IN_MEMORY.is_dir()
    and os.access(IN_MEMORY, os.W_OK | os.X_OK)
):
    # Where pytest's tmp_path_factory and every tempfile of this process go (module docstring),
    # unless the environment names a folder. Set on import: the root conftest is imported before any
    # temporary folder is made, in xdist's controller too (the workers' folders are made in its).
    tempfile.tempdir = str(IN_MEMORY)


def create_postgres_database(prefix: str) -> tuple[str, str]:
    """A new, migrated database on the shared PostgreSQL server, whose commits wait for no fsync
    (module docstring): its URL and its name, for drop_postgres_database."""
    from sqlalchemy import create_engine, text

    from service.migrate import upgrade

    name = f"{prefix}_{uuid.uuid4().hex[:10]}"
    admin = create_engine(f"{PG_SERVER}/postgres", isolation_level="AUTOCOMMIT")
    try:
        with admin.connect() as conn:
            conn.execute(text(f'CREATE DATABASE "{name}"'))
            conn.execute(text(f'ALTER DATABASE "{name}" SET synchronous_commit = off'))
    finally:
        admin.dispose()
    url = f"{PG_SERVER}/{name}"
    upgrade(url)
    return url, name


def drop_postgres_database(name: str) -> None:
    from sqlalchemy import create_engine, text

    admin = create_engine(f"{PG_SERVER}/postgres", isolation_level="AUTOCOMMIT")
    try:
        with admin.connect() as conn:
            conn.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
    finally:
        admin.dispose()


@pytest.fixture(scope="session")
def sqlite_template(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from service.migrate import upgrade

    path = tmp_path_factory.mktemp("template") / "pgs.db"
    upgrade(f"sqlite:///{path}")
    return path


@functools.cache
def empty_every_table() -> list[str]:
    """Every table's rows, children before parents. DELETE, not TRUNCATE: on the few rows a test
    leaves, one round trip of DELETEs takes about 1 ms where TRUNCATE's locks and new files take
    60-130 ms."""
    from service.models import Base

    return [f'DELETE FROM "{t.name}"' for t in reversed(Base.metadata.sorted_tables)]


@pytest.fixture(scope="session")
def postgres_database() -> Iterator[str]:
    """One migrated database per test process (each xdist worker has its own), dropped at the end."""
    url, name = create_postgres_database("pgs_test")
    try:
        yield url
    finally:
        drop_postgres_database(name)


@pytest.fixture(scope="session")
def postgres_emptier(postgres_database: str) -> Iterator[Callable[[], None]]:
    """Empties every table of the session's PostgreSQL database (before each test that takes it)."""
    from sqlalchemy import create_engine

    engine = create_engine(postgres_database, pool_size=1, pool_pre_ping=True)  # one connection, kept
    statements = "; ".join(empty_every_table())  # one round trip

    def empty() -> None:
        with engine.begin() as conn:
            conn.exec_driver_sql(statements)

    yield empty
    engine.dispose()


@pytest.fixture(scope="session")
def shared_sqlite(
    tmp_path_factory: pytest.TempPathFactory, sqlite_template: Path
) -> Iterator[tuple[str, Callable[[], None]]]:
    """The SQLite file of this test process's shared apps, and what empties it."""
    from sqlalchemy import create_engine

    path = tmp_path_factory.mktemp("shared") / "pgs.db"
    shutil.copy(sqlite_template, path)
    url = f"sqlite:///{path}"
    engine = create_engine(url, pool_size=1)  # one connection, kept

    def empty() -> None:
        with engine.begin() as conn:
            for statement in empty_every_table():
                conn.exec_driver_sql(statement)  # sqlite3 runs one statement per call

    yield url, empty
    engine.dispose()


@pytest.fixture(params=BACKENDS)
def database_url(request: pytest.FixtureRequest, tmp_path: Path) -> str:
    if request.param == "sqlite":
        if "shared_apps" in request.fixturenames:  # the shared apps' file (module docstring)
            url, empty = request.getfixturevalue("shared_sqlite")
            empty()
            return str(url)
        path = tmp_path / "pgs.db"
        shutil.copy(request.getfixturevalue("sqlite_template"), path)
        return f"sqlite:///{path}"
    url: str = request.getfixturevalue("postgres_database")
    request.getfixturevalue("postgres_emptier")()
    return url


@pytest.fixture
def private_postgres() -> Iterator[PrivatePostgres]:
    """A PostgreSQL server of the test's own, which it may stop and restart (tests/private_postgres.py)."""
    from tests.private_postgres import running_private_postgres

    yield from running_private_postgres()


@pytest.fixture
def make_key(database_url: str) -> Iterator[Callable[[str], str]]:
    """Creates an API key in the test's database (`pgs keys create NAME`); gives its token."""
    from service.auth.keys import create_key
    from service.db import make_sessionmaker, transaction
    from tests.engines import engine_for

    sessions = make_sessionmaker(engine_for(database_url))

    def make(name: str) -> str:
        with transaction(sessions) as session:
            return create_key(session, name).token

    yield make


_SETTINGS: dict[tuple[str, tuple[tuple[str, str], ...]], Settings] = {}  # the fixture's (below)


@pytest.fixture
def settings(database_url: str) -> Settings:
    """The service's settings for the test's database, every other field from the environment
    (PGS_*) or its default. Validated once per database URL and PGS_ environment (building them
    took 1.7 ms a test, 2 % of the fast suite's CPU); each test gets a copy of its own."""
    key = (database_url, tuple(sorted((k, v) for k, v in os.environ.items() if k.upper().startswith("PGS_"))))
    if key not in _SETTINGS:
        from service.config import Settings

        _SETTINGS[key] = Settings(database_url=database_url)
    return _SETTINGS[key].model_copy()


class SharedApps:
    """The apps this test process has built, by Settings, each in a TestClient whose lifespan runs
    until the session ends (or until it is the least recently used of more than KEEP); tests call
    it through an InProcessClient (tests/inprocess.py), one hop into the app's loop per request."""

    KEEP = 4  # the two backends' default apps and two more: each holds database connections

    def __init__(self) -> None:
        self.clients: OrderedDict[tuple[str, str], tuple[TestClient, InProcessClient]] = OrderedDict()

    @contextmanager
    def use(
        self, settings: Settings, wrap: Callable[[FastAPI], Any] | None = None
    ) -> Iterator[InProcessClient]:
        """A client of the app for `settings` (wrapped in the ASGI app `wrap` gives, if any), for one
        test: afterwards its writer is drained and the client's headers and cookies are restored."""
        import httpx

        key = (settings.model_dump_json(), "" if wrap is None else wrap.__qualname__)
        if key not in self.clients:
            from fastapi.testclient import TestClient

            from service.app import create_app
            from tests.inprocess import InProcessClient

            app = create_app(settings)
            lifespan = TestClient(app if wrap is None else wrap(app)).__enter__()
            self.clients[key] = (lifespan, InProcessClient(lifespan))
            while len(self.clients) > self.KEEP:
                self._close(*self.clients.popitem(last=False)[1])
        self.clients.move_to_end(key)
        client = self.clients[key][1]
        headers, cookies = client.headers.copy(), httpx.Cookies(client.cookies)
        try:
            yield client
        finally:
            client.portal.call(self.app_of(client).state.writer.drain)  # nothing left for the next test
            client.headers, client.cookies = headers, cookies

    @staticmethod
    def app_of(client: InProcessClient) -> FastAPI:
        from fastapi import FastAPI

        app = client.app
        while not isinstance(app, FastAPI):  # a wrapper's wrapped app is its `app`
            app = app.app  # type: ignore[attr-defined]
        return app

    @staticmethod
    def _close(lifespan: TestClient, client: InProcessClient) -> None:
        client.close()
        lifespan.__exit__(None, None, None)

    def close(self) -> None:
        while self.clients:
            self._close(*self.clients.popitem()[1])


@pytest.fixture(scope="session")
def shared_apps() -> Iterator[SharedApps]:
    """Taken by a test, directly or through a fixture: its database is the emptied shared one."""
    apps = SharedApps()
    yield apps
    apps.close()


@pytest.fixture
def client(settings: Settings, shared_apps: SharedApps) -> Iterator[InProcessClient]:
    """The app on the test's (emptied) database, in process, its lifespan running (module docstring)."""
    with shared_apps.use(settings) as c:
        yield c


def sqlite_file(database_url: str, reason: str) -> Path:
    """The SQLite file behind `database_url`; skips the test (saying why) on another database."""
    if not database_url.startswith("sqlite"):
        pytest.skip(reason)
    return Path(database_url.removeprefix("sqlite:///"))


def integrity(path: Path) -> str:
    """SQLite's `PRAGMA integrity_check` of a file: "ok" when it is whole."""
    import sqlite3

    with sqlite3.connect(path) as conn:
        return str(conn.execute("PRAGMA integrity_check").fetchone()[0])


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


START_SECONDS = 90
"""How long a test server may take to answer /healthz: seconds alone, far more on a shared machine."""


class Server:
    """A real `pgs serve` in a subprocess."""

    def __init__(
        self,
        database_url: str,
        *,
        env: dict[str, str] | None = None,
        args: list[str] | None = None,
        port: int | None = None,
        log: Path | None = None,
    ):
        self.database_url = database_url
        self.port = port or free_port()
        self.log = log  # stdout and stderr go there (appended) when given
        self.url = f"http://127.0.0.1:{self.port}"
        self.env = {**os.environ, "PGS_DATABASE_URL": database_url, "PGS_LOG_LEVEL": "warning", **(env or {})}
        self.args = args or []
        self.proc: subprocess.Popen[bytes] | None = None

    def start(self, timeout: float = START_SECONDS) -> Server:
        """Start it and wait until it answers `/healthz`; a server that does not is stopped."""
        try:
            return self._start(timeout)
        except BaseException:
            self.stop()
            raise

    def _start(self, timeout: float) -> Server:
        out = open(self.log, "ab") if self.log is not None else None  # noqa: SIM115 - the child keeps it
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "service.cli", "serve", "--port", str(self.port), *self.args],
            env=self.env,
            stdout=out,
            stderr=out,
        )
        if out is not None:
            out.close()  # the child has its own copy
        import httpx

        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                if httpx.get(f"{self.url}/healthz", timeout=1).status_code == 200:
                    return self
            except httpx.HTTPError:
                time.sleep(0.1)
            if self.proc.poll() is not None:
                raise RuntimeError(f"pgs serve exited with {self.proc.returncode}")
        raise RuntimeError(f"pgs serve did not become healthy in {timeout} s")

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


@pytest.fixture
def server(database_url: str) -> Iterator[Server]:
    srv = Server(database_url).start()
    try:
        yield srv
    finally:
        srv.stop()


# Training jobs: real worker processes with short leases, fast polls and frequent checkpoints.
FAST_QUEUE_ENV = {
    "PGS_LEASE_SECONDS": "1.5",
    "PGS_POLL_INTERVAL": "0.05",
    "PGS_CHECKPOINT_INTERVAL": "0.2",
    "PGS_RETRY_BACKOFF_SECONDS": "0.05",
}


class WorkerProcess:
    """A real `pgs worker` (or another worker module) in a subprocess."""

    def __init__(
        self,
        database_url: str,
        *,
        env: dict[str, str] | None = None,
        command: list[str] | None = None,
        log: Path | None = None,
        talks: bool = False,
    ):
        self.log = log
        self.talks = talks  # stdin and stdout are pipes to the test (`read_line`, `send_line`)
        self.env = {
            **os.environ,
            "PGS_DATABASE_URL": database_url,
            "PGS_LOG_LEVEL": "warning",
            **FAST_QUEUE_ENV,
            **(env or {}),
        }
        self.command = command or ["-m", "service.cli", "worker", "--no-migrate"]
        self.proc: subprocess.Popen[bytes] | None = None

    def start(self) -> WorkerProcess:
        out = open(self.log, "ab") if self.log is not None else None  # noqa: SIM115 - the child keeps it
        self.proc = subprocess.Popen(
            [sys.executable, *self.command], env=self.env, stderr=out,
            stdin=subprocess.PIPE if self.talks else None, stdout=subprocess.PIPE if self.talks else out,
        )  # fmt: skip
        if out is not None:
            out.close()
        return self

    def read_line(self) -> str:
        """The next line the worker prints (`talks`); "" if it exited first."""
        assert self.proc is not None and self.proc.stdout is not None
        return self.proc.stdout.readline().decode().strip()

    def send_line(self, line: str = "") -> None:
        """A line to the worker's stdin (`talks`)."""
        assert self.proc is not None and self.proc.stdin is not None
        self.proc.stdin.write(line.encode() + b"\n")
        self.proc.stdin.flush()

    @property
    def pid(self) -> int:
        assert self.proc is not None
        return self.proc.pid

    def signal(self, signum: int) -> None:
        assert self.proc is not None
        self.proc.send_signal(signum)

    def wait(self, timeout: float) -> int:
        assert self.proc is not None
        return self.proc.wait(timeout)

    def stop(self) -> None:
        if self.proc is not None and self.proc.stdin is not None:
            self.proc.stdin.close()  # a worker waiting for a line reads the end of it and goes on
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        if self.proc is not None and self.proc.stdout is not None:
            self.proc.stdout.close()


@pytest.fixture
def start_worker(database_url: str) -> Iterator[Callable[..., WorkerProcess]]:
    """Start worker processes on the test's database; every one is stopped at the end of the test."""
    started: list[WorkerProcess] = []

    def start(**kwargs: Any) -> WorkerProcess:
        worker = WorkerProcess(database_url, **kwargs).start()
        started.append(worker)
        return worker

    yield start
    for worker in started:
        worker.stop()
