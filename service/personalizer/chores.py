"""Personalizer's sweeps, which the workers' chores run (service/chores/schedule.py registers
them): each works in the chore's transaction and returns how many rows it handled.

* Default rewards: an event activated `rewardWaitTime` ago and not learned from yet is learned from
  with the sum of its rewards (`rewardAggregation: sum`) or the loop's `defaultReward` when it got
  none, slot by slot for a multi-slot event; deferred events never activated have no window. Due
  events are taken with `SKIP LOCKED`, so workers share the work.
* Retention: an event ranked more than `logRetentionDays` ago (-1: never) is deleted from both logs
  once it is closed (learned from, or never activated); one whose window is open, or whose default
  reward a worker has not applied yet, is kept until then.
* Challengers (challengers.py) and the rollback guard (safe_rollout.py) read both logs merged in the
  order they were learned from, up to `SETTLE_SECONDS` before now, in the challengers' lock order.
"""

from __future__ import annotations

import itertools
from collections import defaultdict
from collections.abc import Callable, Sequence
from datetime import datetime, timedelta

from pydantic.alias_generators import to_camel
from sqlalchemy.event import listen
from sqlalchemy.orm import Session

from service.db import utcnow
from service.personalizer import repository
from service.personalizer import theta as theta_store
from service.personalizer.challenger_slots import SlotDecision, SlotEvent, slot_events_after
from service.personalizer.challengers import (
    SETTLE_SECONDS,
    WORKER,
    Decision,
    LoopChallengerModel,
    LoopDecision,
    basis_of,
    events_after,
    promote_locked,
    scoreboard,
)
from service.personalizer.logs import EVENT_TABLES
from service.personalizer.models import PersonalizerEvent, PersonalizerLoop, PersonalizerSlotEvent
from service.personalizer.multislot.events import Work, learn
from service.personalizer.repository import DueEvent, lock_loop
from service.personalizer.rollout import ensure, locked_loop, locked_rollout, restore
from service.personalizer.service import Learned, apply_rewards
from service.rollout.interface import (
    LoopRollout,
    ScoreRecorder,
    ScoreSchedule,
    observe,
    range_holding,
    scale_of,
    watch,
    widen,
)

# --- default rewards ------------------------------------------------------------------------------


def _apply_due(
    session: Session,
    model: type[DueEvent],
    batch: int,
    now: datetime | None,
    learn_loop: Callable[[PersonalizerLoop, list[DueEvent], Learned], None],
) -> int:
    """Up to `batch` events of `model` whose reward window closed by `now`, oldest first (locked and
    skipped as `take` says), learned from a loop at a time (`learn_loop`, on the loop locked) in
    loop id order, theta's changes published once the transaction commits; the number taken."""
    due = repository.due_events(session, model, batch, now)
    by_loop: dict[str, list[DueEvent]] = defaultdict(list)
    for event in due:
        by_loop[event.loop_id].append(event)
    learned = Learned()
    for loop_id in sorted(by_loop):
        learn_loop(lock_loop(session, loop_id), by_loop[loop_id], learned)
    listen(session, "after_commit", lambda _session: learned.publish(), once=True)
    return len(due)


def apply_due_rewards(session: Session, batch: int, *, now: datetime | None = None) -> int:
    """Learn from up to `batch` rank events whose window closed; the number applied."""

    def learn_loop(loop: PersonalizerLoop, events: list[PersonalizerEvent], learned: Learned) -> None:
        work = [
            (e, e.reward, "client")
            if e.reward_count > 0 and e.reward is not None
            else (e, loop.default_reward, "default")
            for e in events
        ]
        apply_rewards(session, work, loop.id, learned)

    return _apply_due(session, PersonalizerEvent, batch, now, learn_loop)


def apply_due_slot_rewards(session: Session, batch: int, *, now: datetime | None = None) -> int:
    """Close up to `batch` multi-slot events whose window closed, learning every slot still open;
    the number closed."""

    def learn_loop(loop: PersonalizerLoop, events: list[PersonalizerSlotEvent], learned: Learned) -> None:
        items = []
        for event in events:
            work: Work = [
                (j, float(state["reward"]), "client")
                if state["count"] > 0 and state["reward"] is not None
                else (j, loop.default_reward, "default")
                for j, state in enumerate(event.rewards)
                if state["open"]
            ]
            items.append((event, work))
        learn(session, items, loop.id, learned)

    return _apply_due(session, PersonalizerSlotEvent, batch, now, learn_loop)


# --- retention ------------------------------------------------------------------------------------


def delete_expired_events(session: Session, batch: int, *, now: datetime | None = None) -> int:
    """Delete up to `batch` closed events older than their loop's `logRetentionDays`, oldest first
    in each loop; the number deleted."""
    now = now or utcnow()
    kept = repository.loops_with_retention(session)
    deleted = 0
    for (loop_id, days), e in itertools.product(kept, EVENT_TABLES):
        if deleted >= batch:
            break
        ids = repository.take_closed_events(
            session, e, loop_id, before=now - timedelta(days=int(days)), limit=batch - deleted
        )
        if ids:
            repository.delete_events(session, e, loop_id, ids)
        deleted += len(ids)
    return deleted


# --- challengers and the guard --------------------------------------------------------------------

Cursor = tuple[datetime | None, str | None]


def _log_after(
    session: Session, loop_id: str, cursor: Cursor, slot_cursor: Cursor, until: datetime, batch: int
) -> tuple[list[LoopDecision], list[SlotEvent], Sequence[Decision]]:
    """At most `batch` of the loop's learned-from rank events after `cursor` and as many multi-slot
    events after `slot_cursor`, applied by `until`; and both logs in one order, the time each was
    learned from (each log's cursor kept apart)."""
    rows = events_after(session, loop_id, cursor, until, batch)
    slotted = slot_events_after(session, loop_id, slot_cursor, until, batch)
    decisions: list[Decision] = sorted(
        [*rows, *(d for e in slotted for d in e.slots)], key=lambda d: (d.applied_at, d.event_id)
    )
    return rows, slotted, decisions


