"""SQL of the policies domain.

The write path (decisions and rewards, in the shared writer's transactions: service/writes) runs
hand-written statements on the driver's cursor (`WriteSql`): it is the hot path, and SQLAlchemy's
per-statement work there cost more than the database. Reads and CRUD go through the ORM session.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from functools import lru_cache
from typing import Any

import orjson
from sqlalchemy import Connection, func, select
from sqlalchemy.orm import Session

from service.policies.models import Decision, Policy, RewardLogEntry
from service.writes.sql import WriteSql

_POLICY_COLUMNS = (
    "id, version, updated_at, state_size, feature_map, bias, n_features, heads, learning_rate, objective, "
    "derivative, training_job_id, owner_id, baseline_kind, baseline_rate, baseline_value, "
    "min_probability, reward_model_kind, reward_model_rate, reward_model_step, "
    "reward_to_go, gamma, episode_baseline, trajectories_per_update, learner"
)
"""A policy's columns for the write path, but its arrays (`POLICY_ARRAYS`, read apart: they are
most of a large policy's row, and the writer keeps them between its transactions)."""
POLICY_ARRAYS = ("theta", "reward_model_weights", "learner_state")
DECISION_COLUMNS = (
    "id, policy_id, state, actions, allowed, reward, reward_source, rewarded_at, activated_at, created_at, "
    "episode_id, step"
)


def stored_time(value: Any) -> datetime:
    """A stored time as an aware datetime (SQLite gives the text SQLAlchemy wrote, in UTC)."""
    if isinstance(value, str):
        return datetime.fromisoformat(value).replace(tzinfo=UTC)
    stamp: datetime = value if value.tzinfo is not None else value.replace(tzinfo=UTC)
    return stamp


INSERT_ROWS = 1000
"""Most rows of one INSERT: 11,000 parameters, within SQLite's 32,766 and PostgreSQL's 65,535."""
_DECISION_INSERT = (
    "INSERT INTO decisions (id, policy_id, policy_version, state, actions, allowed, probability, "
    "episode_id, step, activated_at, created_at, mode) "
)


@dataclass(frozen=True, slots=True)
class NewDecisions:
    """Decisions to insert, column by column, all of one policy at one version: a batch decision's,
    or the single decisions of one policy in a transaction. The texts are JSON.

    `probabilities` are the propensities, what an estimator weighs by: the probability with which
    each decision's action was taken (its joint probability when sampled, 1 when greedy)."""

    policy_id: str
    policy_version: int
    ids: list[str]
    states: list[str]
    actions: list[str]
    probabilities: list[float]
    allowed: list[str | None] | None = None  # None: every decision allowed every action
    episode_ids: list[str | None] | None = None  # None: no decision is an episode's step
    steps: list[int | None] | None = None  # given with episode_ids: None where that is None
    active: bool | list[bool] = True
    """Whether its reward window starts now (activated_at = created_at), for all or per decision."""
    mode: str | list[str] = "sample"
    """How its action was chosen ("sample" or "greedy"), for all or per decision."""


