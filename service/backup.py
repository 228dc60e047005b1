"""`pgs backup FILE` and `pgs restore FILE` for a SQLite database; PostgreSQL has its own tools.

Backup uses SQLite's online backup API (`sqlite3.Connection.backup`) in one step: the copy is read
in ONE read transaction, so it is the database as of that transaction's start, holding every write
committed before it; in WAL mode the service's writers go on meanwhile. (A copy made in several
steps would start over whenever another process wrote, and might never end under load.) It is
written beside FILE, checked with `PRAGMA integrity_check`, and then renamed onto FILE, so a
crash never leaves a half-written FILE.

Restore refuses a database in use. "In use" is what SQLite itself knows: in WAL mode every open
connection to a database holds a shared lock on its shared-memory index, so a connection in
exclusive locking mode can begin an exclusive transaction only when no other connection, in any
process, has the database open. The API keeps one open for its whole life (`kept_open`, from the
app's lifespan) and the workers keep their pooled ones, so a running service is always seen,
idle or not. That lock is held through the restore, so nothing can open the database half-way.
"""

from __future__ import annotations

import os
import sqlite3
from collections.abc import Iterator
from contextlib import closing, contextmanager
from pathlib import Path

PG_DUMP_HINT = (
    "the database is PostgreSQL: use its own tools (docs/deployment.md, Backups): "
    'pg_dump --format=custom --file FILE "$DATABASE" to back up, '
    'pg_restore --clean --if-exists --dbname "$DATABASE" FILE to restore'
)


class BackupError(Exception):
    """A backup or restore that cannot be done; the message says why."""


def sqlite_file(database_url: str) -> Path:
    """The file of a `sqlite:///` URL; BackupError for PostgreSQL (whose tools are pg_dump and pg_restore)."""
    if not database_url.startswith("sqlite:///"):
        raise BackupError(PG_DUMP_HINT)
    return Path(database_url.removeprefix("sqlite:///"))


def integrity(conn: sqlite3.Connection) -> str:
    rows = [str(r[0]) for r in conn.execute("PRAGMA integrity_check")]
    return "ok" if rows == ["ok"] else "; ".join(rows[:5])


def backup(database_url: str, target: Path, *, busy_timeout_s: float = 30.0) -> None:
    """A consistent copy of the running service's SQLite database at `target` (see the module)."""
    source_path = sqlite_file(database_url)
    if not source_path.exists():
        raise BackupError(f"there is no database at {source_path}")
    if target.exists() and target.resolve() == source_path.resolve():
        raise BackupError(f"{target} is the database itself")
    if not target.parent.is_dir():
        raise BackupError(f"there is no folder {target.parent} to write {target.name} into")
    partial = target.with_name(target.name + ".partial")
    partial.unlink(missing_ok=True)
    with (
        closing(sqlite3.connect(source_path, timeout=busy_timeout_s)) as source,
        closing(sqlite3.connect(partial)) as copy,
    ):
        source.backup(copy)  # pages=-1: everything, in one read transaction
        copy.execute("PRAGMA journal_mode=DELETE")  # one self-contained file, no -wal beside it
        verdict = integrity(copy)
    if verdict != "ok":
        partial.unlink(missing_ok=True)
        raise BackupError(f"the copy failed its integrity check ({verdict}); {target} was not written")
    _fsync(partial)
    os.replace(partial, target)
    _fsync(target.parent)


def restore(database_url: str, source: Path) -> None:
    """Replace the database with the backup `source`, unless a process has the database open."""
    target = sqlite_file(database_url)
    if not source.is_file():
        raise BackupError(f"there is no backup at {source}")
    if not target.parent.is_dir():
        raise BackupError(f"there is no folder {target.parent} for the database {target.name}")
    with closing(sqlite3.connect(f"file:{source}?mode=ro", uri=True)) as backup_file:
        verdict = integrity(backup_file)
        if verdict != "ok":
            raise BackupError(f"{source} failed its integrity check ({verdict}); nothing was restored")
        if (
            backup_file.execute("SELECT 1 FROM sqlite_master WHERE name = 'alembic_version'").fetchone()
            is None
        ):
            raise BackupError(f"{source} is not a database of this service (it has no alembic_version table)")
        with closing(sqlite3.connect(target, timeout=0, isolation_level=None)) as dest:
            _lock_exclusively(dest, target)
            backup_file.backup(dest)  # every page of dest replaced, under the lock taken above
            verdict = integrity(dest)
    if verdict != "ok":
        raise BackupError(f"the restored database failed its integrity check ({verdict})")


def _lock_exclusively(conn: sqlite3.Connection, path: Path) -> None:
    """Take (and keep, until `conn` closes) an exclusive lock on the database, without waiting."""
    conn.execute("PRAGMA locking_mode=EXCLUSIVE")
    try:
        conn.execute("BEGIN EXCLUSIVE")
        conn.execute("COMMIT")  # in exclusive locking mode the lock outlives the transaction
    except sqlite3.OperationalError as exc:
        raise BackupError(
            f"the database {path} is in use: another process has it open (a running `pgs serve` or "
            "`pgs worker`, or another program). Stop them first; nothing was restored."
        ) from exc


@contextmanager
def kept_open(database_url: str) -> Iterator[None]:
    """SQLite: keep a connection open (having read the schema, so it holds the shared-memory lock)
    for the block, so that `restore` sees the database in use however idle the process is."""
    if not database_url.startswith("sqlite:///"):
        yield
        return
    with closing(sqlite3.connect(sqlite_file(database_url))) as conn:
        conn.execute("SELECT count(*) FROM sqlite_master").fetchone()
        yield


def _fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
