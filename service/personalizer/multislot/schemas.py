"""The multi-slot API's JSON bodies (the reference's `MultiSlotRankRequest`, `SlotRequest`,
`MultiSlotRankResponse`, `MultiSlotRewardRequest`), camelCase on the wire.

What the reference requires (actions, slots, a slot's baselineAction, a reward list) is optional
here, so that its absence is refused by requests.py with Personalizer's code and words rather
than by the framework's validation."""

from __future__ import annotations

from pydantic import Field

from service.personalizer.multislot.requests import MultiSlotRequest, SlotRequest
from service.personalizer.schemas import JsonObjects, RankableAction, _Body


class SlotRequestBody(_Body):
    id: str
    features: JsonObjects = Field(default_factory=list)
    excluded_actions: list[str] | None = Field(None, alias="excludedActions")
    baseline_action: str | None = Field(None, alias="baselineAction")


class MultiSlotRankRequestBody(_Body):
    context_features: JsonObjects | None = Field(None, alias="contextFeatures")
    actions: list[RankableAction] | None = None
    slots: list[SlotRequestBody] | None = None
    event_id: str | None = Field(None, alias="eventId")
    defer_activation: bool | None = Field(None, alias="deferActivation")


class SlotResponseBody(_Body):
    id: str
    reward_action_id: str | None = Field(
        None, alias="rewardActionId", description="absent for a slot left empty"
    )


class MultiSlotRankResponseBody(_Body):
    slots: list[SlotResponseBody]
    event_id: str = Field(alias="eventId")


class SlotRewardBody(_Body):
    slot_id: str = Field(alias="slotId")
    value: float


class MultiSlotRewardRequestBody(_Body):
    reward: list[SlotRewardBody] | None = None


def _objects(features: JsonObjects | None) -> list[dict[str, object]]:
    return [features] if isinstance(features, dict) else list(features or [])


def multi_slot_request(body: MultiSlotRankRequestBody) -> MultiSlotRequest:
    return MultiSlotRequest(
        context=_objects(body.context_features),
        actions=[{"id": a.id, "features": _objects(a.features)} for a in body.actions or []],
        slots=[
            SlotRequest(s.id, _objects(s.features), list(s.excluded_actions or []), s.baseline_action)
            for s in body.slots or []
        ],
        event_id=body.event_id,
        defer_activation=bool(body.defer_activation),
    )


def slot_rewards(body: MultiSlotRewardRequestBody) -> list[tuple[str, float]]:
    return [(r.slot_id, r.value) for r in body.reward or []]