@lru_cache(maxsize=16)
def _insert_postgres_sql(allowed: bool, episodes: bool, active: bool | None, mode: bool) -> str:
    """PostgreSQL: the text of an INSERT of a `NewDecisions` of any number of rows, its columns
    bound as arrays (one parameter each, `_postgres_params`) and zipped back into rows by unnest:
    %(policy)s, %(version)s, %(now)s and (when `mode`: one for all) %(mode)s once, a column all
    NULL (allowed, episodes) or all active not bound at all.

    A VALUES list bound 12 parameters a row, and psycopg's work adapting them was most of the
    writer's CPU for a batch of decisions: 640 against 180 us for 16 rows (in process, the
    statement alone), and one text for every batch size lets psycopg prepare it once. The arrays
    go in binary (``%b``): psycopg's text form quotes each element through a regular expression (103-138
    against 76-82 us for the statement of 16 rows)."""
    columns = ["d.id", "%(policy)s", "%(version)s", "CAST(d.state AS JSON)", "CAST(d.actions AS JSON)",
               "NULL", "d.probability", "NULL", "NULL", "%(now)s" if active else "NULL", "%(now)s",
               "%(mode)s"]  # fmt: skip
    arrays = ["%(ids)b::text[]", "%(states)b::text[]", "%(actions)b::text[]", "%(probabilities)b::float8[]"]
    names = ["id", "state", "actions", "probability"]
    if allowed:
        columns[5] = "CAST(d.allowed AS JSON)"
        arrays.append("%(allowed)b::text[]")
        names.append("allowed")
    if episodes:
        columns[7], columns[8] = "d.episode_id", "d.step"
        arrays += ["%(episode_ids)b::text[]", "%(steps)b::int[]"]
        names += ["episode_id", "step"]
    if active is None:  # given per row
        columns[9] = "CASE WHEN d.active THEN %(now)s END"
        arrays.append("%(active)b::bool[]")
        names.append("active")
    if not mode:  # given per row
        columns[11] = "d.mode"
        arrays.append("%(modes)b::text[]")
        names.append("mode")
    return (
        _DECISION_INSERT + f"SELECT {', '.join(columns)} "
        f"FROM unnest({', '.join(arrays)}) AS d({', '.join(names)})"
    )


def _postgres_params(block: NewDecisions, now: Any) -> dict[str, Any]:
    """The parameters of `_insert_postgres_sql` for `block`."""
    params: dict[str, Any] = {
        "policy": block.policy_id, "version": block.policy_version, "now": now, "ids": block.ids,
        "states": block.states, "actions": block.actions, "probabilities": block.probabilities,
    }  # fmt: skip
    if block.allowed is not None:
        params["allowed"] = block.allowed
    if block.episode_ids is not None and block.steps is not None:
        params["episode_ids"], params["steps"] = block.episode_ids, block.steps
    if not isinstance(block.active, bool):
        params["active"] = block.active
    if isinstance(block.mode, str):
        params["mode"] = block.mode
    else:
        params["modes"] = block.mode
    return params


@lru_cache(maxsize=64)
def _insert_sqlite_sql(n: int, allowed: bool, episodes: bool, active: bool | None, mode: bool) -> str:
    """SQLite: the text of an INSERT of `n` decisions of one `NewDecisions`, whose policy, version,
    time and (when `mode`: one for all) mode are bound once (?1 to ?4) and the rest row by row from
    a VALUES list: id, state, actions, probability, then (if given) allowed, episode id and step,
    whether it is active, and its mode.

    Binding the shared values on every row, and binding NULLs at all, were two thirds of the
    statement's own time (measured without indexes: 8.3 us a row, against 2.9 this way; Python's
    sqlite3 adapts every parameter that is not exactly an int, a float or a str, None included).
    A column given for some rows only binds a sentinel no value of it can be ('' for a text, -1
    for a step) where it is NULL, and NULLIF turns it back."""
    columns = ["column1", "?1", "?2", "column2", "column3", "NULL", "column4", "NULL", "NULL",
               "?3" if active else "NULL", "?3", "?4"]  # fmt: skip
    width = 4
    if allowed:
        columns[5], width = f"NULLIF(column{width + 1}, '')", width + 1
    if episodes:
        columns[7] = f"NULLIF(column{width + 1}, '')"
        columns[8], width = f"NULLIF(column{width + 2}, -1)", width + 2
    if active is None:  # given per row
        columns[9], width = f"CASE column{width + 1} WHEN 1 THEN ?3 END", width + 1
    if not mode:  # given per row
        columns[11], width = f"column{width + 1}", width + 1
    row = "(" + ", ".join(["?"] * width) + ")"
    return _DECISION_INSERT + f"SELECT {', '.join(columns)} FROM (VALUES {', '.join([row] * n)})"


