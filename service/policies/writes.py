"""What the writer does inside one transaction: decisions and rewards, and what they answer.

An operation (`Decide`, `Reward`) is a request's write; `apply_batch` runs a batch of them in
one open transaction and gives each its outcome: a `DecisionMade`, a `RewardsApplied`, or the
`DomainError` that refused it (unknown id, already rewarded, divergence), which changed nothing.
Outcomes are plain data: the HTTP layer decides how they look on the wire (policies/router.py).
"""

from __future__ import annotations

import os
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from itertools import repeat
from typing import Any

import numpy as np
import orjson

from service.auth.identity import ANONYMOUS, Caller
from service.db import utcnow
from service.errors import Conflict, DomainError, InvalidInput, NotFound
from service.policies.domain import LivePolicy, Mask, theta_to_bytes
from service.policies.repository import WriteSql

OVERFLOW = "phi(state) @ theta overflows for this state; send smaller numbers."


@dataclass(frozen=True, slots=True)
class Decide:
    """One state to decide on: sampled (or greedy), recorded (or a dry run)."""

    policy_id: str
    state: list[float]
    greedy: bool
    record: bool
    caller: Caller = ANONYMOUS
    allowed: dict[str, list[str | int]] | None = None  # head name -> allowed labels or indices
    activate: bool = True  # False: its reward window starts at POST /v1/decisions/{id}/activate


@dataclass(frozen=True, slots=True)
class DecideMany:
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

    @property
    def weight(self) -> int:
        return len(self.states)


@dataclass(frozen=True, slots=True)
class Reward:
    """Rewards for decisions of one policy, applied as ONE update averaged over them.

    One decision is the article's online step; several are its trajectory step."""

    items: list[tuple[str, float]]
    policy_id: str | None = None  # the batch form names its policy; every decision must belong to it
    caller: Caller = ANONYMOUS
    source: str = "client"  # or "default": applied by a worker when the reward window closed


Operation = Decide | DecideMany | Reward


def weight_of(op: Operation) -> int:
    """How many decisions or rewards an operation writes: what the writer's batches are sized by."""
    return op.weight if isinstance(op, DecideMany) else 1


@dataclass(frozen=True, slots=True)
class HeadChoice:
    name: str
    index: int
    label: str
    probabilities: list[float]


@dataclass(frozen=True, slots=True)
class DecisionMade:
    id: str | None  # None for a dry run
    policy_id: str
    policy_version: int
    recorded: bool
    heads: list[HeadChoice]
    probability: float


@dataclass(frozen=True, slots=True)
class DecisionsMade:
    """A batch's decisions, column by column (by head, then state in order): no object per decision."""

    ids: list[str] | None  # None for a dry run
    policy_id: str
    policy_version: int
    recorded: bool
    heads: list[tuple[str, list[str]]]  # each head's name and action labels
    probabilities: list[list[list[float]]]  # per head, per state
    actions: list[list[int]]  # per head, per state
    joint: list[float]  # per state


@dataclass(frozen=True, slots=True)
class RewardsApplied:
    policy_id: str
    policy_version: int
    count: int
    mean_reward: float
    delays: list[float]
    """Seconds from each decision's activation (or creation, if never activated) to this reward."""


Outcome = DecisionMade | DecisionsMade | RewardsApplied | DomainError


