"""The loop's operations on the database: rank, reward, activate, configuration, learning a reward.

Plain SQLAlchemy sessions, no web framework (the worker processes run `apply_rewards`, from the
default-reward sweep of service/personalizer/chores.py); a rank
is ranks.py's, batched by the shared writer (service/writes) when the HTTP route asks.
Concurrency: an update locks its event, then its loop (`FOR UPDATE`, and `FOR NO KEY UPDATE` for
the loop, on PostgreSQL: the inserts of rank events, which reference the loop, are not held up;
SQLite's `BEGIN IMMEDIATE` serialises writers), and is written only where the event has no update yet, so
every event is learned from at most once whoever (client, activation, worker) gets there first.
"""

from __future__ import annotations

import asyncio
import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from datetime import timedelta
from typing import Any, TypeVar

import numpy as np
from sqlalchemy import Engine
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session, sessionmaker

from service.db import make_sessionmaker, transaction, utcnow
from service.errors import DomainError
from service.learners import RECOMMENDED, settings_to_json
from service.personalizer import learning, ranks, repository
from service.personalizer import theta as theta_store
from service.personalizer.errors import INTERNAL, PersonalizerError, bad_request, not_found
from service.personalizer.learning import LoopMaths
from service.personalizer.models import PersonalizerEvent, PersonalizerLoop
from service.personalizer.ranks import MAX_ACTIONS, MAX_ID_LENGTH, RankRequest, RankResult, Written
from service.personalizer.repository import DueEvent, find_loop, lock_loop
from service.rl.hashing import DEFAULT_BITS, SparseRows
from service.rl.learner import IntArray, LearnerState
from service.rl.policy import BoolArray, FloatArray
from service.writes.operation import Write
from service.writes.sql import WriteSql
from service.writes.transactions import WriterConnection
from service.writes.writer import Writer

log = logging.getLogger("service.personalizer")

__all__ = ["MAX_ACTIONS", "MAX_ID_LENGTH", "LoopDefaults", "Personalizer", "RankRequest", "RankResult"]
EARLIEST, SUM = "earliest", "sum"
A = TypeVar("A", bound=Written[Any])
P = TypeVar("P")
R = TypeVar("R")


@dataclass(frozen=True)
class LoopDefaults:
    """A new loop's settings: Personalizer's defaults, and the learner's."""

    bits: int = DEFAULT_BITS
    interactions: tuple[tuple[str, str], ...] = (("*", "*"),)
    """Vowpal Wabbit's `-q`: every context namespace crossed with every action namespace."""
    learning_rate: float = 0.5
    objective: str = "probability"
    """The article's `grad pr_a`; `log_probability` is REINFORCE's `grad log pr_a`."""
    baseline_kind: str = "running_mean"
    baseline_rate: float = 0.05
    exploration_percentage: float = 20.0
    reward_wait_seconds: float = 600.0  # Personalizer's PT10M
    default_reward: float = 0.0
    reward_aggregation: str = EARLIEST
    learning_mode: str = learning.ONLINE
    log_retention_days: int = 90


DEFAULTS = LoopDefaults()


def maths_of(loop: PersonalizerLoop) -> LoopMaths:
    return learning.maths_from({name: getattr(loop, name) for name in learning.MATHS_COLUMNS})


@dataclass
class Learned:
    """theta's changes to make in the process cache once their transaction committed: per loop, the
    version changed, the new version, and the weights written (indices and values)."""

    items: dict[str, tuple[int, int, IntArray, FloatArray]] = field(default_factory=dict)

    def publish(self) -> None:
        for loop_id, (base, version, indices, values) in self.items.items():
            theta_store.CACHE.patch(loop_id, base, version, indices, values)


