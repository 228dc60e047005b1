"""Multi-slot ranks served and logged in a batch: one committed theta, one INSERT, all or nothing.

As single-slot rank (service/personalizer/ranks.py, whose loop reading, theta cache, phi cache and
insert this reuses): the request is checked and hashed where it arrives (requests.prepare), then
handed to the application's writer (`SlotRankWrite`, a kind of service/writes') whose group commit
runs every multi-slot rank in flight in ONE transaction: each loop's row is read once, every slot
of every event is computed from that committed theta (sampling.serve_slots), and the events are
inserted by one ``INSERT ... ON CONFLICT (loop_id, event_id) DO NOTHING RETURNING``, one row an
event with all its slots. So a repeated eventId is refused whole (its row exists), two API
processes inserting the same eventId settle it in the database, and a transaction that fails
leaves none of its slots: there is no statement that could log some slots of an event and not the
others. A 201 is made from the writer's outcome, after COMMIT returned.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from datetime import timedelta
from typing import Any

import numpy as np

from service.db import utcnow
from service.personalizer import ranks
from service.personalizer.errors import INTERNAL, PersonalizerError
from service.personalizer.multislot import sampling
from service.personalizer.multislot.requests import PreparedSlot, PreparedSlots, invalid_rank
from service.rl.hashing import Featurizer, HashedFeatures, SparseRows
from service.writes.operation import Outcome, Write
from service.writes.sql import WriteSql

TABLE = "personalizer_slot_events"
COLUMNS = (
    "loop_id, event_id, context, actions, slots, rewards, learning_mode, created_at, activated_at, due_at, "
    "reward_count"
)
JSON_COLUMNS = (2, 3, 4, 5)


@dataclass(frozen=True)
class SlotRankResult:
    event_id: str
    slots: list[dict[str, Any]]  # [{"id", "rewardActionId"}], the answer's


class SlotRankWritten(ranks.Written[SlotRankResult]):
    pass


@dataclass(frozen=True)
class SlotRankWrite(Write):
    """A prepared multi-slot rank handed to the shared writer (service/writes/), a kind of its own."""

    prepared: PreparedSlots

    @classmethod
    def apply_all(
        cls, ops: Sequence[SlotRankWrite], sql: WriteSql, rng: np.random.Generator
    ) -> list[Outcome]:
        return list(write_slot_ranks([op.prepared for op in ops], sql))


def open_rewards(served: Sequence[sampling.SlotServed]) -> list[dict[str, Any]]:
    """Each slot's reward state as logged at rank time: an empty slot has nothing to learn."""
    return [
        {"reward": None, "count": 0, "applied": None, "source": None, "open": s.chosen is not None}
        for s in served
    ]


def write_slot_ranks(events: Sequence[PreparedSlots], sql: WriteSql) -> list[SlotRankWritten]:
    """Serve and log `events` inside the open transaction of `sql`; each one's outcome, in order."""
    loops = ranks.read_loops(sql, sorted({e.owner for e in events}))
    outcomes: list[SlotRankWritten | None] = [None] * len(events)
    taken: set[tuple[str, str]] = set()
    by_loop: dict[str, list[int]] = {}
    for i, event in enumerate(events):
        loop = loops.get(event.owner)
        if loop is None:
            outcomes[i] = SlotRankWritten(None, PersonalizerError(503, INTERNAL, ranks.LOOP_GONE))
        elif (loop.id, event.event_id) in taken:  # the batch's own duplicate: the first one keeps it
            outcomes[i] = SlotRankWritten(None, used(event.event_id))
        else:
            taken.add((loop.id, event.event_id))
            by_loop.setdefault(event.owner, []).append(i)
    now = utcnow()
    stamp = sql.time_param(now)
    rows: list[tuple[Any, ...]] = []
    answers: dict[tuple[str, str], tuple[int, SlotRankResult]] = {}
    for owner, members in by_loop.items():
        loop = loops[owner]
        batch = [events[i] for i in members]
        served_all = sampling.serve_slots(
            loop.maths,
            loop.theta,
            [(e.event_id, [_slot_input(s) for s in e.slots], len(e.ids)) for e in batch],
            [e.context for e in batch],
            loop.learning_mode,
            _phi(sampling.slot_featurizer(loop.maths), batch),
        )
        due = sql.time_param(now + timedelta(seconds=loop.reward_wait_seconds))
        for i, event, served in zip(members, batch, served_all, strict=True):
            slots = [{**s.stored, **one.stored()} for s, one in zip(event.slots, served, strict=True)]
            context, actions = event.json
            rewards = ranks.json_text(open_rewards(served))
            rows.append((
                loop.id, event.event_id, context, actions, ranks.json_text(slots), rewards,
                loop.learning_mode,
                stamp, None if event.defer_activation else stamp, None if event.defer_activation else due, 0,
            ))  # fmt: skip
            answer = [
                {"id": s.id} if one.chosen is None else {"id": s.id, "rewardActionId": event.ids[one.chosen]}
                for s, one in zip(event.slots, served, strict=True)
            ]
            answers[(loop.id, event.event_id)] = (i, SlotRankResult(event.event_id, answer))
    inserted = ranks.insert_events(
        sql, rows, lambda n: ranks.insert_sql(TABLE, COLUMNS, sql.postgres, n, JSON_COLUMNS)
    )
    for key, (i, result) in answers.items():
        outcomes[i] = SlotRankWritten(result) if key in inserted else SlotRankWritten(None, used(key[1]))
    return [outcome for outcome in outcomes if outcome is not None]


def _slot_input(slot: PreparedSlot) -> sampling.SlotInput:
    return sampling.SlotInput(slot.id, slot.features, slot.allowed, slot.baseline)


def _phi(featurizer: Featurizer, batch: Sequence[PreparedSlots]) -> sampling.Phi:
    """phi of a slot's context with its event's actions, their side kept by the actions' text."""

    def phi(i: int, _position: int, context: HashedFeatures) -> SparseRows:
        e = batch[i]
        return ranks.phi_of(featurizer, context, e.actions, e.ids, e.actions_text)

    return phi


def used(event_id: str) -> PersonalizerError:
    return invalid_rank(
        f"the eventId {event_id!r} was already used by another multi-slot rank call of this resource.",
        "eventId",
    )
