"""A loop's multi-slot events as its challengers read them (service/personalizer/challengers.py):
each filled slot of an event is one decision, as the loop learns from it
(service/personalizer/multislot/events.py's `learn`), with the slot's own context (the event's, the
slot's features and id: multislot/sampling.py's `slot_rows`), the actions it was sampled among
(not excluded for it, not taken by a slot before it, as logged), its logged probability and the
reward the loop learned from (`rewards[j]["applied"]`). A challenger's `pi` is its served
probability of the slot's action over those same actions: conditional on the slots before it as
they were filled, Vowpal Wabbit's per-slot treatment of the conditional contextual bandit. Its
weights and scores are per slot; a slot left empty, or one not learned from, is not read.

**The cursor** is the challengers' single-slot one's, on the multi-slot log: `(applied_at,
event_id)` after the challenger's `slot_cursor_*` (migration 0028), through that log's index on
`applied_at` (`ix_personalizer_slot_events_open`), up to the same settle time before now. An
event's `applied_at` is set when its last slot is learned from, so an event is read whole, once.
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime
from typing import Any

from sqlalchemy.orm import Session

from service.personalizer import learning, repository
from service.personalizer.learning import LoopMaths
from service.personalizer.multislot import sampling
from service.rl.hashing import SparseRows
from service.rl.policy import BoolArray


@dataclass(frozen=True)
class ChallengerDecision:
    """What every decision a challenger reads has (service/rollout/offpolicy.py's `Logged`): a
    learned-from rank event (challengers.py's `LoopDecision`) or one slot of a multi-slot event."""

    event_id: str  # a rank event's eventId; a slot's key (the eventId and its position), as unique
    applied_at: datetime
    context: list[dict[str, Any]]
    actions: list[dict[str, Any]]
    chosen: int
    probability: float
    learning_mode: str
    reward: float

    @property
    def sampled(self) -> bool:
        return self.learning_mode == learning.ONLINE


@dataclass(frozen=True)
class SlotDecision(ChallengerDecision):
    """One filled, learned-from slot of a multi-slot event."""

    log_event: str  # its event's eventId: the multi-slot log's cursor
    slot: dict[str, Any]

    def allowed(self) -> BoolArray:
        return sampling.allowed_mask(self.slot, len(self.actions))

    def phi(self, maths: LoopMaths) -> SparseRows:
        context, actions, ids = learning.hashed_of(self.context, self.actions)
        return sampling.slot_rows(sampling.slot_featurizer(maths), context, actions, ids, self.slot)


@dataclass(frozen=True)
class SlotEvent:
    """A learned-from multi-slot event: its place in the log (the cursor) and its slots to read."""

    event_id: str
    applied_at: datetime
    slots: list[SlotDecision]


def slot_events_after(
    session: Session, loop_id: str, cursor: tuple[datetime | None, str | None], until: datetime, limit: int
) -> list[SlotEvent]:
    """At most `limit` learned-from multi-slot events of the loop after `cursor` in (applied_at,
    event_id) order, applied by `until`, each with its filled slots that were learned from."""
    out = []
    for r in repository.learned_slot_events_after(session, loop_id, cursor, until, limit):
        slots = []
        for j, (slot, state) in enumerate(zip(r.slots, r.rewards, strict=True)):
            if slot.get("chosen") is None or state.get("applied") is None:
                continue
            slots.append(
                SlotDecision(
                    sampling.slot_key(r.event_id, j),
                    r.applied_at,
                    r.context,
                    r.actions,
                    int(slot["chosen"]),
                    float(slot["probability"]),
                    r.learning_mode,
                    float(state["applied"]),
                    log_event=r.event_id,
                    slot=slot,
                )
            )
        out.append(SlotEvent(r.event_id, r.applied_at, slots))
    return out
