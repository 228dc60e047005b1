"""A multi-slot rank request: its rules, each refused with Personalizer's code, and its features
hashed, all before anything is written (a refused request logs nothing).

The rules (the reference's, `MultiSlotRankRequest` and `SlotRequest`; 400 `InvalidRankRequest`,
"Invalid request." in Personalizer's words, and which rule in ours):

* 1 to 50 actions, unique ids of 1 to 256 characters; 1 to 50 slots, unique ids of 1 to 256;
* every slot has a `baselineAction`: one of the actions, not among the slot's `excludedActions`,
  and no two slots share one;
* a slot's `excludedActions` name actions of the request (as single-slot rank requires here);
* an eventId of 1 to 256 characters; features that can be read (finite numbers).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from service.personalizer import ranks
from service.personalizer.errors import PersonalizerError
from service.rl.hashing import FeatureError, HashedFeatures
from service.rl.policy import BoolArray

MAX_SLOTS = 50
INVALID_RANK = "InvalidRankRequest"
INVALID_REWARD = "InvalidRewardRequest"
INVALID_ACTIVATE = "InvalidEventIdToActivate"


def invalid_rank(message: str, target: str | None = None) -> PersonalizerError:
    return PersonalizerError(400, INVALID_RANK, f"Invalid request: {message}", target)


@dataclass(frozen=True)
class SlotRequest:
    id: str
    features: list[dict[str, Any]]
    excluded: list[str]
    baseline: str | None


@dataclass(frozen=True)
class MultiSlotRequest:
    context: list[dict[str, Any]]
    actions: list[dict[str, Any]]  # [{"id": str, "features": [objects]}]
    slots: list[SlotRequest]
    event_id: str | None
    defer_activation: bool


@dataclass(frozen=True)
class PreparedSlot:
    id: str
    features: HashedFeatures
    allowed: BoolArray  # the actions not excluded for this slot
    baseline: int  # index into the actions
    stored: dict[str, Any]  # the slot as logged: id, features, excluded, baseline


@dataclass(frozen=True)
class PreparedSlots:
    """A checked multi-slot rank of one owner, its features hashed (which needs no loop setting)."""

    owner: str
    event_id: str
    ids: list[str]
    context: HashedFeatures
    actions: list[HashedFeatures]
    slots: list[PreparedSlot]
    defer_activation: bool
    actions_text: bytes | None  # the actions as JSON: their text in the event, the key of phi's side
    json: tuple[str, str]  # the event's context and actions as JSON text


def prepare(owner: str, request: MultiSlotRequest) -> PreparedSlots:
    """The request checked (a 400 for each rule above) and its features hashed."""
    if request.event_id is not None and not 1 <= len(request.event_id) <= ranks.MAX_ID_LENGTH:
        raise invalid_rank(f"an eventId must have 1 to {ranks.MAX_ID_LENGTH} characters.", "eventId")
    ids = _action_ids(request.actions)
    _check_slots(request.slots, ids)
    context_text = ranks.json_bytes(request.context)
    actions_text = ranks.json_bytes(request.actions)
    index = {action_id: k for k, action_id in enumerate(ids)}
    try:
        context = ranks.hashed(request.context, context_text)
        actions = ranks.offered(request.actions, actions_text)
        slots = [
            PreparedSlot(
                id=slot.id,
                features=ranks.hashed(slot.features),
                allowed=_allowed(ids, slot.excluded),
                baseline=index[str(slot.baseline)],
                stored={
                    "id": slot.id,
                    "features": slot.features,
                    "excluded": list(slot.excluded),
                    "baseline": slot.baseline,
                },
            )
            for slot in request.slots
        ]
    except FeatureError as exc:
        raise invalid_rank(f"features could not be read: {exc}.") from None
    return PreparedSlots(
        owner=owner,
        event_id=request.event_id if request.event_id is not None else ranks.new_event_id(),
        ids=ids,
        context=context,
        actions=actions,
        slots=slots,
        defer_activation=request.defer_activation,
        actions_text=actions_text,
        json=(
            context_text.decode() if context_text is not None else ranks.json_text(request.context),
            actions_text.decode() if actions_text is not None else ranks.json_text(request.actions),
        ),
    )


def _allowed(ids: list[str], excluded: list[str]) -> BoolArray:
    out = set(excluded)
    return np.array([i not in out for i in ids], dtype=np.bool_)


def _action_ids(actions: list[dict[str, Any]]) -> list[str]:
    if not actions:
        raise invalid_rank("a multi-slot rank request needs at least one action.", "actions")
    if len(actions) > ranks.MAX_ACTIONS:
        raise invalid_rank(
            f"at most {ranks.MAX_ACTIONS} actions may be offered, not {len(actions)}.", "actions"
        )
    ids = [str(a["id"]) for a in actions]
    if any(not 1 <= len(i) <= ranks.MAX_ID_LENGTH for i in ids):
        raise invalid_rank(f"every action id must have 1 to {ranks.MAX_ID_LENGTH} characters.", "actions")
    if len(set(ids)) != len(ids):
        raise invalid_rank("action ids must be unique within a rank request.", "actions")
    return ids


def _check_slots(slots: list[SlotRequest], ids: list[str]) -> None:
    if not slots:
        raise invalid_rank("a multi-slot rank request needs at least one slot.", "slots")
    if len(slots) > MAX_SLOTS:
        raise invalid_rank(f"at most {MAX_SLOTS} slots may be ranked, not {len(slots)}.", "slots")
    known = set(ids)
    seen_ids: set[str] = set()
    baselines: dict[str, str] = {}
    for slot in slots:
        if not 1 <= len(slot.id) <= ranks.MAX_ID_LENGTH:
            raise invalid_rank(f"every slot id must have 1 to {ranks.MAX_ID_LENGTH} characters.", "slots")
        if slot.id in seen_ids:
            raise invalid_rank(f"slot ids must be unique: {slot.id!r} is given twice.", "slots")
        seen_ids.add(slot.id)
        unknown = sorted(set(slot.excluded) - known)
        if unknown:
            raise invalid_rank(
                f"the excludedActions of slot {slot.id!r} name ids that are not among the actions: "
                f"{unknown}.",
                "slots",
            )
        if slot.baseline is None:
            raise invalid_rank(f"slot {slot.id!r} has no baselineAction: every slot must have one.", "slots")
        if slot.baseline not in known:
            raise invalid_rank(
                f"the baselineAction {slot.baseline!r} of slot {slot.id!r} is not among the actions.", "slots"
            )
        if slot.baseline in slot.excluded:
            raise invalid_rank(
                f"the baselineAction {slot.baseline!r} of slot {slot.id!r} is among its excludedActions.",
                "slots",
            )
        if slot.baseline in baselines:
            raise invalid_rank(
                f"slots {baselines[slot.baseline]!r} and {slot.id!r} have the same baselineAction "
                f"{slot.baseline!r}: each slot must have its own.",
                "slots",
            )
        baselines[slot.baseline] = slot.id
