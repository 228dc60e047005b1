"""Reading a policy's logged decisions for an evaluation: in chunks, by keyset, memory flat.

The window (`Window`) is fixed when the evaluation is created: decisions of the policy made in
`[since, until)`, optionally of versions `[min_version, max_version]`, rewarded (by a client or by
default) no later than `rewarded_before`, the creation time. So every pass over it, and every
retry of the evaluation, reads the same rows, in the same order (created_at, id); only retention
can take rows away meanwhile (decisions it pruned are gone; the engine then reports that the log
changed, and the attempt is retried on what is left).

Each chunk is one statement, `... AND (created_at, id) > (last row's) ORDER BY created_at, id
LIMIT n`, read through the index (policy_id, created_at, id). The statements run on the driver's
cursor, outside any transaction on SQLite (where every transaction of this service takes the write
lock, `BEGIN IMMEDIATE`: a read of a million rows would hold up every writer), and one short
transaction per chunk on PostgreSQL. The JSON columns are read as text and parsed by orjson, one
call per chunk and column (the actions by numpy's text reader, faster for their short lists).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import orjson
from numpy.typing import NDArray
from sqlalchemy import Engine

from service.evaluation.engine import LogChunk
from service.evaluation.inputs import EvaluationInputError
from service.evaluation.spool import ArraySpool

CHUNK_ROWS = 10_000
"""Decisions per chunk: large enough that a statement's fixed cost is small, small enough that a
chunk's arrays (and the driver's rows) stay a few megabytes."""


@dataclass(frozen=True)
class Window:
    """Which logged decisions of a policy an evaluation reads."""

    policy_id: str
    since: datetime | None
    until: datetime
    rewarded_before: datetime
    min_version: int | None = None
    max_version: int | None = None

    def to_json(self) -> dict[str, Any]:
        return {
            "since": self.since.isoformat() if self.since else None,
            "until": self.until.isoformat(),
            "rewarded_before": self.rewarded_before.isoformat(),
            "min_version": self.min_version,
            "max_version": self.max_version,
        }

    @classmethod
    def from_json(cls, policy_id: str, data: dict[str, Any]) -> Window:
        since = data.get("since")
        return cls(
            policy_id=policy_id,
            since=datetime.fromisoformat(since) if since else None,
            until=datetime.fromisoformat(data["until"]),
            rewarded_before=datetime.fromisoformat(data["rewarded_before"]),
            min_version=data.get("min_version"),
            max_version=data.get("max_version"),
        )


class LogReader:
    """The window's decisions on `engine`, as LogChunks (a fresh iterator per pass) or a count."""

    def __init__(self, engine: Engine, window: Window, *, chunk_rows: int = CHUNK_ROWS) -> None:
        self.engine = engine
        self.window = window
        self.chunk_rows = chunk_rows
        self.postgres = engine.dialect.name == "postgresql"
        self.mark = "%s" if self.postgres else "?"

    def _time(self, value: datetime) -> Any:
        # SQLAlchemy stores SQLite datetimes as this text (UTC); PostgreSQL takes the aware datetime.
        return value if self.postgres else value.astimezone(UTC).strftime("%Y-%m-%d %H:%M:%S.%f")

    def _where(self, *, since: bool = True) -> tuple[str, list[Any]]:
        m, w = self.mark, self.window
        sql = [f"policy_id = {m}", "reward IS NOT NULL", f"rewarded_at <= {m}", f"created_at < {m}"]
        params: list[Any] = [w.policy_id, self._time(w.rewarded_before), self._time(w.until)]
        if since and w.since is not None:
            sql.append(f"created_at >= {m}")
            params.append(self._time(w.since))
        if w.min_version is not None:
            sql.append(f"policy_version >= {m}")
            params.append(w.min_version)
        if w.max_version is not None:
            sql.append(f"policy_version <= {m}")
            params.append(w.max_version)
        return " AND ".join(sql), params

    def count(self) -> int:
        where, params = self._where()
        rows = self._fetch(f"SELECT count(*) FROM decisions WHERE {where}", params)
        return int(rows[0][0])

    def chunks(self) -> Iterator[LogChunk]:
        """One pass over the window, oldest first.

        (Fetching the next chunk in a thread while this one parses was tried: 1-1.5 s slower a
        pass of 1,000,000 on a quiet machine, the driver taking the GIL back for every row.)"""
        for rows in self._row_chunks():
            yield _chunk(rows)

    def _row_chunks(self) -> Iterator[list[Any]]:
        """The window's rows, a chunk's list at a time: the keyset walk.

        Each chunk is one statement on the index, `... AND (created_at, id) > (the last row's)
        ORDER BY created_at, id LIMIT n`; its rows end with that key, of which only the last row's
        is used. (A statement of its own for the chunk's last key, `LIMIT 1 OFFSET n - 1`, cost
        more than the two values a row carries: it read the chunk's rows a second time.)"""
        where, params = self._where()
        text = "::text" if self.postgres else ""
        m, n = self.mark, int(self.chunk_rows)
        after, after_params = "", list[Any]()
        while True:
            # After the first chunk the keyset is the only lower bound on created_at (the last row
            # read was at or after `since`): beside `created_at >= since` SQLite ranged the index
            # from `since` and skipped up to the key row by row, each chunk again (measured on
            # 600,000 rows: 0.30 s a chunk near the end, against 0.002 s on the keyset alone).
            # The LIMIT is what ends the index scan: SQLite uses one side of a row-value range as
            # the range, so a statement bounded by a key above it read on to the window's end.
            rows = self._fetch(
                f"SELECT state{text}, actions{text}, allowed{text}, probability, reward, created_at, id "
                f"FROM decisions WHERE {where}{after} ORDER BY created_at, id LIMIT {n}",
                [*params, *after_params],
            )
            if rows:
                yield rows
            if len(rows) < n:
                return
            if not after:
                where, params = self._where(since=False)
            after, after_params = f" AND (created_at, id) > ({m}, {m})", [rows[-1][5], rows[-1][6]]

    def _fetch(self, sql: str, params: list[Any]) -> list[Any]:
        raw = self.engine.raw_connection()
        try:
            cursor = raw.cursor()
            try:
                cursor.execute(sql, params)
                rows: list[Any] = list(cursor.fetchall())
            finally:
                cursor.close()
            if self.postgres:
                raw.rollback()  # the read's transaction ends with the chunk
            return rows
        finally:
            raw.close()  # back to the pool