def _sqlite_params(block: NewDecisions, at: int, n: int, now: str) -> list[Any]:
    """The parameters of `_insert_sqlite_sql` for rows at..at+n of `block`: the shared ones, then
    the rows' columns interleaved by slice assignment (no tuple per row)."""
    end = at + n
    columns: list[list[Any]] = [block.ids[at:end], block.states[at:end], block.actions[at:end],
                                block.probabilities[at:end]]  # fmt: skip
    if block.allowed is not None:
        columns.append(["" if a is None else a for a in block.allowed[at:end]])
    if block.episode_ids is not None and block.steps is not None:
        columns.append(["" if e is None else e for e in block.episode_ids[at:end]])
        columns.append([-1 if s is None else s for s in block.steps[at:end]])
    if not isinstance(block.active, bool):
        columns.append([int(a) for a in block.active[at:end]])
    one_mode = isinstance(block.mode, str)
    if not one_mode:
        columns.append(list(block.mode[at:end]))
    shared: list[Any] = [block.policy_id, block.policy_version, now] + [block.mode] * one_mode
    width, first = len(columns), len(shared)
    params: list[Any] = [None] * (first + width * n)
    params[:first] = shared
    for j, column in enumerate(columns):
        params[first + j :: width] = column
    return params


# The write path's statements (the writer's kinds of the policies: writes.py, defaults.py), on the
# cursor of the writer's transaction.


def load_policies(sql: WriteSql, policy_ids: Sequence[str]) -> list[dict[str, Any]]:
    """Policy rows without their arrays, locked (PostgreSQL) in id order so that two writers never
    deadlock. NO KEY UPDATE keeps out other updaters but not inserts of decisions that reference
    them."""
    ids = sorted(set(policy_ids))
    lock = " ORDER BY id FOR NO KEY UPDATE" if sql.postgres else ""
    sql.cursor.execute(
        f"SELECT {_POLICY_COLUMNS} FROM policies WHERE id IN ({sql.marks(len(ids))}){lock}", ids
    )
    out = sql.rows()
    for record in out:
        for key in ("heads", "learner"):
            if isinstance(record[key], str):
                record[key] = orjson.loads(record[key])
    return out


def data_version(sql: WriteSql) -> int:
    """SQLite: the connection's `data_version`, which moves when another connection commits (never
    during a transaction of this one: it holds the write lock from its BEGIN IMMEDIATE)."""
    sql.cursor.execute("PRAGMA data_version")
    return int(sql.cursor.fetchone()[0])


def total_changes(sql: WriteSql) -> int:
    """SQLite: the rows this connection inserted, updated or deleted since it opened, rolled back or
    not (the driver's counter: no statement). With `data_version`, the same pair at two moments means
    that no row of the database changed in between (`UnitOfWork.load_policies`)."""
    return int(sql.cursor.connection.total_changes)


def load_policy_arrays(sql: WriteSql, policy_ids: Sequence[str]) -> dict[str, tuple[bytes | None, ...]]:
    """`POLICY_ARRAYS` of policies whose rows `load_policies` read (and locked) in this transaction."""
    ids = sorted(set(policy_ids))
    sql.cursor.execute(
        f"SELECT id, {', '.join(POLICY_ARRAYS)} FROM policies WHERE id IN ({sql.marks(len(ids))})", ids
    )
    return {
        row[0]: tuple(None if value is None else bytes(value) for value in row[1:])
        for row in sql.cursor.fetchall()
    }


def load_decisions(
    sql: WriteSql, decision_ids: Sequence[str], episode_ids: Sequence[str] = (), *, lock: bool = True
) -> dict[str, dict[str, Any]]:
    """Decisions by id, and every decision of the episodes named, in one statement (locked on
    PostgreSQL unless `lock` is false: one lock order, decisions before episodes and policies)."""
    ids, episodes = sorted(set(decision_ids)), sorted(set(episode_ids))
    where = " OR ".join(
        [f"id IN ({sql.marks(len(ids))})"] * bool(ids)
        + [f"episode_id IN ({sql.marks(len(episodes))})"] * bool(episodes)
    )
    locked = " ORDER BY id FOR UPDATE" if sql.postgres and lock else ""
    sql.cursor.execute(f"SELECT {DECISION_COLUMNS} FROM decisions WHERE {where}{locked}", ids + episodes)
    out = {}
    for record in sql.rows():
        for key in ("state", "actions", "allowed"):
            if isinstance(record[key], str):
                record[key] = orjson.loads(record[key])
        out[record["id"]] = record
    return out


