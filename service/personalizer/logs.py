"""The loop's log of rank events: its date range, its deletion, apprentice agreement, retention.

The log is both tables, the rank events and the multi-slot rank events (EVENT_TABLES), except for
apprentice agreement, which counts single-slot events.

* `GET logs/properties`: `dateRange {from, to}`, the first and last kept event's rank time (both
  null when the log is empty).
* `DELETE logs`: every event of the loop, including those still waiting for their reward. The
  usual reason to delete a log is to forget what it holds, and an open event holds the same
  context and actions as a closed one; a reward sent for a deleted event then gets 404. What theta
  learned stays (`DELETE model` forgets that); evaluations already computed stay.
* Apprentice agreement (`GET apprentice`, this service's own: Personalizer showed it only in its
  portal): of the events served in Apprentice mode, how many had the policy's own first choice
  equal to the baseline that was served (`personalizer_events.policy_choice`).
* Retention: the workers' sweep of both tables, `delete_expired_events`, is chores.py's.
"""

from __future__ import annotations

from datetime import datetime
from typing import Any

from sqlalchemy.orm import Session

from service.db import iso_z, transaction
from service.personalizer import repository
from service.personalizer.learning import APPRENTICE
from service.personalizer.models import PersonalizerEvent, PersonalizerSlotEvent
from service.personalizer.service import Personalizer

EVENT_TABLES: tuple[type[PersonalizerEvent] | type[PersonalizerSlotEvent], ...] = (
    PersonalizerEvent,
    PersonalizerSlotEvent,
)
"""The loop's log: its rank events and its multi-slot rank events (service/personalizer/multislot/)."""


def log_properties(loops: Personalizer, owner: str) -> dict[str, Any]:
    loop_id = loops.loop(owner).id
    with transaction(loops.sessions) as session:
        ranges = [repository.created_range(session, e, loop_id) for e in EVENT_TABLES]
    firsts = [first for first, _ in ranges if first is not None]
    lasts = [last for _, last in ranges if last is not None]
    return {"dateRange": {"from": iso_z(min(firsts, default=None)), "to": iso_z(max(lasts, default=None))}}


def delete_logs(loops: Personalizer, owner: str) -> int:
    """Deletes every event of the owner's loop (single- and multi-slot); the number deleted."""
    loop_id = loops.loop(owner).id
    deleted = 0
    with transaction(loops.sessions) as session:
        for e in EVENT_TABLES:
            deleted += repository.delete_loop_events(session, e, loop_id)
    return deleted


def apprentice_agreement(
    loops: Personalizer, owner: str, since: datetime | None = None, until: datetime | None = None
) -> dict[str, Any]:
    """Agreement of the policy with the baseline over the kept Apprentice events in [since, until)."""
    loop = loops.loop(owner)
    with transaction(loops.sessions) as session:
        events, agreed, rewarded, reward_sum = repository.agreement_counts(
            session, loop.id, APPRENTICE, since=since, until=until
        )
    return {
        "learningMode": loop.learning_mode,
        "events": int(events),
        "agreements": int(agreed),
        "agreementRate": int(agreed) / int(events) if events else None,
        "rewardedEvents": int(rewarded),
        "baselineAverageReward": float(reward_sum) / int(rewarded) if rewarded else None,
    }


def loops_by_owner(session: Session) -> dict[str, str]:
    """Each API key's loop id (`pgs keys list`); the anonymous loop has no key."""
    return {owner: loop_id for owner, loop_id in repository.owners_and_loops(session) if owner}