def learn_and_score(
    session: Session,
    batch: int,
    *,
    clip: float,
    now: datetime | None = None,
    history: ScoreSchedule | None = None,
) -> int:
    """One transaction: every active challenger of every loop reads at most `batch` events after
    its cursor, is scored on them (its scores recorded over time on `history`'s schedule:
    service/rollout/score_history.py) and learns from them; one whose loop has
    `isAutoOptimizationEnabled` and whose rule allows it is promoted (trigger `auto`). The most
    events one challenger read (the chore's runner sweeps again while it is `batch`)."""
    until = (now or utcnow()) - timedelta(seconds=SETTLE_SECONDS)
    challengers = repository.take_active_challengers(session)
    most = 0
    promoted: set[str] = set()
    for challenger in challengers:
        loop_id = challenger.loop_id
        if loop_id is None or loop_id in promoted or challenger.settings is None:
            continue
        rows, slotted, decisions = _log_after(
            session, loop_id, (challenger.cursor_time, challenger.cursor_event),
            (challenger.slot_cursor_time, challenger.slot_cursor_event), until, batch,
        )  # fmt: skip
        most = max(most, len(rows), len(slotted))
        rollout = repository.rollout_row(session, loop_id)
        if rollout is None:  # made with every challenger since migration 0027 (which made the others')
            ensure(session, loop_id)
            rollout = repository.rollout_row(session, loop_id)
            assert rollout is not None
        rewards = [d.reward for d in decisions]
        wider = range_holding(rollout.reward_low, rollout.reward_high, rewards)
        if (
            decisions
            and not rollout.reward_range_declared
            and wider != (rollout.reward_low, rollout.reward_high)
        ):
            locked_rollout(session, loop_id)  # the challenger's lock is held: the module's order
            widen(rollout, rewards)  # a wider range: a new basis, every board afresh
        board, scale = scoreboard(session, challenger, rollout, clip)
        if rows or slotted:
            basis = basis_of(session, rollout)
            model = LoopChallengerModel(challenger.settings, challenger.theta, challenger.learner_state)
            recorder = ScoreRecorder(session, challenger, basis, scale, history or ScoreSchedule())
            version = repository.loop_version(session, loop_id)
            learned = 0
            for d in decisions:
                learned += observe(model, board, scale, d)[1]
                recorder.observe(board, version, d.applied_at)
            challenger.theta = theta_store.encode(model.theta)
            challenger.learner_state = None if model.state is None else theta_store.encode_state(model.state)
            challenger.settings = {**challenger.settings, "baseline_value": model.baseline}
            challenger.learned += learned
            challenger.version += 1
            if rows:
                challenger.cursor_time, challenger.cursor_event = rows[-1].applied_at, rows[-1].event_id
            if slotted:
                challenger.slot_cursor_time = slotted[-1].applied_at
                challenger.slot_cursor_event = slotted[-1].event_id
            challenger.updated_at = utcnow()
            challenger.score = {"basis": basis, "board": board.to_json()}
            recorder.close(board)
        auto = repository.auto_optimization(session, loop_id)
        if auto and board.eligible(scale, rollout.rule):
            locked_rollout(session, loop_id)  # the challenger's lock is held: the module's order
            loop = locked_loop(session, loop_id)
            promote_locked(
                session, challenger, rollout, loop, board, scale, trigger="auto", actor=WORKER, forced=False
            )  # fmt: skip
            promoted.add(loop_id)  # the others' scores start afresh against the new champion
            listen(session, "after_commit", lambda _s, i=loop_id: theta_store.CACHE.forget(i), once=True)
    return most


def guard_loops(session: Session, batch: int, *, clip: float, now: datetime | None = None) -> int:
    """One transaction: each armed guard of a loop reads at most `batch` of the loop's learned-from
    events after its cursor (applied `SETTLE_SECONDS` ago, as the challengers read them); a look
    that fires rolls the loop back. The most events one guard read."""
    until = (now or utcnow()) - timedelta(seconds=SETTLE_SECONDS)
    most = 0
    for rollout in repository.take_armed_rollout_rows(session):
        rows, slotted, decisions = _log_after(
            session, rollout.loop_id, (rollout.guard_cursor_time, rollout.guard_cursor_event),
            (rollout.guard_slot_cursor_time, rollout.guard_slot_cursor_event), until, batch,
        )  # fmt: skip
        most = max(most, len(rows), len(slotted))
        if not rows and not slotted:
            continue
        if slotted:  # an event without a filled slot moves the cursor too
            rollout.guard_slot_cursor_time = slotted[-1].applied_at
            rollout.guard_slot_cursor_event = slotted[-1].event_id

        def advance(event: Decision, rollout: LoopRollout = rollout) -> None:
            if isinstance(event, SlotDecision):
                rollout.guard_slot_cursor_time = event.applied_at
                rollout.guard_slot_cursor_event = event.log_event
            else:
                rollout.guard_cursor_time, rollout.guard_cursor_event = event.applied_at, event.event_id

        fired = watch(rollout, scale_of(rollout, clip), [(d, d) for d in decisions], advance)
        if fired is None:
            continue
        loop = locked_loop(session, rollout.loop_id)  # the rollout row is held: the module's order
        details = {to_camel(k): v for k, v in fired.items()}
        restore(session, loop, rollout, trigger="guard", actor=WORKER, details=details)
        listen(session, "after_commit", lambda _s, i=loop.id: theta_store.CACHE.forget(i), once=True)
    return most