def write_policies(
    sql: WriteSql, rows: list[tuple[bytes, float, bytes | None, bytes | None, int, int, int, Any, str]]
) -> None:
    """(theta, baseline_value, reward_model_weights, learner_state, version, client rewards
    added, default rewards added, updated_at, id) per policy."""
    m = sql.mark
    text = (
        f"UPDATE policies SET theta = {m}, baseline_value = {m}, reward_model_weights = {m}, "
        f"learner_state = {m}, version = {m}, "
        f"client_rewards = client_rewards + {m}, default_rewards = default_rewards + {m}, "
        f"updated_at = {m} WHERE id = {m}"
    )
    if len(rows) == 1:
        # The usual batch's one policy: on PostgreSQL, psycopg's executemany enters a pipeline of
        # its own for it, with a round trip and more of the driver's work than one statement.
        sql.cursor.execute(text, rows[0])
    elif rows:
        sql.cursor.executemany(text, rows)


def insert_decisions(sql: WriteSql, blocks: Sequence[NewDecisions], time: Any) -> None:
    """The decisions of `blocks`, created at `time` (`sql.time_param` of the transaction's time,
    converted once a batch): one INSERT per block on PostgreSQL (its columns as arrays), a
    multi-row INSERT per block and per `INSERT_ROWS` rows on SQLite (executemany stepped the
    statement once a row)."""
    for block in blocks:
        active = block.active if isinstance(block.active, bool) else None
        if sql.postgres:
            text = _insert_postgres_sql(
                block.allowed is not None, block.episode_ids is not None, active, isinstance(block.mode, str)
            )
            sql.cursor.execute(text, _postgres_params(block, time))
            continue
        for at in range(0, len(block.ids), INSERT_ROWS):
            n = min(INSERT_ROWS, len(block.ids) - at)
            text = _insert_sqlite_sql(
                n,
                block.allowed is not None,
                block.episode_ids is not None,
                active,
                isinstance(block.mode, str),
            )
            sql.cursor.execute(text, _sqlite_params(block, at, n, time))


def due_for_default(sql: WriteSql, now: datetime, limit: int) -> list[tuple[str, str, float]]:
    """(decision id, policy id, default reward) of up to `limit` decisions whose reward window
    closed: active, unrewarded, older than their policy's wait, of a policy with a default and
    not being trained. On PostgreSQL they are locked, and ones another transaction holds are
    skipped (another worker's sweep, a client's reward in flight)."""
    sql.cursor.execute(
        "SELECT id, reward_wait_seconds, default_reward FROM policies "
        "WHERE default_reward IS NOT NULL AND reward_wait_seconds IS NOT NULL AND training_job_id IS NULL"
    )
    due: list[tuple[str, str, float]] = []
    lock = " FOR UPDATE SKIP LOCKED" if sql.postgres else ""
    for policy_id, wait, default in sql.cursor.fetchall():
        if len(due) >= limit:
            break
        cutoff = sql.time_param(now - timedelta(seconds=wait))
        sql.cursor.execute(
            f"SELECT id FROM decisions WHERE policy_id = {sql.mark} AND reward IS NULL "
            f"AND activated_at IS NOT NULL AND activated_at <= {sql.mark} AND episode_id IS NULL "
            f"ORDER BY activated_at LIMIT {int(limit - len(due))}{lock}",
            (policy_id, cutoff),
        )
        due += [(row[0], policy_id, float(default)) for row in sql.cursor.fetchall()]
    return due


