"""HTTP routes of the challengers' score history and of a challenger's theta import (docs/rollout.md).
Thin: parse, call the service, shape."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Header, Query, Response

from service.api.deps import PolicyId, SessionDep
from service.auth.caller import CallerDep
from service.rollout import history_service
from service.rollout.history_schemas import ChallengerThetaIn, ScoreHistoryOut
from service.rollout.router import ERRORS, NOT_FOUND, ChallengerId
from service.rollout.schemas import ChallengerTheta
from service.rollout.service import challenger_theta
from service.schemas import ID_PATTERN

router = APIRouter(prefix="/v1", tags=["rollout"])


@router.get(
    "/policies/{policy_id}/score-history",
    response_model=ScoreHistoryOut,
    summary="Each challenger's and its champion's estimate and interval over the log, oldest first",
    responses={404: NOT_FOUND},
)
def score_history(
    policy_id: PolicyId,
    session: SessionDep,
    caller: CallerDep,
    challenger_id: Annotated[
        str | None, Query(pattern=ID_PATTERN, description="Only this challenger's points.")
    ] = None,
) -> ScoreHistoryOut:
    return history_service.score_history(session, policy_id, caller=caller, challenger_id=challenger_id)


@router.put(
    "/policies/{policy_id}/challengers/{challenger_id}/theta",
    response_model=ChallengerTheta,
    summary="Import a challenger's theta (and learner, state, floor) as its next version",
    responses={
        **ERRORS,
        412: {"description": "The version in If-Match is stale"},
        428: {"description": "If-Match is missing"},
    },
)
def put_challenger_theta(
    policy_id: PolicyId,
    challenger_id: ChallengerId,
    body: ChallengerThetaIn,
    session: SessionDep,
    caller: CallerDep,
    response: Response,
    if_match: Annotated[str | None, Header(description="The challenger's version read, e.g. 3")] = None,
) -> ChallengerTheta:
    history_service.import_theta(session, policy_id, challenger_id, body, if_match, caller=caller)
    out = challenger_theta(session, policy_id, challenger_id, caller=caller)
    response.headers["ETag"] = f'"{out.version}"'
    return out