def _json_rows(texts: list[str]) -> Any:
    """A list of JSON texts parsed with one orjson call."""
    return orjson.loads("[" + ",".join(texts) + "]")


def _index_rows(texts: list[str]) -> NDArray[np.int64]:
    """JSON arrays of integers (the chosen action of each head), one per row, as an (n, H) array.

    numpy's C reader of delimited text, on the texts without their brackets: a tenth of a second
    per 100,000 rows faster than orjson's list of lists made into an array (which builds a Python
    list per row). A row of another length, or not integers, is refused. Parsed as floats, then
    checked whole: numpy before 2.3 reads "1.5" as the int64 1 (with a DeprecationWarning)."""
    try:
        values = np.loadtxt([t[1:-1] for t in texts], delimiter=",", dtype=np.float64, ndmin=2)
    except ValueError as exc:
        raise EvaluationInputError(f"logged actions must be lists of action indices: {exc}") from exc
    actions = values.astype(np.int64)
    if not np.array_equal(actions, values):
        raise EvaluationInputError("logged actions must be lists of action indices: not integers")
    if actions.shape[0] != len(texts):  # loadtxt skips empty lines: an empty list's row
        raise EvaluationInputError("logged actions must name an action for every head")
    return actions


def _chunk(rows: list[Any]) -> LogChunk:
    n = len(rows)
    states = np.array(_json_rows([r[0] for r in rows]), dtype=np.float64)
    actions = _index_rows([r[1] for r in rows])
    allowed: list[list[list[int]] | None] = [
        orjson.loads(r[2]) if r[2] is not None and r[2] != "null" else None for r in rows
    ]
    probability = np.fromiter((r[3] for r in rows), dtype=np.float64, count=n)
    rewards = np.fromiter((r[4] for r in rows), dtype=np.float64, count=n)
    return LogChunk(
        states=states.reshape(n, -1),
        actions=actions,
        probability=probability,
        rewards=rewards,
        allowed=allowed,
    )


class Spool:
    """Every pass over the log after the first, from the first's chunks spilled to disk.

    The engine reads the window twice (the cross-fitted reward model, then the estimators), and
    reading rows out of the database and parsing their JSON was most of an evaluation's time
    (bench/evaluation.py). So the first pass writes each chunk's arrays to a file of `directory`
    as it yields them (service/evaluation/spool.py: .npy, no parsing), and later passes read those
    back: at disk speed, and exactly the rows the first pass saw, even if retention deleted some
    meanwhile. Memory stays one chunk; the disk holds the window's arrays (8 bytes a number:
    1,000,000 decisions of 20 features take about 180 MB) until the caller removes `directory`. A
    first pass that was not read to its end is not replayed: the next pass reads the database again.
    """

    def __init__(self, source: Callable[[], Iterator[LogChunk]], directory: str | Path) -> None:
        self.source = source
        self.directory = Path(directory)
        self.spilled: ArraySpool | None = None  # by a complete first pass

    def __call__(self) -> Iterator[LogChunk]:
        if self.spilled is not None:
            for states, actions, probability, rewards, allowed in self.spilled.replay():
                yield LogChunk(states, actions, probability, rewards, orjson.loads(allowed.tobytes()))
            return
        spool = ArraySpool(self.directory)
        for chunk in self.source():
            allowed = np.frombuffer(orjson.dumps(list(chunk.allowed)), dtype=np.uint8)
            spool.write([chunk.states, chunk.actions, chunk.probability, chunk.rewards, allowed])
            yield chunk
        self.spilled = spool
