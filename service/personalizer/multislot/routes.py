"""The multi-slot routes: `POST multislot/rank`, `multislot/events/{eventId}/reward`, `.../activate`.

Registered under /v1.1-preview.1 (the version that introduced them) by router.py and in the
2022-09-01-preview shape (`?api-version=`) by preview.py: one copy of each function, on the same
loops, keys, modes and configuration as single-slot rank.
"""

from __future__ import annotations

import orjson
from fastapi import APIRouter, FastAPI
from fastapi.responses import Response

from service.personalizer.deps import Loops, Owner
from service.personalizer.multislot import events
from service.personalizer.multislot.schemas import (
    MultiSlotRankRequestBody,
    MultiSlotRankResponseBody,
    MultiSlotRewardRequestBody,
    multi_slot_request,
    slot_rewards,
)
from service.personalizer.service import Personalizer

V1_1_PREVIEW_1 = "/v1.1-preview.1"


async def serve_multi_slot_rank(loops: Personalizer, owner: str, body: MultiSlotRankRequestBody) -> bytes:
    """The answer (JSON, MultiSlotRankResponseBody's shape) once the event is committed: the route's
    and its fast door's (service/personalizer/fast_rank.py)."""
    result = await events.rank(loops, owner, multi_slot_request(body))
    return orjson.dumps({"slots": result.slots, "eventId": result.event_id})


async def multi_slot_rank(body: MultiSlotRankRequestBody, owner: Owner, loops: Loops) -> Response:
    answer = await serve_multi_slot_rank(loops, owner, body)
    return Response(answer, status_code=201, media_type="application/json")


def multi_slot_reward(eventId: str, body: MultiSlotRewardRequestBody, owner: Owner, loops: Loops) -> Response:
    events.reward(loops, owner, eventId, slot_rewards(body))
    return Response(status_code=204)


def multi_slot_activate(eventId: str, owner: Owner, loops: Loops) -> Response:
    events.activate(loops, owner, eventId)
    return Response(status_code=204)


def add_multi_slot_routes(target: FastAPI | APIRouter, prefix: str = "") -> None:
    target.add_api_route(
        f"{prefix}/multislot/rank", multi_slot_rank, methods=["POST"], status_code=201,
        response_model=MultiSlotRankResponseBody, response_model_by_alias=True,
    )  # fmt: skip
    target.add_api_route(
        f"{prefix}/multislot/events/{{eventId}}/reward", multi_slot_reward, methods=["POST"], status_code=204
    )
    target.add_api_route(
        f"{prefix}/multislot/events/{{eventId}}/activate",
        multi_slot_activate,
        methods=["POST"],
        status_code=204,
    )
