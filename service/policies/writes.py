"""The policies' writes in the shared writer (service/writes): decisions and rewards, and what they answer.

An operation (`Decide`, `DecideMany`, `Reward`, `EndEpisode`) is a request's write, and the four are
one kind of the writer (`PolicyWrite`): `apply_batch` runs a batch of them in one open transaction,
reading and locking their rows together, and gives each its outcome: a `DecisionMade`, a
`RewardsApplied`, an `EpisodeEnded` (episodes.py), or the `DomainError` that refused it (unknown id,
already rewarded, divergence), which changed nothing.
Outcomes are plain data: the HTTP layer decides how they look on the wire (policies/router.py).
"""

from __future__ import annotations

import os
import time
from collections import Counter, OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import orjson
from numpy.typing import NDArray

from service.auth.identity import ANONYMOUS, Caller
from service.db import as_utc, iso_z, utcnow
from service.errors import Conflict, DomainError, InvalidInput, NotFound
from service.policies import repository as repo
from service.policies.domain import FloatArray, LivePolicy, Mask, live_state_to_bytes, theta_to_bytes
from service.policies.episode_sql import load_episodes, write_episodes
from service.policies.episodes import attach, check_join, end_episode, join
from service.policies.repository import NewDecisions, stored_time
from service.writes.operation import Answer, Outcome, Write
from service.writes.sql import WriteSql

OVERFLOW = "phi(state) @ theta overflows for this state; send smaller numbers."


class PolicyWrite(Write):
    """The writer's kind of the policies' operations: all of a batch's go to `apply_batch` together."""

    __slots__ = ()

    @classmethod
    def apply_all(cls, ops: Sequence[Operation], sql: WriteSql, rng: np.random.Generator) -> list[Outcome]:
        return apply_batch(ops, sql, rng)


@dataclass(frozen=True, slots=True)
class Decide(PolicyWrite):
    """One state to decide on: sampled (or greedy), recorded (or a dry run)."""

    policy_id: str
    state: list[float]
    greedy: bool
    record: bool
    caller: Caller = ANONYMOUS
    allowed: dict[str, list[str | int]] | None = None  # head name -> allowed labels or indices
    activate: bool = True  # False: its reward window starts at POST /v1/decisions/{id}/activate
    episode_id: str | None = None  # the open episode it is the next step of (episodes.py)


@dataclass(frozen=True, slots=True)
class DecideMany(PolicyWrite):
    """Many states of one policy (a batch decision request): all recorded together, or none.

    The same answers as one `Decide` per state, in order: the same checks, masks and floor, the
    same maths (one vectorised call), the same draws of the generator."""

    policy_id: str
    states: list[list[float]]
    greedy: bool
    record: bool
    caller: Caller = ANONYMOUS
    allowed: list[dict[str, list[str | int]] | None] | None = None  # one per state, or None: all allowed
    activate: bool = True
    episode_ids: list[str | None] | None = None  # one per state: the open episode it steps, or None

    @property
    def weight(self) -> int:
        return len(self.states)


@dataclass(frozen=True, slots=True)
class Reward(PolicyWrite):
    """Rewards for decisions of one policy, applied as ONE update averaged over them.

    One decision is the article's online step; several are its trajectory step."""

    items: list[tuple[str, float]]
    policy_id: str | None = None  # the batch form names its policy; every decision must belong to it
    caller: Caller = ANONYMOUS
    source: str = "client"  # or "default": applied by a worker when the reward window closed


@dataclass(frozen=True, slots=True)
class EndEpisode(PolicyWrite):
    """The end of an episode: its rewards (None: attached to its decisions) and overrides."""

    episode_id: str
    rewards: list[float] | None = None
    reward_to_go: bool | None = None
    gamma: float | None = None
    baseline: str | None = None
    caller: Caller = ANONYMOUS


Operation = Decide | DecideMany | Reward | EndEpisode


@dataclass(frozen=True, slots=True)
class HeadChoice:
    name: str
    index: int
    label: str
    probabilities: list[float]


@dataclass(frozen=True, slots=True)
class DecisionMade(Answer):
    id: str | None  # None for a dry run
    policy_id: str
    policy_version: int
    recorded: bool
    heads: list[HeadChoice]
    probability: float
    episode_id: str | None = None
    step: int | None = None