_MARK_POSTGRES = (
    "UPDATE decisions AS d SET reward = u.reward, reward_source = u.source, rewarded_at = %(at)s, "
    "update_version = u.version FROM unnest(%(rewards)b::float8[], %(sources)b::text[], "
    "%(versions)b::int[], %(ids)b::text[]) AS u(reward, source, version, id) "
    "WHERE d.id = u.id AND d.reward IS NULL"
)
_LOG_POSTGRES = (
    "INSERT INTO reward_log (id, policy_id, update_version, reward, source, rewarded_at) "
    "SELECT u.*, %(at)s FROM unnest(%(log_ids)b::text[], %(log_policies)b::text[], "
    "%(log_versions)b::int[], %(log_rewards)b::float8[], %(log_sources)b::text[]) AS u"
)


def record_rewards(
    sql: WriteSql,
    marked: list[tuple[float, str, int | None, str]],
    logged: list[tuple[str, str, int, float, str]],
    rewarded_at: Any,
) -> None:
    """A batch's rewards at `rewarded_at`: `marked` on their decisions, (reward, source,
    update_version, id) each (version None: a reward kept on an episode's step, whose update is
    the episode's), and `logged` in the reward log, (decision id, policy id, update_version,
    reward, source) each.

    PostgreSQL: one statement (the UPDATE a data-modifying WITH of the INSERT, which PostgreSQL
    runs once whether or not it is read), the columns as arrays (insert_decisions says why): a
    round trip, where two `executemany` were two and more of the driver's work."""
    if not marked and not logged:
        return
    if sql.postgres:
        rewards, sources, versions, ids = ([list(c) for c in zip(*marked, strict=True)] if marked
                                           else [[], [], [], []])  # fmt: skip
        log = [list(c) for c in zip(*logged, strict=True)] if logged else [[], [], [], [], []]
        params = {"at": rewarded_at, "rewards": rewards, "sources": sources, "versions": versions, "ids": ids}
        log_names = ("log_ids", "log_policies", "log_versions", "log_rewards", "log_sources")
        params.update(zip(log_names, log, strict=True))
        sql.cursor.execute(f"WITH marked AS ({_MARK_POSTGRES}) {_LOG_POSTGRES}", params)
        return
    m = sql.mark
    if marked:
        sql.cursor.executemany(
            f"UPDATE decisions SET reward = {m}, reward_source = {m}, rewarded_at = {m}, "
            f"update_version = {m} WHERE id = {m} AND reward IS NULL",
            [(reward, source, rewarded_at, version, d) for reward, source, version, d in marked],
        )
    if logged:
        sql.cursor.executemany(
            "INSERT INTO reward_log (id, policy_id, update_version, reward, source, rewarded_at) "
            f"VALUES ({m}, {m}, {m}, {m}, {m}, {m})",
            [(*row, rewarded_at) for row in logged],
        )


# Reads and CRUD, through the ORM session.


def get_policy(session: Session, policy_id: str) -> Policy | None:
    return session.get(Policy, policy_id)


def get_decision(session: Session, decision_id: str, *, for_update: bool = False) -> Decision | None:
    return session.get(Decision, decision_id, with_for_update=for_update or None)


def count_decisions(session: Session, policy_id: str) -> int:
    """The policy's recorded decisions, rewarded or not."""
    query = select(func.count()).select_from(Decision).where(Decision.policy_id == policy_id)
    pruned = session.scalar(select(Policy.pruned_decisions).where(Policy.id == policy_id)) or 0
    return (session.scalar(query) or 0) + pruned


def rewards_in_order(session: Session, policy_id: str) -> list[tuple[float, str]]:
    """The rewards a policy received and their sources, in the order they were applied (from the
    reward log, which retention keeps)."""
    rows = session.execute(
        select(RewardLogEntry.reward, RewardLogEntry.source)
        .where(RewardLogEntry.policy_id == policy_id)
        .order_by(RewardLogEntry.update_version, RewardLogEntry.rewarded_at, RewardLogEntry.id)
    ).all()
    return [(float(r), s) for r, s in rows]


def reward_counts(conn: Connection) -> tuple[int, int]:
    """All rewards applied so far, (by clients, by default), summed over the policies' counters."""
    client, default = conn.execute(
        select(
            func.coalesce(func.sum(Policy.client_rewards), 0),
            func.coalesce(func.sum(Policy.default_rewards), 0),
        )
    ).one()
    return int(client), int(default)