@dataclass
class Weights:
    """The weights a batch of rewards touches, and only those (theta.py, "Learned"): their indices
    in theta (sorted, distinct), theta's values and the learner's state at them (None for the
    article's rule), and each reward's phi renumbered onto them. The maths reads and writes these
    as it would the dense vectors: every step gathers, adds or scatters the same numbers in the same
    order (a sum over an event's entries sees them in the same order), so theta, state and baseline
    come out bit for bit as the dense update's."""

    indices: IntArray
    theta: FloatArray
    state: LearnerState | None
    rows: list[SparseRows]

    def store(self, loop: PersonalizerLoop, learned: Learned) -> None:
        """Write them into the loop's blobs (read with it: `lock_loop(arrays=True)`), count a new
        version, and note the change for the process's cache."""
        loop.theta = theta_store.patch(loop.theta, self.indices, self.theta)
        if self.state is not None:
            loop.learner_state = theta_store.patch_state(loop.learner_state, self.indices, self.state)
        learned.items[loop.id] = (loop.version, loop.version + 1, self.indices, self.theta)
        loop.version += 1


class Personalizer:
    """The loops of one database."""

    def __init__(self, engine: Engine, writer: Writer | None = None) -> None:
        self.engine = engine
        self.sessions: sessionmaker[Session] = make_sessionmaker(engine)
        self.writer = writer  # the application's (service/writes/writer.py): ranks' group commit
        self._known_owners: set[str] = set()  # owners whose loop exists (loops are not deleted)

    # --- loops and configuration -------------------------------------------------------------

    def loop(self, owner: str) -> PersonalizerLoop:
        """The owner's loop, created with the defaults on first use."""
        with transaction(self.sessions) as session:
            loop = find_loop(session, owner)
            if loop is not None:
                return loop
        try:
            with transaction(self.sessions) as session:
                loop = _new_loop(owner)
                session.add(loop)
                return loop
        except IntegrityError:  # another request created it first
            with transaction(self.sessions) as session:
                found = find_loop(session, owner)
                assert found is not None
                return found

    def configure(self, owner: str, changes: dict[str, Any]) -> PersonalizerLoop:
        """Applies validated settings (model attribute names); a new bits or interactions resets theta."""
        loop_id = self.loop(owner).id
        with transaction(self.sessions) as session:
            loop = lock_loop(session, loop_id)
            reset = any(k in changes and changes[k] != getattr(loop, k) for k in ("bits", "interactions"))
            old_learner = loop.learner
            for name, value in changes.items():
                setattr(loop, name, value)
            if "learner" in changes and (changes["learner"] or {}).get("kind") != (old_learner or {}).get(
                "kind"
            ):
                loop.learner_state = None  # another learner's state means nothing to this one
            if reset:
                loop.theta = theta_store.encode(np.zeros(1))
                loop.learner_state = None
                loop.version += 1
                loop.baseline_value = 0.0
            loop.configured_at = utcnow()
        theta_store.CACHE.forget(loop_id)
        return loop

    # --- rank ----------------------------------------------------------------------------------

    def rank(self, owner: str, request: RankRequest) -> RankResult:
        """Serve and log one rank in a transaction of its own (ranks.py); the route uses `rank_batched`."""
        return self.write_alone(owner, ranks.prepare(owner, request), ranks.write_ranks)

    async def rank_batched(self, owner: str, request: RankRequest) -> RankResult:
        """The same answer as `rank`, its event committed in the writer's next group commit together
        with the other ranks (and decisions) in flight: what the HTTP route calls."""
        if self.writer is None:
            return await asyncio.to_thread(self.rank, owner, request)
        written = await self.write_batched(
            owner, ranks.RankWrite(ranks.prepare(owner, request)), ranks.RankWritten
        )
        return self.answered(owner, written)

    def write_alone(
        self, owner: str, prepared: P, write: Callable[[Sequence[P], WriteSql], Sequence[Written[R]]]
    ) -> R:
        """`prepared` (a rank's, or a multi-slot rank's) written by `write` in a transaction of its
        own on the owner's loop (created on first use), with no writer (scripts, tests); its answer."""
        self.ensure_loop(owner)
        connection = WriterConnection(self.engine)
        try:
            with connection.transaction() as sql:
                [written] = write([prepared], sql)
        finally:
            connection.close()
        return self.answered(owner, written)

    async def write_batched(self, owner: str, op: Write, answer: type[A]) -> A:
        """`op` (a rank's, or a multi-slot rank's: service/personalizer/multislot/ranks.py) committed
        by the writer's next group commit on the owner's loop (created on first use); its answer,
        of type `answer`."""
        assert self.writer is not None
        written = await self._write(owner, op, answer)
        if written.error is not None and written.error.message == ranks.LOOP_GONE:
            # The loop this process knew of is gone (its rows deleted under it, as a restore of an
            # older database does): nothing was logged, so the rank is written once more on the
            # loop created anew, rather than asking the caller to retry what the service can.
            self._known_owners.discard(owner)
            written = await self._write(owner, op, answer)
        return written

    async def _write(self, owner: str, op: Write, answer: type[A]) -> A:
        assert self.writer is not None
        if owner not in self._known_owners:
            await asyncio.to_thread(self.ensure_loop, owner)
        try:
            return await self.writer.commit(op, answer)
        except DomainError as exc:  # overload, shutting down, the database refused: nothing written
            raise PersonalizerError(exc.status, INTERNAL, exc.detail, headers=exc.headers) from None

    def ensure_loop(self, owner: str) -> None:
        """The owner's loop exists (created on first use); remembered, so a rank reads no more."""
        if owner not in self._known_owners:
            self.loop(owner)
            self._known_owners.add(owner)

    def answered(self, owner: str, written: Written[R]) -> R:
        """A rank write's answer, or its refusal raised (a loop found gone is looked for again by
        the next write)."""
        if written.error is not None:
            if written.error.message == ranks.LOOP_GONE:
                self._known_owners.discard(owner)
            raise written.error
        assert written.result is not None
        return written.result

    # --- reward and activate -------------------------------------------------------------------

    def reward(self, owner: str, event_id: str, value: float) -> None:
        ranks.check_event_id(event_id)
        if not math.isfinite(value):
            raise bad_request("The reward value must be a finite number.", "value")
        learned = Learned()
        with transaction(self.sessions) as session:
            loop, event = locked_event(session, owner, PersonalizerEvent, event_id, "rank event")
            if event.applied_at is not None:
                return  # learned already (first reward, or the window closed): ignored, as Personalizer does
            now = utcnow()
            if loop.reward_aggregation == SUM:
                if event.due_at is not None and now >= event.due_at:
                    return  # after its window: ignored
                total = (event.reward or 0.0) + value
            elif event.reward_count > 0:
                return  # earliest: the first reward wins
            else:
                total = value
            # Learned before the event's columns change: the learning's locked read of the loop
            # autoflushes the session, so an event changed before it was written twice (that flush's
            # UPDATE, then the commit's). The learning reads none of these columns.
            if loop.reward_aggregation == EARLIEST and event.activated_at is not None:
                apply_rewards(session, [(event, value, "client")], loop.id, learned)
            event.reward, event.reward_count, event.rewarded_at = total, event.reward_count + 1, now
        learned.publish()

    def activate(self, owner: str, event_id: str) -> None:
        ranks.check_event_id(event_id)
        learned = Learned()
        with transaction(self.sessions) as session:
            loop, event = locked_event(session, owner, PersonalizerEvent, event_id, "rank event")
            if event.activated_at is not None:
                return
            now = utcnow()
            # Learned before the event's columns change, as in `reward`.
            if loop.reward_aggregation == EARLIEST and event.reward_count > 0 and event.reward is not None:
                apply_rewards(session, [(event, event.reward, "client")], loop.id, learned)
            event.activated_at, event.due_at = now, now + timedelta(seconds=loop.reward_wait_seconds)
        learned.publish()


