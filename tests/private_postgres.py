"""A PostgreSQL server of the test's own, which the test may stop, kill and restart.

The machine's shared server (tests/conftest.py, PGS_TEST_POSTGRES) serves every test and must never
be stopped; outage tests need one they own. `PrivatePostgres` runs `initdb` into a temporary folder,
then `pg_ctl start` on a free port of 127.0.0.1, with its unix socket in that folder and trust
authentication for local connections. PostgreSQL refuses to run as root, so when the tests run as
root the folder is handed to the `postgres` user and every server command runs as that user
(`runuser`). Client tools (`pg_dump`, `pg_restore`, psql) connect over TCP and run as anyone.

The folder is outside pytest's `tmp_path`, whose parents are private to the user running the tests
(mode 700): the `postgres` user could not reach a folder there.
"""

from __future__ import annotations

import contextlib
import glob
import os
import shutil
import subprocess
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Literal

import pytest
from sqlalchemy import create_engine, text

from tests.conftest import free_port  # imported lazily by conftest's fixture: no cycle

ShutdownMode = Literal["smart", "fast", "immediate"]
SERVER_USER = "postgres"


def postgres_bin() -> Path | None:
    """The newest PostgreSQL server binaries installed (`/usr/lib/postgresql/<major>/bin`), or None."""
    found = [Path(p) for p in glob.glob("/usr/lib/postgresql/*/bin") if (Path(p) / "pg_ctl").exists()]
    if not found:
        return None
    return max(found, key=lambda p: int(p.parent.name) if p.parent.name.isdigit() else 0)


class PrivatePostgres:
    """One PostgreSQL cluster in a temporary folder, on its own port; `stop()` at the end."""

    def __init__(self, bin_dir: Path) -> None:
        self.bin = bin_dir
        self.root = Path(tempfile.mkdtemp(prefix="pgs-private-pg-"))
        self.data = self.root / "data"
        self.socket_dir = self.root / "socket"
        self.log = self.root / "server.log"
        self.port = free_port()
        self.as_root = os.geteuid() == 0
        self.running = False

    # -- server commands, as the server's user -------------------------------------------------

    def _run(self, *args: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
        command = [str(self.bin / args[0]), *args[1:]]
        if self.as_root:
            command = ["runuser", "-u", SERVER_USER, "--", *command]
        done = subprocess.run(command, capture_output=True, text=True, timeout=timeout, check=False)
        if done.returncode != 0:
            raise RuntimeError(f"{args[0]} failed ({done.returncode}): {done.stderr or done.stdout}")
        return done

    def init(self) -> PrivatePostgres:
        self.socket_dir.mkdir()
        if self.as_root:
            shutil.chown(self.root, SERVER_USER)
            shutil.chown(self.socket_dir, SERVER_USER)
        self._run("initdb", "-D", str(self.data), "-U", "postgres", "--auth=trust", "--no-sync", "-E", "UTF8")
        return self

    def start(self) -> PrivatePostgres:
        options = (
            f"-p {self.port} -c listen_addresses=127.0.0.1 -c unix_socket_directories={self.socket_dir} "
            # A test cluster: the outage tests stop and kill it, they do not pull its power.
            "-c fsync=off -c full_page_writes=off -c shared_buffers=32MB -c max_connections=100"
        )
        self._run("pg_ctl", "-D", str(self.data), "-l", str(self.log), "-o", options, "-w", "-t", "60",
                  "start")  # fmt: skip
        self.running = True
        return self

    def stop(self, mode: ShutdownMode = "fast") -> None:
        """`pg_ctl stop -m MODE`: fast ends every session (57P01) and checkpoints; immediate kills
        the server's processes at once, and the next start recovers from the WAL."""
        self._run("pg_ctl", "-D", str(self.data), "-m", mode, "-w", "-t", "60", "stop")
        self.running = False

    def restart(self, mode: ShutdownMode, *, down_for: float = 0.0) -> None:
        """Stop with `mode`, stay down `down_for` seconds, start again."""
        self.stop(mode)
        time.sleep(down_for)
        self.start()

    # -- clients ----------------------------------------------------------------------------------

    def url(self, database: str = "postgres") -> str:
        return f"postgresql+psycopg://postgres@127.0.0.1:{self.port}/{database}"

    def libpq_url(self, database: str = "postgres") -> str:
        """The same address for libpq's own tools (pg_dump, pg_restore)."""
        return f"postgresql://postgres@127.0.0.1:{self.port}/{database}"

    def create_database(self, name: str) -> str:
        admin = create_engine(self.url(), isolation_level="AUTOCOMMIT")
        try:
            with admin.connect() as conn:
                conn.execute(text(f'CREATE DATABASE "{name}"'))
        finally:
            admin.dispose()
        return self.url(name)

    def tool(self, name: str) -> str:
        """The path of one of the installed client tools of the server's version (pg_dump ...)."""
        return str(self.bin / name)

    def remove(self) -> None:
        if self.running:
            # The folder goes all the same; pg_ctl said why in the test's output.
            with contextlib.suppress(RuntimeError, subprocess.TimeoutExpired):
                self.stop("immediate")
        shutil.rmtree(self.root, ignore_errors=True)


def running_private_postgres() -> Iterator[PrivatePostgres]:
    """The body of the `private_postgres` fixture (tests/conftest.py): a running server of the
    test's own, removed at the end; the test is skipped, saying why, where none can be started."""
    bin_dir = postgres_bin()
    if bin_dir is None:
        pytest.skip("no PostgreSQL server binaries (/usr/lib/postgresql/*/bin/pg_ctl) for a private server")
    if os.geteuid() == 0 and shutil.which("runuser") is None:
        pytest.skip("running as root without `runuser`: PostgreSQL refuses to run as root")
    server = PrivatePostgres(bin_dir)
    try:
        server.init().start()
        yield server
    finally:
        server.remove()
