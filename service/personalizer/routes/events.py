"""The routes both API shapes serve alike: rank, reward and activate, one copy of each function.

The /v1.0 application and the 2022-09-01-preview router each register them under their own
paths (`add_event_routes`), so that an event is ranked, rewarded and activated the same way
whichever shape a call uses. Rank is async: its event is committed by the writer's group commit.
"""

from __future__ import annotations

from fastapi import APIRouter, FastAPI
from fastapi.responses import Response

from service.personalizer.deps import Loops, Owner
from service.personalizer.rank_answer import serve_rank
from service.personalizer.schemas import RankRequestBody, RankResponseBody, RewardRequestBody


async def rank(body: RankRequestBody, owner: Owner, loops: Loops) -> Response:
    return Response(await serve_rank(loops, owner, body), status_code=201, media_type="application/json")


def reward(eventId: str, body: RewardRequestBody, owner: Owner, loops: Loops) -> Response:
    loops.reward(owner, eventId, body.value)
    return Response(status_code=204)


def activate(eventId: str, owner: Owner, loops: Loops) -> Response:
    loops.activate(owner, eventId)
    return Response(status_code=204)


def add_event_routes(target: FastAPI | APIRouter, prefix: str = "") -> None:
    """`POST {prefix}/rank`, `{prefix}/events/{eventId}/reward` and `.../activate` on `target`."""
    target.add_api_route(
        f"{prefix}/rank",
        rank,
        methods=["POST"],
        status_code=201,
        response_model=RankResponseBody,
        response_model_by_alias=True,
    )
    target.add_api_route(f"{prefix}/events/{{eventId}}/reward", reward, methods=["POST"], status_code=204)
    target.add_api_route(f"{prefix}/events/{{eventId}}/activate", activate, methods=["POST"], status_code=204)