def time_ordered_id() -> str:
    """A UUID version 7 (RFC 9562): 48 bits of Unix milliseconds, then 74 random bits.

    Decision ids are the primary key of the largest table. Random (version 4) ids put each new
    row on a random page of that index, so a batch of 16 decisions dirtied some 16 pages and
    every commit wrote and fsynced all of them (measured on a 32k-row table: COMMIT 0.8 ms; with
    these ids, which land at the index's right edge, 0.26 ms), and the gap grows with the table."""
    rand = int.from_bytes(os.urandom(10), "big")  # 80 bits, of which 74 are used
    value = (
        (time.time_ns() // 1_000_000) << 80
        | 0x7 << 76  # version 7
        | (rand >> 68) << 64  # 12 random bits
        | 0x2 << 62  # the RFC 4122 variant
        | (rand & 0x3FFF_FFFF_FFFF_FFFF)  # 62 random bits
    )
    # The canonical text, formatted directly (uuid.UUID would cost twice as much per decision).
    h = f"{value:032x}"
    return f"{h[:8]}-{h[8:12]}-{h[12:16]}-{h[16:20]}-{h[20:]}"


_HEX_DIGITS = np.frombuffer(b"0123456789abcdef", dtype=np.uint8)
_DASHES = [8, 13, 18, 23]
_DIGITS = [i for i in range(36) if i not in _DASHES]


def time_ordered_ids(n: int) -> list[str]:
    """`n` ids of `time_ordered_id`'s form and millisecond, made with numpy (a batch decision makes
    up to PGS_MAX_BATCH of them: one at a time, they were a fifth of its time in the writer)."""
    raw = np.frombuffer(os.urandom(16 * n), dtype=np.uint8).reshape(n, 16).copy()
    raw[:, :6] = np.frombuffer((time.time_ns() // 1_000_000).to_bytes(6, "big"), dtype=np.uint8)
    raw[:, 6] = 0x70 | (raw[:, 6] & 0x0F)  # version 7, then 12 random bits
    raw[:, 8] = 0x80 | (raw[:, 8] & 0x3F)  # the RFC 4122 variant, then 62 random bits
    nibbles = np.empty((n, 32), dtype=np.uint8)
    nibbles[:, 0::2], nibbles[:, 1::2] = raw >> 4, raw & 0x0F
    text = np.full((n, 36), ord("-"), dtype=np.uint8)
    text[:, _DIGITS] = _HEX_DIGITS[nibbles]
    joined = text.tobytes().decode("ascii")
    return [joined[at : at + 36] for at in range(0, 36 * n, 36)]


class UnitOfWork:
    """What one transaction of the writer has read and will write."""

    def __init__(self, sql: WriteSql) -> None:
        self.sql = sql
        self.policies: dict[str, LivePolicy] = {}
        self.decisions: dict[str, dict[str, Any]] = {}
        self.new_decisions: list[tuple[Any, ...]] = []
        self.rewarded: dict[str, tuple[float, str, int]] = {}
        self.now = sql.time_param(utcnow())  # the transaction's time: created_at of its decisions

    def prefetch(self, decides: list[Decide | DecideMany], rewards: list[Reward]) -> None:
        """Read (and on PostgreSQL lock) every row the batch needs, in two statements."""
        decision_ids = [d for op in rewards for d, _ in op.items]
        if decision_ids:
            self.decisions = self.sql.load_decisions(decision_ids)
        policy_ids = {op.policy_id for op in decides} | {r["policy_id"] for r in self.decisions.values()}
        if policy_ids:
            self.policies = {
                row["id"]: LivePolicy.from_row(row) for row in self.sql.load_policies(list(policy_ids))
            }

    def policy(self, policy_id: str) -> LivePolicy:
        policy = self.policies.get(policy_id)
        if policy is None:
            raise NotFound(f"There is no policy {policy_id}.")
        return policy

    def flush(self) -> None:
        now = self.now
        by_source = Counter((self.decisions[d]["policy_id"], s) for d, (_, s, _) in self.rewarded.items())
        dirty = [p for p in self.policies.values() if p.dirty]
        self.sql.write_policies(
            [(theta_to_bytes(p.theta), p.baseline_value, p.version, by_source[(p.id, "client")],
              by_source[(p.id, "default")], now, p.id) for p in dirty]
        )  # fmt: skip
        self.sql.insert_decisions(self.new_decisions)
        self.sql.mark_rewarded(
            [(reward, source, now, version, d) for d, (reward, source, version) in self.rewarded.items()]
        )
        self.sql.log_rewards(
            [(d, self.decisions[d]["policy_id"], version, reward, source, now)
             for d, (reward, source, version) in self.rewarded.items()]
        )  # fmt: skip


def apply_batch(ops: list[Operation], sql: WriteSql, rng: np.random.Generator) -> list[Outcome]:
    """Run a batch inside an open transaction: decisions first (grouped by policy, computed as
    batches), then batch decisions, then rewards in arrival order. The operations of a batch were
    all in flight at once, so any order is a valid one."""
    outcomes: list[Outcome | None] = [None] * len(ops)
    decides: dict[str, list[tuple[int, Decide]]] = {}
    many: list[tuple[int, DecideMany]] = []
    rewards: list[tuple[int, Reward]] = []
    for i, op in enumerate(ops):
        if isinstance(op, Decide):
            decides.setdefault(op.policy_id, []).append((i, op))
        elif isinstance(op, DecideMany):
            many.append((i, op))
        else:
            rewards.append((i, op))
    uow = UnitOfWork(sql)
    singles = [op for group in decides.values() for _, op in group]
    uow.prefetch([*singles, *(op for _, op in many)], [op for _, op in rewards])
    for group in decides.values():
        results = decide_together(uow, [op for _, op in group], rng)
        for (i, _), outcome in zip(group, results, strict=True):
            outcomes[i] = outcome
    for i, batch in many:
        try:
            outcomes[i] = decide_many(uow, batch, rng)
        except DomainError as exc:
            outcomes[i] = exc
    for i, reward in rewards:
        try:
            outcomes[i] = apply_rewards(uow, reward)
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
    given_masks = None if op.allowed is None else masks  # None: the engine skips every mask at once
    ok, prs, actions, joint = policy.decide_columns(op.states, [op.greedy] * len(op.states), rng, given_masks)
    if not all(ok):
        raise _at_index(InvalidInput(OVERFLOW), ok.index(False))
    ids = None
    if op.record:
        ids = time_ordered_ids(len(op.states))
        policy_id, version, now = policy.id, policy.version, uow.now
        activated_at = now if op.activate else None
        state_texts, action_texts = json_texts(op.states), json_texts(list(zip(*actions, strict=True)))
        mask_texts = [None if m is None else uow.sql.json_param(m) for m in masks]
        uow.new_decisions += list(zip(
            ids, repeat(policy_id), repeat(version), state_texts, action_texts, mask_texts, joint,
            repeat(activated_at), repeat(now), strict=False,
        ))  # fmt: skip
    heads = [(h["name"], h["actions"]) for h in policy.heads]
    return DecisionsMade(ids, policy.id, policy.version, op.record, heads, prs, actions, joint)


def json_texts(rows: Sequence[Sequence[float]]) -> list[str]:
    """``orjson.dumps(row).decode()`` of each flat, non-empty row of numbers, from one call: the
    text of the whole cut at its ``],[`` (a number holds no bracket). One call per row was a fifth
    of a batch's time in the writer."""
    return ["[" + part + "]" for part in orjson.dumps(rows).decode()[2:-2].split("],[")]


def _at_index(exc: InvalidInput, index: int) -> InvalidInput:
    """A single decision's refusal as the batch's: the detail and the field errors name the state."""
    errors = [_error_at(error, index) for error in exc.errors or []] or [
        {"loc": ["body", "states", str(index)], "pointer": f"/states/{index}", "message": exc.detail,
         "type": "invalid_state"}
    ]  # fmt: skip
    detail = f"state {index} of the batch: {exc.detail.rstrip('.')}; nothing was recorded."
    return InvalidInput(detail, errors=errors)


def _error_at(error: dict[str, Any], index: int) -> dict[str, Any]:
    """A single decision's field error (``state``, or ``allowed.<head>``) at the batch's `index`."""
    if error["loc"][1:2] == ["state"]:
        return {**error, "loc": ["body", "states", str(index)], "pointer": f"/states/{index}"}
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
            policy.check_state(op.state)
            masks.append(policy.mask_of(op.allowed))
            valid.append(i)
        except InvalidInput as exc:
            outcomes[i] = exc
    if valid:
        states, greedy = [ops[i].state for i in valid], [ops[i].greedy for i in valid]
        ok, prs, actions, joint = policy.decide(states, greedy, rng, masks)
        row = 0
        for i, mask, fine in zip(valid, masks, ok, strict=True):
            if not fine:
                outcomes[i] = InvalidInput(OVERFLOW)
                continue
            outcomes[i] = _record(uow, policy, ops[i], mask, actions[row], prs[row], joint[row])
            row += 1
    return _every(outcomes)


def _every(outcomes: list[Outcome | None]) -> list[Outcome]:
    """The outcomes, once each operation has one (an operation without one is a bug here)."""
    done = [outcome for outcome in outcomes if outcome is not None]
    if len(done) != len(outcomes):
        raise RuntimeError("an operation of the batch was given no outcome")
    return done


def _record(
    uow: UnitOfWork, policy: LivePolicy, op: Decide, mask: Mask, chosen: list[int], prs: list[list[float]],
    pr_a: float,
) -> DecisionMade:  # fmt: skip
    decision_id = None
    if op.record:
        decision_id = time_ordered_id()
        uow.new_decisions.append(
            (
                decision_id,
                policy.id,
                policy.version,
                uow.sql.json_param(op.state),
                uow.sql.json_param(chosen),
                None if mask is None else uow.sql.json_param(mask),
                pr_a,
                uow.now if op.activate else None,
                uow.now,
            )
        )
    heads = [
        HeadChoice(h["name"], a, h["actions"][a], pr)
        for h, a, pr in zip(policy.heads, chosen, prs, strict=True)
    ]
    return DecisionMade(decision_id, policy.id, policy.version, op.record, heads, pr_a)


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
                f"{row['reward']} was applied to it at {_iso(row['rewarded_at'])}. Nothing was applied."
            )
        if row["reward"] is not None or decision_id in uow.rewarded:
            raise Conflict(
                f"Decision {decision_id} was already rewarded; each decision takes one reward. "
                "Nothing was applied."
            )
    policy = uow.policy(rows[ids[0]]["policy_id"])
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
    delays = [(now - _aware(rows[d]["activated_at"] or rows[d]["created_at"])).total_seconds() for d in ids]
    return RewardsApplied(policy.id, policy.version, len(op.items), sum(rewards) / len(rewards), delays)


def _iso(value: Any) -> str:
    """A stored time as ISO 8601 in UTC, ending in Z."""
    return _aware(value).astimezone(UTC).isoformat().replace("+00:00", "Z")


def _aware(value: Any) -> datetime:
    """A stored time as an aware datetime (SQLite gives the text SQLAlchemy wrote, in UTC)."""
    if isinstance(value, str):
        return datetime.fromisoformat(value).replace(tzinfo=UTC)
    stamp: datetime = value if value.tzinfo is not None else value.replace(tzinfo=UTC)
    return stamp
