"""A multi-slot event's life after its rank: per-slot rewards, activation, the default reward.

Each slot is learned from once, with its own reward, probability, allowed actions and features
(sampling.slot_rows), by the loop's learner, whoever gets there first: a client's reward (earliest,
on an active event), the activation (earliest, the rewards sent before it), or a worker closing the
window (service/personalizer/chores.py's `apply_due_slot_rewards`: the sum of a slot's rewards
with `rewardAggregation: sum`, else the loop's `defaultReward` for every slot still open). The
rules of single-slot events (service/personalizer/service.py) hold slot by slot, and so does their
concurrency: an update locks its event row, then its loop; the sweep takes due events with
``FOR UPDATE SKIP LOCKED`` (SQLite has one writer); a slot's state (`rewards[j]["open"]`) is
changed only under that lock, so a slot is learned from exactly once. The event is closed
(`applied_at`) when no slot is open.
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Sequence
from datetime import timedelta

from sqlalchemy.orm import Session

from service.db import transaction, utcnow
from service.personalizer import learning, ranks
from service.personalizer.errors import PersonalizerError
from service.personalizer.learning import LoopMaths
from service.personalizer.models import PersonalizerSlotEvent
from service.personalizer.multislot import requests, sampling
from service.personalizer.multislot.ranks import (
    SlotRankResult,
    SlotRankWrite,
    SlotRankWritten,
    write_slot_ranks,
)
from service.personalizer.service import (
    EARLIEST,
    SUM,
    Learned,
    Personalizer,
    Step,
    learn_steps,
    locked_event,
)

Work = list[tuple[int, float, str]]
"""(slot position, reward, source) of one event, to learn from."""


def rank_alone(loops: Personalizer, owner: str, request: requests.MultiSlotRequest) -> SlotRankResult:
    """Serve and log one multi-slot rank in a transaction of its own (no writer: scripts, tests)."""
    return loops.write_alone(owner, requests.prepare(owner, request), write_slot_ranks)


async def rank(loops: Personalizer, owner: str, request: requests.MultiSlotRequest) -> SlotRankResult:
    """The route's: the event committed by the writer's next group commit (with the ranks in flight)."""
    if loops.writer is None:
        return await asyncio.to_thread(rank_alone, loops, owner, request)
    written = await loops.write_batched(
        owner, SlotRankWrite(requests.prepare(owner, request)), SlotRankWritten
    )
    return loops.answered(owner, written)


def check_rewards(event_id: str, rewards: Sequence[tuple[str, float]]) -> None:
    if not 1 <= len(event_id) <= ranks.MAX_ID_LENGTH:
        raise _invalid_reward(f"an eventId must have 1 to {ranks.MAX_ID_LENGTH} characters.", "eventId")
    if not rewards:
        raise _invalid_reward("the reward list is empty: send at least one {slotId, value}.", "reward")
    for slot_id, value in rewards:
        if not 1 <= len(slot_id) <= ranks.MAX_ID_LENGTH:
            raise _invalid_reward(f"a slotId must have 1 to {ranks.MAX_ID_LENGTH} characters.", "reward")
        if not math.isfinite(value):
            raise _invalid_reward(f"the reward of slot {slot_id!r} must be a finite number.", "reward")


def reward(loops: Personalizer, owner: str, event_id: str, rewards: Sequence[tuple[str, float]]) -> None:
    """Rewards for some of an event's slots (in order; a slot may be rewarded by several calls).

    A slotId that is not one of the event's slots is a 400 and nothing of the call is kept."""
    check_rewards(event_id, rewards)
    learned = Learned()
    with transaction(loops.sessions) as session:
        loop, event = locked_event(session, owner, PersonalizerSlotEvent, event_id, "multi-slot rank event")
        position = {str(s["id"]): j for j, s in enumerate(event.slots)}
        unknown = sorted({slot_id for slot_id, _ in rewards} - set(position))
        if unknown:
            raise _invalid_reward(
                f"the event {event_id!r} has no slot {', '.join(repr(u) for u in unknown)}; its slots are "
                f"{sorted(position)}.",
                "reward",
            )
        now = utcnow()
        states = [dict(r) for r in event.rewards]
        work: Work = []
        for slot_id, value in rewards:
            j = position[slot_id]
            state = states[j]
            if not state["open"]:
                continue  # learned already, or an empty slot: ignored, as a late reward is
            if loop.reward_aggregation == SUM:
                if event.due_at is not None and now >= event.due_at:
                    continue  # after its window: ignored
                state["reward"] = (state["reward"] or 0.0) + value
            elif state["count"] > 0:
                continue  # earliest: the first reward wins
            else:
                state["reward"] = value
                if event.activated_at is not None:
                    work.append((j, value, "client"))
            state["count"] += 1
        event.rewards = states
        event.reward_count += len(rewards)
        event.rewarded_at = now
        if work:
            learn(session, [(event, work)], loop.id, learned)
    learned.publish()


def activate(loops: Personalizer, owner: str, event_id: str) -> None:
    """The event's window opens; with `earliest`, the slots rewarded before are learned from now."""
    if not 1 <= len(event_id) <= ranks.MAX_ID_LENGTH:
        raise PersonalizerError(
            400, requests.INVALID_ACTIVATE,
            f"Invalid activate event request: an eventId must have 1 to {ranks.MAX_ID_LENGTH} characters.",
            "eventId",
        )  # fmt: skip
    learned = Learned()
    with transaction(loops.sessions) as session:
        loop, event = locked_event(session, owner, PersonalizerSlotEvent, event_id, "multi-slot rank event")
        if event.activated_at is not None:
            return
        event.activated_at = utcnow()
        event.due_at = event.activated_at + timedelta(seconds=loop.reward_wait_seconds)
        if loop.reward_aggregation == EARLIEST:
            work = [
                (j, float(state["reward"]), "client")
                for j, state in enumerate(event.rewards)
                if state["open"] and state["count"] > 0 and state["reward"] is not None
            ]
            if work:
                learn(session, [(event, work)], loop.id, learned)
    learned.publish()


def learn(
    session: Session, items: list[tuple[PersonalizerSlotEvent, Work]], loop_id: str, learned: Learned
) -> None:
    """Learns from each event's slots in order (service.py's `learn_steps`); each slot learned is
    closed, and an event with no slot open is closed."""

    def plan(maths: LoopMaths) -> list[Step | None]:
        featurizer = sampling.slot_featurizer(maths)
        steps: list[Step | None] = []
        for event, work in items:
            on = event.learning_mode != learning.LOGGING_ONLY and bool(work)
            context, actions, ids = learning.hashed_of(event.context, event.actions) if on else (None, [], [])
            for j, value, _ in work:
                slot = event.slots[j]
                if on and context is not None and slot["chosen"] is not None:
                    steps.append(Step(
                        sampling.slot_rows(featurizer, context, actions, ids, slot),
                        sampling.allowed_mask(slot, len(event.actions)), int(slot["chosen"]),
                        float(slot["minProbability"]), value, f"slot {j} of event {event.event_id}",
                    ))  # fmt: skip
                else:
                    steps.append(None)
        return steps

    learn_steps(session, loop_id, learned, plan)
    now = utcnow()
    for event, work in items:
        states = [dict(r) for r in event.rewards]
        for j, value, source in work:
            states[j].update(open=False, applied=value, source=source)
        event.rewards = states
        if not any(s["open"] for s in states):
            event.applied_at = now


def _invalid_reward(message: str, target: str) -> PersonalizerError:
    return PersonalizerError(400, requests.INVALID_REWARD, f"Invalid reward request: {message}", target)
