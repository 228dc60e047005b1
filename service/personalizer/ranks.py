"""The rank path: a request checked and hashed where it arrives, then served and logged in a batch.

A rank call is durable before its answer (a 201 means its event is committed), and most of its
cost used to be the database: two transactions of its own, the first of which took SQLite's write
lock only to read the loop. Here the request's own work (the checks, reading and hashing the
features) happens first, outside any transaction (`prepare`); then `write_ranks` runs, for a
whole batch of ranks in ONE transaction: it reads each loop's row once (its settings and theta's
version; theta itself from the process's cache, service/personalizer/theta.py), computes each
ranking with the settings and theta of that committed row, and inserts every event with one
statement. The HTTP route hands it to the shared writer (`RankWrite`, a kind of
service.writes.operation.Write), so that ranks share the decisions' group commit and SQLite keeps
one writer per process; the synchronous `Personalizer.rank` runs the same function in a transaction
of its own.

Nothing is half-written: an event is answered from what its transaction committed, after the
commit; a batch that fails commits nothing and its ranks are run again one by one by the writer
(or answered with the failure). A repeated eventId is refused without disturbing its batch: the
insert skips rows whose key exists (`ON CONFLICT DO NOTHING ... RETURNING`), which also settles two
API processes inserting the same id at once, and a batch's own duplicates keep the first.
"""

from __future__ import annotations

import json
import os
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Hashable, Sequence
from dataclasses import dataclass
from datetime import timedelta
from functools import lru_cache
from itertools import chain
from typing import Any, Generic, TypeVar

import numpy as np
import orjson

from service.db import utcnow
from service.personalizer import learning
from service.personalizer import theta as theta_store
from service.personalizer.errors import INTERNAL, PersonalizerError, bad_request
from service.personalizer.learning import LoopMaths
from service.rl.hashing import ActionSide, FeatureError, Featurizer, HashedFeatures, SparseRows, flatten
from service.rl.policy import BoolArray, FloatArray
from service.writes.operation import Answer, Outcome, Write
from service.writes.sql import WriteSql

MAX_ACTIONS = 50
MAX_ID_LENGTH = 256
INSERT_ROWS = 500
"""Most events of one INSERT: 7,500 parameters, within SQLite's 32,766 and PostgreSQL's 65,535."""
R = TypeVar("R")


@dataclass(frozen=True)
class RankRequest:
    context: list[dict[str, Any]]
    actions: list[dict[str, Any]]  # [{"id": str, "features": [objects]}]
    excluded: list[str]
    event_id: str | None
    defer_activation: bool


@dataclass(frozen=True)
class RankResult:
    event_id: str
    ranking: list[dict[str, Any]]
    reward_action_id: str


@dataclass(frozen=True)
class PreparedRank:
    """A checked rank request of one owner, its features hashed (which needs no loop setting)."""

    owner: str
    event_id: str
    ids: list[str]
    allowed: BoolArray
    context: HashedFeatures
    actions: list[HashedFeatures]
    defer_activation: bool
    actions_text: bytes | None
    """The actions as JSON (None when orjson cannot write them): the event's own text, and the key
    of their side of phi."""
    json: tuple[str, str, str]
    """The event's context, actions and excluded ids as JSON text, made outside the batch."""


def prepare(owner: str, request: RankRequest) -> PreparedRank:
    """The request checked (a 400 for what a client got wrong) and its features hashed."""
    check_event_id(request.event_id)
    ids = check_actions(request)
    context_text = json_bytes(request.context)
    actions_text = json_bytes(request.actions)
    try:
        context = hashed(request.context, context_text)
        actions = offered(request.actions, actions_text)
    except FeatureError as exc:
        raise bad_request(f"Features could not be read: {exc}.") from None
    excluded = set(request.excluded)
    return PreparedRank(
        owner=owner,
        event_id=request.event_id if request.event_id is not None else new_event_id(),
        ids=ids,
        allowed=np.array([i not in excluded for i in ids]),
        context=context,
        actions=actions,
        defer_activation=request.defer_activation,
        actions_text=actions_text,
        json=(
            context_text.decode() if context_text is not None else json_text(request.context),
            actions_text.decode() if actions_text is not None else json_text(request.actions),
            json_text(list(request.excluded)),
        ),
    )