def learner_arrays(loop: PersonalizerLoop, maths: LoopMaths, rows: Sequence[SparseRows]) -> Weights:
    """The `Weights` of the rewards whose phi are `rows`, from the loop's blobs (read with the loop:
    `lock_loop(arrays=True)`)."""
    indices = np.unique(np.concatenate([r.indices for r in rows] or [np.zeros(0, dtype=np.int64)]))
    local = [SparseRows(np.searchsorted(indices, r.indices), r.values, r.starts) for r in rows]
    state = theta_store.gather_state(loop.learner_state, indices) if maths.learner.normalized else None
    # theta's values from the process's copy at this version where it has one (what ranks read, and
    # what the dense update read: the blob's values, but a weight that came out as -0.0 stays -0.0
    # there where the blob, like `encode`, drops it), else from the blob.
    cached = theta_store.CACHE.get(loop.id, loop.version, 1 << loop.bits)
    theta = cached[indices] if cached is not None else theta_store.gather(loop.theta, indices)
    return Weights(indices, theta, state, local)


def _new_loop(owner: str) -> PersonalizerLoop:
    d = DEFAULTS
    return PersonalizerLoop(
        owner=owner,
        bits=d.bits,
        interactions=[list(pair) for pair in d.interactions],
        learning_rate=d.learning_rate,
        objective=d.objective,
        baseline_kind=d.baseline_kind,
        baseline_rate=d.baseline_rate,
        baseline_value=0.0,
        exploration_percentage=d.exploration_percentage,
        reward_wait_seconds=d.reward_wait_seconds,
        default_reward=d.default_reward,
        reward_aggregation=d.reward_aggregation,
        learning_mode=d.learning_mode,
        log_retention_days=d.log_retention_days,
        theta=theta_store.encode(np.zeros(1)),
        learner=settings_to_json(RECOMMENDED),
        learner_state=None,
        version=0,
        rewards_applied=0,
    )


