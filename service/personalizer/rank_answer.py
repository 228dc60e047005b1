"""A rank request's body to the loop's operation, and its answer: one copy for every door.

Used by the /v1.0 route, its fast door (service/personalizer/fast_rank.py) and the
2022-09-01-preview route, so that the three answer a rank alike, on the writer's group commit.
"""

from __future__ import annotations

from typing import Any

import orjson

from service.personalizer.schemas import RankRequestBody
from service.personalizer.service import Personalizer, RankRequest


async def serve_rank(loops: Personalizer, owner: str, body: RankRequestBody) -> bytes:
    """The rank's answer (JSON, RankResponseBody's shape), once its event is committed."""
    result = await loops.rank_batched(owner, rank_request(body))
    # Written directly: validating our own answer again through the model cost a tenth of a rank.
    answer = {
        "ranking": result.ranking,
        "eventId": result.event_id,
        "rewardActionId": result.reward_action_id,
    }
    return orjson.dumps(answer)


def rank_request(body: RankRequestBody) -> RankRequest:
    def objects(features: Any) -> list[dict[str, Any]]:
        return [features] if isinstance(features, dict) else list(features or [])

    return RankRequest(
        context=objects(body.context_features),
        actions=[{"id": a.id, "features": objects(a.features)} for a in body.actions],
        excluded=list(body.excluded_actions or []),
        event_id=body.event_id,
        defer_activation=bool(body.defer_activation),
    )
