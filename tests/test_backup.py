"""`pgs backup` and `pgs restore`: a backup taken under write load restores to a sound database holding
every write acknowledged before the backup began; a restore refuses a database in use."""

from __future__ import annotations

import os
import sqlite3
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import pytest

from tests.conftest import Server, integrity, sqlite_file
from tests.waiting import wait_until

pytestmark = pytest.mark.slow  # `pgs backup` / `pgs restore` as processes, real servers


def pgs(command: str, file: Path, database_url: str) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PGS_DATABASE_URL": database_url}
    return subprocess.run(
        [sys.executable, "-m", "service.cli", command, str(file)],
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )


def sqlite_only(database_url: str) -> Path:
    return sqlite_file(
        database_url, "pgs backup and restore copy SQLite files; PostgreSQL has pg_dump and pg_restore"
    )


def test_a_backup_under_write_load_restores_every_write_acknowledged_before_it(
    database_url: str, tmp_path: Path
) -> None:
    sqlite_only(database_url)
    server = Server(database_url, args=["--workers", "0"]).start()
    decided: list[tuple[float, str]] = []  # (when acknowledged, decision id)
    rewarded: list[tuple[float, str]] = []
    stop = threading.Event()

    def client(policy_id: str) -> None:
        with httpx.Client(base_url=server.url, timeout=30) as http:
            while not stop.is_set():
                d = http.post(f"/v1/policies/{policy_id}/decisions", json={"state": [1.0]})
                assert d.status_code == 201, d.text
                decided.append((time.monotonic(), d.json()["id"]))
                r = http.post(f"/v1/decisions/{d.json()['id']}/reward", json={"reward": 1.0})
                assert r.status_code == 200, r.text
                rewarded.append((time.monotonic(), d.json()["id"]))

    backup_file = tmp_path / "backup.db"
    try:
        policies = [httpx.post(f"{server.url}/v1/policies", json={"template": "hello_world"}).json()["id"]
                    for _ in range(4)]  # fmt: skip
        threads = [threading.Thread(target=client, args=(p,)) for p in policies]
        for t in threads:
            t.start()
        wait_until(lambda: len(rewarded) >= 20, "decisions and rewards acknowledged before the backup")
        began = time.monotonic()
        done = pgs("backup", backup_file, database_url)
        ended = time.monotonic()
        # The writes go on after the backup: 5 acknowledged after it among 4 clients, one after
        # another each, so one client's second: a decision sent after the backup had ended.
        wait_until(
            lambda: sum(when > ended for when, _ in decided) >= len(threads) + 1,
            "decisions sent and acknowledged after the backup",
        )
        stop.set()
        for t in threads:
            t.join(90)
            assert not t.is_alive(), "a client thread is stuck"
        assert done.returncode == 0, done.stderr
        assert "integrity check ok" in done.stdout
    finally:
        stop.set()
        server.stop()
    assert any(when > ended for when, _ in decided), "the load did not go on through the backup"

    restored = tmp_path / "restored.db"
    done = pgs("restore", backup_file, f"sqlite:///{restored}")
    assert done.returncode == 0, done.stderr
    assert integrity(restored) == "ok"
    with sqlite3.connect(restored) as conn:
        rows = dict(conn.execute("SELECT id, reward FROM decisions").fetchall())
    before = [i for when, i in decided if when < began]
    assert before and all(i in rows for i in before)
    assert all(rows[i] == 1.0 for when, i in rewarded if when < began)
    assert len(rows) < len(decided)  # a copy of one moment, not of the end


def test_restore_refuses_a_database_in_use_and_says_why(database_url: str, tmp_path: Path) -> None:
    path = sqlite_only(database_url)
    backup_file = tmp_path / "backup.db"
    assert pgs("backup", backup_file, database_url).returncode == 0
    server = Server(database_url, args=["--workers", "0"]).start()  # idle: no request yet
    try:
        refused = pgs("restore", backup_file, database_url)
        assert refused.returncode == 1
        assert "in use" in refused.stderr and "nothing was restored" in refused.stderr
        policy = httpx.post(f"{server.url}/v1/policies", json={"template": "hello_world"})
        assert policy.status_code == 201
        assert pgs("restore", backup_file, database_url).returncode == 1
    finally:
        server.stop()
    # Stopped, the database is free: the backup (taken before the policy) replaces it.
    done = pgs("restore", backup_file, database_url)
    assert done.returncode == 0, done.stderr
    assert integrity(path) == "ok"
    with sqlite3.connect(path) as conn:
        assert conn.execute("SELECT count(*) FROM policies").fetchone()[0] == 0


def test_restore_refuses_a_file_that_is_not_a_backup(database_url: str, tmp_path: Path) -> None:
    sqlite_only(database_url)
    not_ours = tmp_path / "other.db"
    with sqlite3.connect(not_ours) as conn:
        conn.execute("CREATE TABLE t (x)")
    done = pgs("restore", not_ours, database_url)
    assert done.returncode == 1 and "not a database of this service" in done.stderr
    garbage = tmp_path / "garbage.db"
    garbage.write_bytes(b"SQLite format 3\x00" + b"\x07" * 8192)
    assert pgs("restore", garbage, database_url).returncode == 1


def test_backup_and_restore_on_postgresql_name_pg_dump_and_pg_restore(
    database_url: str, tmp_path: Path
) -> None:
    if database_url.startswith("sqlite"):
        pytest.skip("the PostgreSQL answer")
    for command, tool in (("backup", "pg_dump"), ("restore", "pg_restore")):
        done = pgs(command, tmp_path / "x.dump", database_url)
        assert done.returncode == 1
        assert f"pgs {command}: the database is PostgreSQL" in done.stderr and tool in done.stderr
        assert "docs/deployment.md" in done.stderr