def new_event_id() -> str:
    """A generated eventId: 32 hex characters, a UUID of version 7 (RFC 9562): the time in
    milliseconds, its fraction to 1/4096 (the standard's method 3), then 62 random bits.

    In time order because a rank's event is keyed by (loop_id, event_id): random ids (version 4, as
    before) put each new event at a random place of the key's index, which dirtied a page of it an
    event; the INSERT of the benchmark's batch of 16 events cost 27-36 us an event against 10 in
    time order (same rows, fresh SQLite files). The draw (`learning.event_draw`) hashes the id, so
    its order does not show in the rankings; an eventId given by the client is kept as it is."""
    ms, ns = divmod(time.time_ns(), 1_000_000)
    value = (ms << 80) | (0x7 << 76) | ((ns * 4096 // 1_000_000) << 64) | (0b10 << 62)
    return f"{value | int.from_bytes(os.urandom(8)) >> 2:032x}"


def json_bytes(value: Any) -> bytes | None:
    """The JSON text of a value (None for what orjson cannot write: huge integers, other types).

    Without OPT_NON_STR_KEYS first: the option writes string keys alike but made the text of a
    rank's actions a third slower (measured); it is needed only for another kind of key."""
    try:
        return orjson.dumps(value)
    except TypeError:
        pass
    try:
        return orjson.dumps(value, option=orjson.OPT_NON_STR_KEYS)
    except TypeError:
        return None


def offered(actions: Sequence[dict[str, Any]], text: bytes | None) -> list[HashedFeatures]:
    """The hashed features of each action (``hashed(a["features"])``), kept for the offered sets
    seen last by their JSON text (`text`, the whole list's: the event's own text).

    An application offers the same sets of actions (its catalogue, a page's candidates) again and
    again; the whole set's text, which the event needs anyway, then stands for its actions' texts
    and cache lookups. Not kept, as in `hashed`: what orjson cannot write, and a text with
    ``null`` in it (NaN and infinities are written so, and must be refused: such a set is read
    action by action), nor a text longer than `OFFERED_MAX_TEXT`. An entry is made by `hashed`,
    which reads each action's features back from their own text, a part of the whole text: the same
    text is the same entry, whatever made it."""
    if text is None or b"null" in text or len(text) > OFFERED_MAX_TEXT:
        return [hashed(a["features"]) for a in actions]
    return list(_OFFERED.get(text, lambda: tuple(hashed(a["features"]) for a in actions)))


def hashed(features: Any, text: bytes | None = None) -> HashedFeatures:
    """The hashed features of one side (a context, an action's features); the same as
    ``HashedFeatures.of(flatten(features))``, kept by JSON content (`text`, made here when not given)
    for the sides seen last.

    An application offers the same actions (its catalogue) again and again: reading and hashing
    their features was most of a rank's own work. The key is the JSON text (orjson keeps the
    order of keys and tells 1 from 1.0 and true, so equal texts are equal features; a key 1 and a
    key "1" are the same feature, as `flatten` reads keys as text). Not kept: what orjson cannot
    write and any text with ``null`` in it, since orjson writes NaN and infinities as ``null`` and
    they must be refused, never served from the cache of a real null: those are read as they come."""
    key = json_bytes(features) if text is None else text
    if key is None or b"null" in key:
        return HashedFeatures.of(flatten(features))
    return _hashed_text(key)


@lru_cache(maxsize=4096)
def _hashed_text(text: bytes) -> HashedFeatures:
    """Read back from the key itself, so that the entry is exactly what the key says."""
    features = HashedFeatures.of(flatten(orjson.loads(text)))
    for array in (*features.hashes, *features.values):
        array.flags.writeable = False  # shared by every request that offers these features
    return features


def json_text(value: Any) -> str:
    text = json_bytes(value)
    # What orjson cannot write (integers beyond 64 bits, from a Python caller): the standard library's JSON.
    return text.decode() if text is not None else json.dumps(value)


def check_event_id(event_id: str | None) -> None:
    if event_id is not None and (not event_id or len(event_id) > MAX_ID_LENGTH):
        raise bad_request(f"An eventId must have 1 to {MAX_ID_LENGTH} characters.", "eventId")


def check_actions(request: RankRequest) -> list[str]:
    """The action ids, once the actions and the excluded ids are found valid."""
    if not request.actions:
        raise bad_request("A rank request needs at least one action.", "actions")
    if len(request.actions) > MAX_ACTIONS:
        raise bad_request(
            f"A rank request may offer at most {MAX_ACTIONS} actions, not {len(request.actions)}.", "actions"
        )
    ids = [str(a["id"]) for a in request.actions]
    if any(not i or len(i) > MAX_ID_LENGTH for i in ids):
        raise bad_request(f"Every action id must have 1 to {MAX_ID_LENGTH} characters.", "actions")
    if len(set(ids)) != len(ids):
        raise bad_request("Action ids must be unique within a rank request.", "actions")
    unknown = sorted(set(request.excluded) - set(ids))
    if unknown:
        raise bad_request(
            f"excludedActions names ids that are not among the actions: {unknown}.", "excludedActions"
        )
    if set(ids) <= set(request.excluded):
        raise bad_request("Every action is excluded: there is nothing to rank.", "excludedActions")
    return ids


@dataclass(frozen=True)
class Written(Answer, Generic[R]):
    """A rank's (or a multi-slot rank's) outcome once its batch committed: the answer, or why it
    was refused."""

    result: R | None
    error: PersonalizerError | None = None


class RankWritten(Written[RankResult]):
    pass


@dataclass(frozen=True)
class RankWrite(Write):
    """A prepared rank handed to the shared writer (service/writes/writer.py)."""

    prepared: PreparedRank

    @classmethod
    def apply_all(cls, ops: Sequence[RankWrite], sql: WriteSql, rng: np.random.Generator) -> list[Outcome]:
        return list(write_ranks([op.prepared for op in ops], sql))


LOOP_GONE = "This resource's loop was removed while the rank was under way; nothing was logged. Try again."
_LOOP_COLUMNS = (
    "id, owner, bits, interactions, learning_rate, objective, baseline_kind, baseline_rate, "
    "exploration_percentage, reward_wait_seconds, learning_mode, version"
)
_EVENT_COLUMNS = (
    "loop_id, event_id, context, actions, excluded, ranking, chosen, probability, min_probability, "
    "learning_mode, policy_choice, created_at, activated_at, due_at, reward_count"
)


@dataclass(frozen=True)
class LoopRow:
    id: str
    maths: LoopMaths
    learning_mode: str
    reward_wait_seconds: float
    theta: FloatArray


def write_ranks(ranks: Sequence[PreparedRank], sql: WriteSql) -> list[RankWritten]:
    """Serve and log `ranks` inside the open transaction of `sql`; each one's outcome, in order."""
    loops = read_loops(sql, sorted({r.owner for r in ranks}))
    outcomes: list[RankWritten | None] = [None] * len(ranks)
    taken: set[tuple[str, str]] = set()
    by_loop: dict[str, list[int]] = {}
    for i, rank in enumerate(ranks):
        loop = loops.get(rank.owner)
        if loop is None:
            outcomes[i] = RankWritten(None, PersonalizerError(503, INTERNAL, LOOP_GONE))
        elif (loop.id, rank.event_id) in taken:  # the batch's own duplicate: the first one keeps it
            outcomes[i] = RankWritten(None, _used(rank.event_id))
        else:
            taken.add((loop.id, rank.event_id))
            by_loop.setdefault(rank.owner, []).append(i)
    now = utcnow()
    stamp = sql.time_param(now)
    rows: list[tuple[Any, ...]] = []
    answers: dict[tuple[str, str], tuple[int, RankResult]] = {}
    for owner, members in by_loop.items():
        loop = loops[owner]
        featurizer = loop.maths.featurizer
        # Each rank scored on its own, phi's products summed as they are made (scores_with), while
        # its arrays (100 KB for the benchmark's 10 actions) are in the CPU's cache: phi of a whole
        # batch then scores was slower, and so was making each rank's phi then its dot.
        scores = [
            featurizer.scores_with(loop.theta, ranks[i].context, _side(featurizer, ranks[i])) for i in members
        ]
        served_all = learning.serve_scores(
            loop.maths, scores, [ranks[i].allowed for i in members], loop.learning_mode,
            [ranks[i].event_id for i in members],
        )  # fmt: skip
        due = sql.time_param(now + timedelta(seconds=loop.reward_wait_seconds))
        for i, served in zip(members, served_all, strict=True):
            rank = ranks[i]
            shown = served.probabilities.tolist()
            ranked = [{"id": rank.ids[k], "probability": shown[k]} for k in served.order]
            context, actions, excluded = rank.json
            rows.append((
                loop.id, rank.event_id, context, actions, excluded, json_text(ranked), served.chosen,
                served.probability, served.min_probability, loop.learning_mode, served.policy_choice, stamp,
                None if rank.defer_activation else stamp, None if rank.defer_activation else due, 0,
            ))  # fmt: skip
            answers[(loop.id, rank.event_id)] = (
                i,
                RankResult(rank.event_id, ranked, rank.ids[served.chosen]),
            )
    inserted = _insert_events(sql, rows)
    for key, (i, result) in answers.items():
        outcomes[i] = RankWritten(result) if key in inserted else RankWritten(None, _used(key[1]))
    return [outcome for outcome in outcomes if outcome is not None]


def _phi(featurizer: Featurizer, rank: PreparedRank) -> SparseRows:
    """``phi(context, a)`` of the rank's actions, their side kept for the action sets seen last."""
    return featurizer.rows_with(rank.context, _side(featurizer, rank))


def _side(featurizer: Featurizer, rank: PreparedRank) -> ActionSide:
    return side_of(featurizer, rank.context.shape, rank.actions, rank.ids, rank.actions_text)


def phi_of(
    featurizer: Featurizer,
    context: HashedFeatures,
    actions: Sequence[HashedFeatures],
    ids: Sequence[str],
    actions_text: bytes | None,
) -> SparseRows:
    """``phi(context, a)`` of `actions`, their side kept by their JSON text (`actions_text`; None:
    not kept) for the action sets seen last."""
    return featurizer.rows_with(context, side_of(featurizer, context.shape, actions, ids, actions_text))


def side_of(
    featurizer: Featurizer,
    context_shape: tuple[tuple[str, int], ...],
    actions: Sequence[HashedFeatures],
    ids: Sequence[str],
    actions_text: bytes | None,
) -> ActionSide:
    """The actions' side of phi (Featurizer.action_side), kept by their JSON text (`actions_text`;
    None: not kept) for the action sets seen last."""
    if actions_text is None:
        return featurizer.action_side(context_shape, actions, ids)
    key = (featurizer, context_shape, tuple(ids), actions_text)
    return _SIDES.get(key, lambda: featurizer.action_side(context_shape, actions, ids))


def logged_rows(maths: LoopMaths, context: Any, actions: Sequence[dict[str, Any]]) -> SparseRows:
    """``learning.rows_of(maths, context, actions)`` of a logged event (a reward's, an activation's,
    a default reward's), its actions' half through the caches their rank filled (`offered` and
    `side_of`, by the actions' JSON text): the rows are the same numbers (``rows`` is ``rows_with``
    of ``action_side``), and a reward of an event whose actions were offered lately does not hash
    them and lay out their side of phi again (432 against 75 us at the benchmark's 10 actions of 20
    features, about a tenth of a reward's CPU). The context is hashed as it comes: each event has
    its own, and it would only push the actions' entries out of the caches."""
    text = json_bytes(actions)
    hashed_actions = offered(actions, text)
    hashed_context = HashedFeatures.of(flatten(context))
    ids = [str(a["id"]) for a in actions]
    side = side_of(maths.featurizer, hashed_context.shape, hashed_actions, ids, text)
    return maths.featurizer.rows_with(hashed_context, side)


Kept = TypeVar("Kept")


class _Recent(Generic[Kept]):
    """The values of the keys used last (a least-recently-used cache, safe across threads), of at
    most `size` keys; a value that `keep` refuses is made and not kept."""

    def __init__(self, size: int, keep: Callable[[Kept], bool] = lambda _: True) -> None:
        self.size = size
        self.keep = keep
        self._items: OrderedDict[Hashable, Kept] = OrderedDict()
        self._lock = threading.Lock()

    def get(self, key: Hashable, make: Callable[[], Kept]) -> Kept:
        with self._lock:
            value = self._items.get(key)
            if value is not None:
                self._items.move_to_end(key)
                return value
        value = make()
        if self.keep(value):
            with self._lock:
                self._items[key] = value
                while len(self._items) > self.size:
                    self._items.popitem(last=False)
        return value


SIDE_MAX_ENTRIES = 40_000
_SIDES: _Recent[ActionSide] = _Recent(64, keep=lambda side: side.hashes.shape[0] <= SIDE_MAX_ENTRIES)
"""The actions' sides of phi (Featurizer.action_side) of the action sets seen last.

An application offers the same actions (a page's candidates) again and again: their half of phi's
work is done once. Keyed by the actions' ids and JSON text (and the loop's featurizer and the
context's shape); bounded in entries and in size (a side is 24 bytes an entry of phi:
`SIDE_MAX_ENTRIES` keeps an entry of the cache under 1 MB, 64 entries under 64 MB)."""
OFFERED_MAX_TEXT = 64 * 1024
_OFFERED: _Recent[tuple[HashedFeatures, ...]] = _Recent(256)
"""The hashed actions of the offered sets seen last, by their text (`offered`): an entry is its
actions' HashedFeatures, shared with `hashed`'s own cache, and its key, at most `OFFERED_MAX_TEXT`
bytes (a numeric feature's arrays take about as much as its text: 256 entries stay under about
50 MB; the benchmark's set of 10 actions of 20 features is a 5 KB text)."""


def _used(event_id: str) -> PersonalizerError:
    return bad_request(
        f"The eventId {event_id!r} was already used by another rank call of this resource.", "eventId"
    )


def read_loops(sql: WriteSql, owners: list[str]) -> dict[str, LoopRow]:
    """The owners' loops as this transaction sees them, theta from the cache when at its version."""
    marks = ", ".join([sql.mark] * len(owners))
    sql.cursor.execute(f"SELECT {_LOOP_COLUMNS} FROM personalizer_loops WHERE owner IN ({marks})", owners)
    out = {}
    for row in sql.rows():
        interactions = (
            orjson.loads(row["interactions"]) if isinstance(row["interactions"], str) else row["interactions"]
        )
        maths = learning.maths_from({**row, "interactions": interactions})
        out[str(row["owner"])] = LoopRow(
            id=str(row["id"]),
            maths=maths,
            learning_mode=str(row["learning_mode"]),
            reward_wait_seconds=float(row["reward_wait_seconds"]),
            theta=_theta(sql, str(row["id"]), int(row["version"]), 1 << maths.bits),
        )
    return out


def _theta(sql: WriteSql, loop_id: str, version: int, dimension: int) -> FloatArray:
    """The dense theta at `version`: the process's copy, else read (version and blob in ONE
    statement, so that the copy cached is labelled with the version it really is)."""
    cached = theta_store.CACHE.get(loop_id, version, dimension)
    if cached is not None:
        return cached
    sql.cursor.execute(f"SELECT version, theta FROM personalizer_loops WHERE id = {sql.mark}", (loop_id,))
    found_version, blob = sql.cursor.fetchone()
    theta = theta_store.decode(bytes(blob or b""), dimension)
    theta_store.CACHE.put(loop_id, int(found_version), theta)
    return theta


@lru_cache(maxsize=16)
def _insert_sql(postgres: bool, n: int) -> str:
    return insert_sql("personalizer_events", _EVENT_COLUMNS, postgres, n)


@lru_cache(maxsize=32)
def insert_sql(
    table: str, columns: str, postgres: bool, n: int, json_columns: tuple[int, ...] = (2, 3, 4, 5)
) -> str:
    """An INSERT of `n` rows into `table` (a rank events' table: its key is (loop_id, event_id))
    that skips the rows whose key exists and returns the keys it inserted; the columns at
    `json_columns` are JSON text (cast on PostgreSQL)."""
    m = "%s" if postgres else "?"
    js = f"CAST({m} AS JSON)" if postgres else m
    width = len(columns.split(","))
    row = "(" + ", ".join(js if k in json_columns else m for k in range(width)) + ")"
    return (
        f"INSERT INTO {table} ({columns}) VALUES " + ", ".join([row] * n)
        + " ON CONFLICT (loop_id, event_id) DO NOTHING RETURNING loop_id, event_id"
    )  # fmt: skip


def _insert_events(sql: WriteSql, rows: list[tuple[Any, ...]]) -> set[tuple[str, str]]:
    """Insert the events whose (loop, eventId) is free; the keys of those inserted."""
    return insert_events(sql, rows, lambda n: _insert_sql(sql.postgres, n))


def insert_events(
    sql: WriteSql, rows: list[tuple[Any, ...]], statement: Callable[[int], str]
) -> set[tuple[str, str]]:
    """Insert `rows` by `statement(n)` (`insert_sql`'s, for n rows), at most `INSERT_ROWS` a
    statement; the keys of those inserted."""
    inserted: set[tuple[str, str]] = set()
    for at in range(0, len(rows), INSERT_ROWS):
        chunk = rows[at : at + INSERT_ROWS]
        sql.cursor.execute(statement(len(chunk)), list(chain.from_iterable(chunk)))
        inserted.update((str(loop_id), str(event_id)) for loop_id, event_id in sql.cursor.fetchall())
    return inserted
