"""Bytes of SQLite's write-ahead log that a batch decision's rows cost, at two schema revisions.

Each COMMIT fsyncs the WAL pages its transaction dirtied, so these bytes are what the disk must
take for every decision: the table's row and its entry in each index. For each revision (by
default 0014, before migration 0015 took two indexes off the decisions, and head) a fresh SQLite
file is migrated to it, then ``--blocks`` transactions of ``--batch`` decisions (states ``[1.0]``,
as bench/http.py's batches) are written through the service's own `insert_decisions`
(service/policies/repository.py) with the automatic checkpoint off, and the WAL file's growth is
divided by the decisions. The first revision is the baseline of the same run.

    PYTHONPATH=. .venv/bin/python bench/decision_wal.py [--revisions 0014,head] [--batch 256] [--blocks 100]
"""

from __future__ import annotations

import argparse
import os
import shutil
import sqlite3
import tempfile
from datetime import UTC, datetime
from pathlib import Path

from service.migrate import upgrade
from service.policies.repository import NewDecisions, insert_decisions
from service.policies.writes import time_ordered_ids
from service.writes.sql import WriteSql


def wal_bytes_per_decision(revision: str, batch: int, blocks: int) -> float:
    workdir = Path(tempfile.mkdtemp(prefix="pgs-bench-wal-"))
    try:
        path = workdir / "pgs.db"
        upgrade(f"sqlite:///{path}", revision)
        conn = sqlite3.connect(path, isolation_level=None)
        conn.execute("PRAGMA journal_mode=WAL")
        conn.execute("PRAGMA wal_autocheckpoint=0")  # the WAL only grows: its size is what was written
        conn.execute("PRAGMA foreign_keys=OFF")  # no policy row: the decisions' parent is not the point
        sql = WriteSql(conn.cursor(), postgres=False)
        wal = Path(f"{path}-wal")
        start = wal.stat().st_size if wal.exists() else 0
        for _ in range(blocks):
            block = NewDecisions(
                policy_id="p" * 36,
                policy_version=1,
                ids=time_ordered_ids(batch),
                states=["[1.0]"] * batch,
                actions=["[1]"] * batch,
                probabilities=[0.5] * batch,
            )
            conn.execute("BEGIN IMMEDIATE")
            insert_decisions(sql, [block], sql.time_param(datetime.now(UTC)))
            conn.execute("COMMIT")
        written = wal.stat().st_size - start  # before closing: the last connection's close removes it
        conn.close()
        return written / (batch * blocks)
    finally:
        shutil.rmtree(workdir, ignore_errors=True)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--revisions", default="0014,head", help="schema revisions, the first the baseline")
    parser.add_argument("--batch", type=int, default=256, help="decisions a transaction (default 256)")
    parser.add_argument("--blocks", type=int, default=100, help="transactions a revision (default 100)")
    args = parser.parse_args(argv)
    os.environ.setdefault("PGS_LOG_LEVEL", "warning")
    revisions = [r.strip() for r in args.revisions.split(",") if r.strip()]
    baseline = None
    for revision in revisions:
        figure = wal_bytes_per_decision(revision, args.batch, args.blocks)
        baseline = baseline or figure
        print(f"revision {revision}: {figure:,.0f} WAL bytes a decision ({figure / baseline:.2f}x the first)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