def locked_event(
    session: Session, owner: str, model: type[DueEvent], event_id: str, what: str
) -> tuple[PersonalizerLoop, DueEvent]:
    """The owner's loop and its event `event_id` of `model` (`what` it is called in the 404), the
    event locked: a reward's and an activation's, of both ranks (404 if the loop or event is missing)."""
    loop = find_loop(session, owner)  # none before the first rank call: no event either
    event = None if loop is None else repository.lock_event(session, model, loop.id, event_id)
    if loop is None or event is None:
        raise not_found(f"There is no {what} {event_id!r}.")
    return loop, event


@dataclass(frozen=True)
class Step:
    """One reward to learn from (a rank event's, or a multi-slot event's slot's): its phi, allowed
    actions, chosen action and logged floor, and `what` it is, for the log when it diverges."""

    rows: SparseRows
    allowed: BoolArray
    chosen: int
    min_probability: float
    reward: float
    what: str


def learn_steps(
    session: Session, loop_id: str, learned: Learned, plan: Callable[[LoopMaths], list[Step | None]]
) -> None:
    """Learns from each step that `plan` makes with the loop's maths, in order, on the loop (locked
    here) in one write of theta, each a reward applied (None: closed without learning); theta's
    change is noted in `learned`, for the process cache once the transaction commits. Every phi
    first: the weights they touch are read and written alone (`Weights`)."""
    loop = lock_loop(session, loop_id, arrays=True)
    maths = maths_of(loop)
    steps = plan(maths)
    weights = learner_arrays(loop, maths, [step.rows for step in steps if step is not None])
    rows = iter(weights.rows)
    baseline = loop.baseline_value
    for step in steps:
        if step is not None:
            try:
                baseline = learning.learn(
                    maths, weights.theta, baseline, next(rows), step.allowed, step.chosen,
                    step.min_probability, step.reward, weights.state,
                )  # fmt: skip
            except FloatingPointError:  # closed without learning; theta stays finite
                log.warning("%s of loop %s diverged: not learned from", step.what, loop_id)
        loop.rewards_applied += 1
    weights.store(loop, learned)
    loop.baseline_value = baseline


def apply_rewards(
    session: Session, work: list[tuple[PersonalizerEvent, float, str]], loop_id: str, learned: Learned
) -> None:
    """Learns from each (event, reward, source) in order (`learn_steps`), and closes the events."""

    def plan(maths: LoopMaths) -> list[Step | None]:
        return [
            Step(ranks.logged_rows(maths, e.context, e.actions), learning.allowed_of(e.actions, e.excluded),
                 e.chosen, e.min_probability, value, f"event {e.event_id}")
            if e.learning_mode != learning.LOGGING_ONLY
            else None
            for e, value, _ in work
        ]  # fmt: skip

    learn_steps(session, loop_id, learned, plan)
    now = utcnow()
    for event, value, source in work:
        event.applied_at = now
        event.applied_reward = value
        event.reward_source = source
