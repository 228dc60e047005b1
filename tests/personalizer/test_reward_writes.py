"""A reward (or an activation) that learns writes its event's row once: one UPDATE of the event
and one of the loop, in one transaction, with the event's columns as a reward and an activation
leave them (service.py's `reward` and `activate` change them after the learning's locked read of
the loop, which would otherwise flush them first, and the row would be written twice)."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

from sqlalchemy import event, select

from service.personalizer.models import ANONYMOUS_OWNER, PersonalizerEvent
from service.personalizer.service import Personalizer, RankRequest

ACTIONS = [{"id": a, "features": [{"topic": a}]} for a in ("x", "y", "z")]


def _rank(loops: Personalizer, event_id: str, *, deferred: bool) -> None:
    request = RankRequest(
        context=[{"user": {"type": "a"}}], actions=ACTIONS, excluded=[], event_id=event_id,
        defer_activation=deferred,
    )  # fmt: skip
    loops.rank(ANONYMOUS_OWNER, request)


@contextmanager
def _updates(loops: Personalizer) -> Iterator[list[str]]:
    """The UPDATE statements run on the loops' engine meanwhile, each by its table."""
    seen: list[str] = []

    def record(conn: Any, cursor: Any, statement: str, *args: Any) -> None:
        words = statement.split()
        if words and words[0].upper() == "UPDATE":
            seen.append(words[1].strip('"'))

    event.listen(loops.engine, "before_cursor_execute", record)
    try:
        yield seen
    finally:
        event.remove(loops.engine, "before_cursor_execute", record)


def _event(loops: Personalizer, event_id: str) -> PersonalizerEvent:
    with loops.sessions() as session:
        found = session.scalars(select(PersonalizerEvent).where(PersonalizerEvent.event_id == event_id)).one()
        session.expunge(found)
        return found


def test_a_learning_reward_updates_its_event_once_and_leaves_it_rewarded_and_applied(
    loops: Personalizer,
) -> None:
    _rank(loops, "written-once", deferred=False)
    version = loops.loop(ANONYMOUS_OWNER).version
    with _updates(loops) as updates:
        loops.reward(ANONYMOUS_OWNER, "written-once", 0.75)
    assert sorted(updates) == ["personalizer_events", "personalizer_loops"]
    stored = _event(loops, "written-once")
    assert (stored.reward, stored.reward_count, stored.applied_reward) == (0.75, 1, 0.75)
    assert stored.rewarded_at is not None and stored.applied_at is not None
    assert stored.reward_source == "client"
    assert loops.loop(ANONYMOUS_OWNER).version == version + 1  # learned from


def test_an_activation_that_learns_updates_its_event_once_and_leaves_it_active_and_applied(
    loops: Personalizer,
) -> None:
    _rank(loops, "deferred-once", deferred=True)
    loops.reward(ANONYMOUS_OWNER, "deferred-once", 1.0)  # kept: the event is not active yet
    assert _event(loops, "deferred-once").applied_at is None
    version = loops.loop(ANONYMOUS_OWNER).version
    with _updates(loops) as updates:
        loops.activate(ANONYMOUS_OWNER, "deferred-once")
    assert sorted(updates) == ["personalizer_events", "personalizer_loops"]
    stored = _event(loops, "deferred-once")
    assert stored.activated_at is not None and stored.due_at is not None
    assert stored.due_at > stored.activated_at
    assert (stored.applied_reward, stored.reward_count) == (1.0, 1)
    assert loops.loop(ANONYMOUS_OWNER).version == version + 1