@dataclass(frozen=True, slots=True)
class DecisionsMade(Answer):
    """A batch's decisions, column by column (by head, then state in order): no object per decision."""

    ids: list[str] | None  # None for a dry run
    policy_id: str
    policy_version: int
    recorded: bool
    heads: list[tuple[str, list[str]]]  # each head's name and action labels
    probabilities: list[FloatArray]  # per head, (states, actions of the head), C-contiguous
    actions: list[list[int]]  # per head, per state
    joint: list[float]  # per state
    episode_ids: list[str | None] | None = None  # per state, when the batch stepped episodes
    steps: list[int | None] | None = None  # per state: its step in that episode


@dataclass(frozen=True, slots=True)
class RewardsApplied(Answer):
    policy_id: str
    policy_version: int
    count: int
    mean_reward: float
    delays: list[float]
    """Seconds from each decision's activation (or creation, if never activated) to this reward."""
    attached: bool = False
    """The rewards were attached to steps of open episodes: no update (their episodes' ends make it)."""


def time_ordered_id() -> str:
    """A UUID version 7 (RFC 9562): 48 bits of Unix milliseconds, then 74 random bits.

    Decision ids are the primary key of the largest table. Random (version 4) ids put each new
    row on a random page of that index, so a batch of 16 decisions dirtied some 16 pages and
    every commit wrote and fsynced all of them (measured on a 32k-row table: COMMIT 0.8 ms; with
    these ids, which land at the index's right edge, 0.26 ms), and the gap grows with the table."""
    return _v7_text((time.time_ns() // 1_000_000) << 80 | _V7, os.urandom(10))


BULK_IDS = 12
_V7 = 0x7 << 76 | 0x2 << 62  # the version 7 and the RFC 4122 variant


def _v7_text(head: int, random: bytes) -> str:
    """The id of `head` (the milliseconds, shifted, with `_V7`) and 10 `random` bytes (80 bits, of
    which 74 are used: 12 after the version, 62 after the variant), as canonical text, formatted
    directly (uuid.UUID would cost twice as much per decision)."""
    rand = int.from_bytes(random, "big")
    h = f"{head | (rand >> 68) << 64 | (rand & 0x3FFF_FFFF_FFFF_FFFF):032x}"
    return f"{h[:8]}-{h[8:12]}-{h[12:16]}-{h[16:20]}-{h[20:]}"


def time_ordered_ids(n: int) -> list[str]:
    """`n` ids of `time_ordered_id`'s form and millisecond, made in bulk (a batch decision makes up
    to PGS_MAX_BATCH of them: one at a time, they were a fifth of its time in the writer): the
    bytes set with numpy, their hex digits from one `bytes.hex`, placed around the dashes with
    numpy, and the ids cut from one text at a separator. Below `BULK_IDS` (the single decisions
    of a batch, often 8 to 16) numpy's work, some 30 us whatever n, costs more than formatting
    each id, its random bits cut from one `os.urandom` (a system call per id was 2 us of its
    3: measured, 10 ids in 22 us against 32 in bulk and 39 one `time_ordered_id` at a time)."""
    if n < BULK_IDS:
        head, bits = (time.time_ns() // 1_000_000) << 80 | _V7, os.urandom(10 * n)
        return [_v7_text(head, bits[at : at + 10]) for at in range(0, 10 * n, 10)]
    raw = bytearray(os.urandom(16 * n))
    view = np.frombuffer(raw, dtype=np.uint8).reshape(n, 16)
    view[:, :6] = np.frombuffer((time.time_ns() // 1_000_000).to_bytes(6, "big"), dtype=np.uint8)
    view[:, 6] = 0x70 | (view[:, 6] & 0x0F)  # version 7, then 12 random bits
    view[:, 8] = 0x80 | (view[:, 8] & 0x3F)  # the RFC 4122 variant, then 62 random bits
    digits = np.frombuffer(raw.hex().encode(), dtype=np.uint8).reshape(n, 32)
    text = np.empty((n, 37), dtype=np.uint8)
    text[:, [8, 13, 18, 23]], text[:, 36] = ord("-"), ord(",")
    for at, (start, end) in zip(
        (0, 9, 14, 19, 24), ((0, 8), (8, 12), (12, 16), (16, 20), (20, 32)), strict=True
    ):
        text[:, at : at + end - start] = digits[:, start:end]
    return text.tobytes()[:-1].decode("ascii").split(",")


class UnitOfWork:
    """What one transaction of the writer has read and will write."""

    def __init__(self, sql: WriteSql) -> None:
        self.sql = sql
        self.policies: dict[str, LivePolicy] = {}
        self.decisions: dict[str, dict[str, Any]] = {}
        self.new_decisions: list[NewDecisions] = []
        self.rewarded: dict[str, tuple[float, str, int | None]] = {}  # version None: no update (yet)
        self.episodes: dict[str, dict[str, Any]] = {}
        self.changed_episodes: set[str] = set()
        self.logged: list[tuple[str, str, int, float, str]] = []  # episode updates' reward log
        self.now = utcnow()  # the transaction's time
        self.stamp = sql.time_param(self.now)  # ...as a statement's parameter (its text, on SQLite)
        self.keys: dict[str, tuple[Any, ...]] = {}  # each policy's KeptArrays.key, as read
        self.rows: dict[str, dict[str, Any]] = {}  # each policy's columns but its arrays, as read
        self.data_version: int | None = None  # SQLite: repository.data_version, once policies are read

    def prefetch(
        self, decides: list[Decide | DecideMany], rewards: list[Reward], ends: Sequence[EndEpisode] = ()
    ) -> None:
        """Read (and on PostgreSQL lock) every row the batch needs, a statement per table, in the
        order episode_sql.py gives: decisions, episodes, policies."""
        decision_ids = [d for op in rewards for d, _ in op.items]
        ended = [op.episode_id for op in ends]
        if decision_ids or ended:
            self.decisions = repo.load_decisions(self.sql, decision_ids, ended)
        joined = {op.episode_id for op in decides if isinstance(op, Decide) and op.episode_id is not None}
        joined |= {e for op in decides if isinstance(op, DecideMany) for e in op.episode_ids or () if e}
        episode_ids = joined | set(ended)
        episode_ids |= {r["episode_id"] for r in self.decisions.values() if r["episode_id"] is not None}
        if episode_ids:
            self.episodes = load_episodes(self.sql, list(episode_ids))
        policy_ids = {op.policy_id for op in decides} | {r["policy_id"] for r in self.decisions.values()}
        policy_ids |= {e["policy_id"] for e in self.episodes.values()}
        if policy_ids:
            self.load_policies(list(policy_ids))

    def load_policies(self, policy_ids: list[str]) -> None:
        """The policies, their arrays from what the writer's connection kept where the row is
        unchanged since (`KeptArrays`), else read; the policy itself kept where every column read
        is as it was (`KeptArrays.live`)."""
        kept = KeptArrays.of(self.sql)
        if self._kept_as_they_are(kept, policy_ids):
            return
        rows = repo.load_policies(self.sql, policy_ids)
        self.keys = {row["id"]: KeptArrays.key(row) for row in rows}
        found = {row["id"]: kept.get(row["id"], self.keys[row["id"]]) for row in rows}
        missing = [policy_id for policy_id, arrays in found.items() if arrays is None]
        read = repo.load_policy_arrays(self.sql, missing) if missing else {}
        for row in rows:
            live = kept.live_policy(row) if found[row["id"]] is not None else None
            self.rows[row["id"]] = dict(row)  # the columns as read, before the arrays join them
            if live is not None:
                live.dirty = False  # written by the transaction that kept it
                self.policies[row["id"]] = live
                continue
            arrays = found[row["id"]] or read[row["id"]]
            row.update(zip(repo.POLICY_ARRAYS, arrays, strict=True))
            self.policies[row["id"]] = LivePolicy.from_row(row)

    def _kept_as_they_are(self, kept: KeptArrays, policy_ids: list[str]) -> bool:
        """SQLite: take the kept policies without reading their rows when no row of the database
        changed since the last transaction of this connection that kept them (`KeptArrays.mark`):
        another connection's commit moves `data_version`, any write of this one `total_changes`.
        (PostgreSQL's SELECT also locks the rows: it is always made.)"""
        if self.sql.postgres:
            return False
        self.data_version = repo.data_version(self.sql)
        mark = (self.data_version, repo.total_changes(self.sql))
        if mark != kept.mark or any(p not in kept.live for p in policy_ids):
            return False
        for policy_id in policy_ids:
            columns, live = kept.live[policy_id]
            key = KeptArrays.key(columns)
            if kept.get(policy_id, key) is None:  # the arrays were dropped (the kept numbers' bound)
                return False
            self.keys[policy_id], self.rows[policy_id] = key, columns
        for policy_id in policy_ids:
            live = kept.live[policy_id][1]
            live.dirty = False  # written by the transaction that kept it
            self.policies[policy_id] = live
        return True

    def policy(self, policy_id: str) -> LivePolicy:
        policy = self.policies.get(policy_id)
        if policy is None:
            raise NotFound(f"There is no policy {policy_id}.")
        return policy

    def flush(self) -> None:
        now = self.stamp
        by_source = Counter((self.decisions[d]["policy_id"], s) for d, (_, s, _) in self.rewarded.items())
        dirty = [p for p in self.policies.values() if p.dirty]
        repo.write_policies(
            self.sql,
            [(theta_to_bytes(p.theta), p.baseline_value,
              None if p.reward_model_weights is None else theta_to_bytes(p.reward_model_weights),
              None if p.learner_state is None else live_state_to_bytes(p.learner_state),
              p.version, by_source[(p.id, "client")],
              by_source[(p.id, "default")], now, p.id) for p in dirty]
        )  # fmt: skip
        repo.insert_decisions(self.sql, self.new_decisions, now)
        repo.record_rewards(
            self.sql,
            [(reward, source, version, d) for d, (reward, source, version) in self.rewarded.items()],
            [(d, self.decisions[d]["policy_id"], version, reward, source)
             for d, (reward, source, version) in self.rewarded.items() if version is not None]
            + self.logged,
            now,
        )  # fmt: skip
        write_episodes(self.sql, [self.episodes[e] for e in sorted(self.changed_episodes)])
        kept = KeptArrays.of(self.sql)
        for p in self.policies.values():  # as this transaction leaves them (kept only if it commits)
            version, updated, *kinds = self.keys[p.id]
            key = (p.version, now, *kinds) if p.dirty else (version, updated, *kinds)
            kept.put(p.id, key, (p.theta, p.reward_model_weights, p.learner_state))
            # The columns as the next batch will read them if nothing else writes the row: as read,
            # or with what this batch's UPDATE sets (write_policies); another value is a miss.
            columns = self.rows[p.id]
            if p.dirty:
                written = {"version": p.version, "updated_at": now, "baseline_value": p.baseline_value}
                columns = {**columns, **written}
            kept.live[p.id] = (columns, p)
        if not self.sql.postgres:  # the last write of this transaction's policies is above
            version = self.data_version  # as read at the start: nobody else commits meanwhile
            kept.mark = None if version is None else (version, repo.total_changes(self.sql))


class KeptArrays:
    """The arrays of the policies the writer's connection read or wrote (theta, the reward model's
    weights, the learner's state), kept between its transactions (`WriteSql.kept`, emptied when a
    transaction fails), so that a batch reads a policy's row without them when it is unchanged.

    They are most of a large policy's row (100,000 parameters: 2.4 MB with a normalised learner's
    state), and reading and decoding them was a fixed cost of every batch. An entry is used only
    for the row it was kept for: the same version (every change of theta counts one), the same
    `updated_at` (every write of the row sets it: a PATCH resets the learner's state or the reward
    model's weights without a new version) and the same learner and reward model kinds. At most
    `MAX_NUMBERS` numbers are kept, the least recently used dropped first."""

    SLOT = "policies.kept_arrays"
    MAX_NUMBERS = 8_000_000  # 64 MB of float64

    def __init__(self) -> None:
        self.entries: OrderedDict[str, tuple[tuple[Any, ...], tuple[Any, Any, Any], int]] = OrderedDict()
        self.numbers = 0
        # The `LivePolicy` as a committed transaction left it, with the columns it stands for (as
        # read, and as that transaction wrote them): a batch that reads the same columns again uses
        # it as it is, its derived parts (maths, feature maps, floor, theta as plain floats) made.
        # Building it again from the row took 28 us of the 200-300 us of CPU a batch of one
        # decision costs (docs/benchmarks.md, issue 24). Only beside its arrays' entry, so dropped
        # with it.
        self.live: dict[str, tuple[dict[str, Any], LivePolicy]] = {}
        # SQLite: (`repository.data_version`, `repository.total_changes`) at the end of the last
        # transaction that kept policies, whose rows a batch that finds the same pair needs not read
        # again (UnitOfWork.load_policies).
        self.mark: tuple[int, int] | None = None

    def live_policy(self, row: dict[str, Any]) -> LivePolicy | None:
        """The kept policy of `row` if every column of `row` (all but the arrays) is as it was."""
        entry = self.live.get(row["id"])
        return entry[1] if entry is not None and entry[0] == row else None

    @classmethod
    def of(cls, sql: WriteSql) -> KeptArrays:
        kept = sql.kept.get(cls.SLOT)
        if kept is None:
            kept = sql.kept[cls.SLOT] = cls()
        return kept

    @staticmethod
    def key(row: dict[str, Any]) -> tuple[Any, ...]:
        """What must not have changed since the arrays were kept, of a row `load_policies` read."""
        return (
            row["version"],
            row["updated_at"],
            (row["learner"] or {}).get("kind"),
            row["reward_model_kind"],
        )

    def get(self, policy_id: str, key: tuple[Any, ...]) -> tuple[Any, Any, Any] | None:
        entry = self.entries.get(policy_id)
        if entry is None or entry[0] != key:
            return None
        self.entries.move_to_end(policy_id)
        return entry[1]

    def put(self, policy_id: str, key: tuple[Any, ...], arrays: tuple[Any, Any, Any]) -> None:
        self.live.pop(policy_id, None)  # the caller keeps the policy again if it is unchanged
        old = self.entries.pop(policy_id, None)
        if old is not None:
            self.numbers -= old[2]
        theta, weights, state = arrays
        size = (
            theta.size + (0 if weights is None else weights.size) + (0 if state is None else 2 * theta.size)
        )
        self.entries[policy_id] = (key, arrays, size)
        self.numbers += size
        while self.numbers > self.MAX_NUMBERS and len(self.entries) > 1:
            dropped_id, (_, _, dropped) = self.entries.popitem(last=False)
            self.live.pop(dropped_id, None)
            self.numbers -= dropped


def apply_batch(ops: Sequence[Operation], sql: WriteSql, rng: np.random.Generator) -> list[Outcome]:
    """Run a batch inside an open transaction: decisions first (grouped by policy, computed as
    batches), then batch decisions, then rewards and ends in arrival order. The operations of a
    batch were all in flight at once, so any order is a valid one."""
    outcomes: list[Outcome | None] = [None] * len(ops)
    decides: dict[str, list[tuple[int, Decide]]] = {}
    many: list[tuple[int, DecideMany]] = []
    others: list[tuple[int, Reward | EndEpisode]] = []
    for i, op in enumerate(ops):
        if isinstance(op, Decide):
            decides.setdefault(op.policy_id, []).append((i, op))
        elif isinstance(op, DecideMany):
            many.append((i, op))
        else:
            others.append((i, op))
    uow = UnitOfWork(sql)
    uow.prefetch(
        [*(op for group in decides.values() for _, op in group), *(op for _, op in many)],
        [op for _, op in others if isinstance(op, Reward)],
        [op for _, op in others if isinstance(op, EndEpisode)],
    )
    for group in decides.values():
        results = decide_together(uow, [op for _, op in group], rng)
        for (i, _), outcome in zip(group, results, strict=True):
            outcomes[i] = outcome
    for i, batch in many:
        try:
            outcomes[i] = decide_many(uow, batch, rng)
        except DomainError as exc:
            outcomes[i] = exc
    for i, op in others:
        try:
            outcomes[i] = apply_rewards(uow, op) if isinstance(op, Reward) else end_episode(uow, op, uow.now)
        except DomainError as exc:
            outcomes[i] = exc
    uow.flush()
    return _every(outcomes)


def decide_many(uow: UnitOfWork, op: DecideMany, rng: np.random.Generator) -> DecisionsMade:
    """A batch decision: every state checked as a single decision's would be (the first at fault
    refuses the whole batch, naming its index), then decided in one call and recorded together."""
    policy = uow.policy(op.policy_id)
    if not op.caller.owns(policy.owner_id):
        raise NotFound(f"There is no policy {policy.id}.")  # another key's: not found either
    size, wrong = policy.state_size, None
    if set(map(len, op.states)) != {size}:  # at C speed: a loop in Python was a tenth of a batch's time
        wrong = next(i for i, state in enumerate(op.states) if len(state) != size)
    masks: list[Mask] = [None] * len(op.states)
    try:
        if wrong is not None:
            policy.check_state(op.states[wrong])  # raises, with the single decision's words
        for index, given in enumerate(op.allowed or ()):
            wrong = index
            masks[index] = policy.mask_of(given)
    except InvalidInput as exc:
        raise _at_index(exc, wrong or 0) from None
    for index, episode_id in enumerate(op.episode_ids or ()):
        if episode_id is not None:
            try:
                check_join(uow, episode_id, policy, record=op.record)
            except InvalidInput as exc:
                raise _at_index(exc, index) from None
    n = len(op.states)
    given_masks = None if op.allowed is None else masks  # None: the engine skips every mask at once
    ok, prs, actions, joint = policy.decide_columns(op.states, [op.greedy] * n, rng, given_masks)
    if not all(ok):
        raise _at_index(InvalidInput(OVERFLOW), ok.index(False))
    joint_list = joint.tolist()
    ids = None
    episodes = op.episode_ids
    steps: list[int | None] | None = None if episodes is None else [None] * n
    if op.record:
        ids = time_ordered_ids(n)
        if episodes is not None and steps is not None:
            per_state = actions.tolist()  # each state's action of every head
            for index, (d, episode_id) in enumerate(zip(ids, episodes, strict=True)):
                if episode_id is not None:  # a step, in the order of `states`, as _record takes one
                    steps[index] = join(uow, episode_id, uow.now)
                    uow.decisions[d] = {
                        "id": d, "policy_id": policy.id, "state": op.states[index],
                        "actions": per_state[index], "allowed": masks[index], "reward": None,
                        "reward_source": None, "episode_id": episode_id, "step": steps[index],
                    }  # fmt: skip
        json_param = uow.sql.json_param
        propensities = [1.0] * n if op.greedy else joint_list  # a greedy action was certain
        uow.new_decisions.append(NewDecisions(
            policy.id, policy.version, ids, json_texts(op.states), json_texts(actions), propensities,
            allowed=None if op.allowed is None else [None if m is None else json_param(m) for m in masks],
            episode_ids=episodes, steps=steps,
            # a step has no reward window (episodes.py); the others' starts now unless deferred
            active=op.activate if episodes is None else [op.activate and e is None for e in episodes],
            mode=mode_of(op.greedy),
        ))  # fmt: skip
    heads = [(h["name"], h["actions"]) for h in policy.heads]
    return DecisionsMade(
        ids, policy.id, policy.version, op.record, heads, prs, actions.T.tolist(), joint_list, episodes,
        steps,
    )  # fmt: skip


def mode_of(greedy: bool) -> str:
    """A decision's stored mode: how its action was chosen."""
    return "greedy" if greedy else "sample"


def json_texts(rows: Sequence[Sequence[float]] | NDArray[Any]) -> list[str]:
    """``orjson.dumps(row).decode()`` of each flat, non-empty row of numbers (lists, or the rows of
    a 2-d array: orjson writes numpy's numbers as Python's), from one call: the text of the whole
    cut between its rows (a number holds no bracket, and JSON no NUL). One call per row was a
    fifth of a batch's time in the writer."""
    text = orjson.dumps(rows, option=orjson.OPT_SERIALIZE_NUMPY).decode()
    return text[1:-1].replace("],[", "]\0[").split("\0")


def _at_index(exc: InvalidInput, index: int) -> InvalidInput:
    """A single decision's refusal as the batch's: the detail and the field errors name the state."""
    errors = [_error_at(error, index) for error in exc.errors or []] or [
        {"loc": ["body", "states", str(index)], "pointer": f"/states/{index}", "message": exc.detail,
         "type": "invalid_state"}
    ]  # fmt: skip
    detail = f"state {index} of the batch: {exc.detail.rstrip('.')}; nothing was recorded."
    return InvalidInput(detail, errors=errors)


def _error_at(error: dict[str, Any], index: int) -> dict[str, Any]:
    """A single decision's field error (``state``, or ``allowed.<head>``) at the batch's `index`;
    one of a field the batch shares (``record``, with an episode) stays as it is."""
    if error["loc"][1:2] == ["state"]:
        return {**error, "loc": ["body", "states", str(index)], "pointer": f"/states/{index}"}
    if error["loc"][1:2] != ["allowed"]:
        return error
    heads = [str(h) for h in error["loc"][2:]]
    pointer = "/".join(["/allowed", str(index), *heads])
    return {**error, "loc": ["body", "allowed", str(index), *heads], "pointer": pointer}


def decide_together(uow: UnitOfWork, ops: list[Decide], rng: np.random.Generator) -> list[Outcome]:
    """Decisions of one policy, computed as one batch: the same answers as one by one."""
    try:
        policy = uow.policy(ops[0].policy_id)
    except NotFound as exc:
        return [exc] * len(ops)
    outcomes: list[Outcome | None] = [None] * len(ops)
    valid, masks = [], []
    for i, op in enumerate(ops):
        if not op.caller.owns(policy.owner_id):
            outcomes[i] = NotFound(f"There is no policy {policy.id}.")  # another key's: not found either
            continue
        try:
            if op.episode_id is not None:
                check_join(uow, op.episode_id, policy, record=op.record)
            policy.check_state(op.state)
            masks.append(policy.mask_of(op.allowed))
            valid.append(i)
        except DomainError as exc:
            outcomes[i] = exc
    if valid:
        states, greedy = [ops[i].state for i in valid], [ops[i].greedy for i in valid]
        ok, prs, actions, joint = policy.decide(states, greedy, rng, masks)
        # The recorded decisions' ids made together (time_ordered_ids: in bulk from BULK_IDS on).
        recorded = sum(1 for i, fine in zip(valid, ok, strict=True) if fine and ops[i].record)
        rows = _Rows(ids=time_ordered_ids(recorded)) if recorded else _Rows()
        row = 0
        for i, mask, fine in zip(valid, masks, ok, strict=True):
            if not fine:
                outcomes[i] = InvalidInput(OVERFLOW)
                continue
            outcomes[i] = _record(uow, policy, ops[i], mask, actions[row], prs[row], joint[row], rows)
            row += 1
        if rows.made:
            uow.new_decisions.append(rows.block(policy, uow.sql))
    return _every(outcomes)


def _every(outcomes: list[Outcome | None]) -> list[Outcome]:
    """The outcomes, once each operation has one (an operation without one is a bug here)."""
    done = [outcome for outcome in outcomes if outcome is not None]
    if len(done) != len(outcomes):
        raise RuntimeError("an operation of the batch was given no outcome")
    return done


@dataclass(slots=True)
class _Rows:
    """The recorded single decisions of one policy in a transaction, gathered into one insert.

    `ids` are made for all of them beforehand; each decision recorded is one tuple of `made` (its
    `Decide`, actions, joint probability, mask and step), which `block` turns into columns, the
    states and actions written as JSON in one encoding each (two encodings and nine appends per
    decision were a third of the single decisions' time in the writer, maths aside)."""

    ids: list[str] = field(default_factory=list)
    made: list[tuple[Decide, list[int], float, Mask, int | None]] = field(default_factory=list)

    def block(self, policy: LivePolicy, sql: WriteSql) -> NewDecisions:
        """The rows as one `NewDecisions`; a column of NULLs only (the usual case) is not bound,
        nor one of a single value per row (bound once)."""
        made = self.made
        ops = [m[0] for m in made]
        # the propensity: the joint probability when sampled, 1 when greedy (a certain action)
        probabilities = [1.0 if op.greedy else m[2] for op, m in zip(ops, made, strict=True)]
        # a step has no reward window (episodes.py); the others' starts now unless deferred
        active_rows = [op.activate and op.episode_id is None for op in ops]
        modes = [mode_of(op.greedy) for op in ops]
        active = active_rows[0] if len(set(active_rows)) == 1 else active_rows
        mode = modes[0] if len(set(modes)) == 1 else modes
        stepped = any(op.episode_id is not None for op in ops)
        masked = any(m[3] is not None for m in made)
        allowed = [None if m[3] is None else sql.json_param(m[3]) for m in made] if masked else None
        return NewDecisions(
            policy.id, policy.version, self.ids[: len(made)], json_texts([op.state for op in ops]),
            json_texts([m[1] for m in made]), probabilities, allowed=allowed,
            episode_ids=[op.episode_id for op in ops] if stepped else None,
            steps=[m[4] for m in made] if stepped else None, active=active, mode=mode,
        )  # fmt: skip


def _record(
    uow: UnitOfWork, policy: LivePolicy, op: Decide, mask: Mask, chosen: list[int], prs: list[list[float]],
    pr_a: float, rows: _Rows,
) -> DecisionMade:  # fmt: skip
    decision_id = step = None
    if op.record:
        decision_id = rows.ids[len(rows.made)]
        if op.episode_id is not None:  # a step: no reward window, so never active (episodes.py)
            step = join(uow, op.episode_id, uow.now)
            uow.decisions[decision_id] = {
                "id": decision_id, "policy_id": policy.id, "state": op.state, "actions": chosen,
                "allowed": mask, "reward": None, "reward_source": None, "episode_id": op.episode_id,
                "step": step,
            }  # fmt: skip
        rows.made.append((op, chosen, pr_a, mask, step))
    heads = [
        HeadChoice(h["name"], a, h["actions"][a], pr)
        for h, a, pr in zip(policy.heads, chosen, prs, strict=True)
    ]
    return DecisionMade(decision_id, policy.id, policy.version, op.record, heads, pr_a, op.episode_id, step)


def apply_rewards(uow: UnitOfWork, op: Reward) -> RewardsApplied:
    """One update of theta from the rewards of `op`, all or nothing."""
    ids = [d for d, _ in op.items]
    rows = uow.decisions
    for decision_id in ids:
        row = rows.get(decision_id)
        owner = uow.policies.get(row["policy_id"]) if row is not None else None
        # Another key's decision is reported as missing, before anything that would reveal it.
        mine = owner is not None and op.caller.owns(owner.owner_id)
        if row is None or not mine or (op.policy_id is not None and row["policy_id"] != op.policy_id):
            where = "" if op.policy_id is None else f" of policy {op.policy_id}"
            raise NotFound(f"There is no decision {decision_id}{where}; nothing was applied.")
        if row["reward_source"] == "default":
            raise Conflict(
                f"The reward window of decision {decision_id} closed: the policy's default reward "
                f"{row['reward']} was applied to it at {iso_z(as_utc(stored_time(row['rewarded_at'])))}. "
                "Nothing was applied."
            )
        if row["reward"] is not None or decision_id in uow.rewarded:
            raise Conflict(
                f"Decision {decision_id} was already rewarded; each decision takes one reward. "
                "Nothing was applied."
            )
    policy = uow.policy(rows[ids[0]]["policy_id"])
    if any(rows[d]["episode_id"] is not None for d in ids):
        attach(uow, op.items, uow.now)
        rewards = [r for _, r in op.items]
        return RewardsApplied(
            policy.id, policy.version, len(ids), sum(rewards) / len(rewards), [], attached=True
        )
    if policy.locked:
        raise Conflict(
            f"Policy {policy.id} is being trained by a job; it takes no rewards until the job ends."
        )
    rewards = [r for _, r in op.items]
    policy.apply_rewards(
        [rows[d]["state"] for d in ids],
        [rows[d]["actions"] for d in ids],
        rewards,
        [rows[d]["allowed"] for d in ids],
    )
    policy.version += 1
    policy.dirty = True
    for decision_id, reward in op.items:
        uow.rewarded[decision_id] = (reward, op.source, policy.version)
    now = utcnow()
    delays = [
        (now - stored_time(rows[d]["activated_at"] or rows[d]["created_at"])).total_seconds() for d in ids
    ]
    return RewardsApplied(policy.id, policy.version, len(op.items), sum(rewards) / len(rewards), delays)
