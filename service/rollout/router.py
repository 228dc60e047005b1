"""HTTP routes of safe rollout (docs/rollout.md). Thin: parse, call the service, shape."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Path, Response, status

from service.api.deps import PolicyId, SessionDep, SettingsDep
from service.auth.caller import CallerDep
from service.rollout import service
from service.rollout.schemas import (
    ChallengerCreate,
    ChallengerList,
    ChallengerOut,
    ChallengerTheta,
    PromoteIn,
    RolloutEventOut,
    RolloutHistoryOut,
    RolloutSettings,
    SafeRolloutOut,
)
from service.schemas import ID_PATTERN

router = APIRouter(prefix="/v1", tags=["rollout"])
ChallengerId = Annotated[str, Path(pattern=ID_PATTERN, description="A challenger id.")]


def _problem(status_code: int, slug: str, title: str, detail: str) -> dict[str, Any]:
    example = {"type": f"/problems/{slug}", "title": title, "status": status_code, "detail": detail}
    return {"description": title, "content": {"application/problem+json": {"example": example}}}


NOT_FOUND = _problem(404, "not-found", "Not Found", "Policy 8d3c... has no challenger 5a1e....")
ERRORS: dict[int | str, dict[str, Any]] = {
    404: NOT_FOUND,
    409: _problem(409, "conflict", "Conflict", "Challenger 5a1e... is not eligible under lower_vs_upper."),
    422: _problem(
        422, "validation-error", "Unprocessable Content", "min_probability: 0.5 is more than 1 / 3"
    ),
}


@router.post(
    "/policies/{policy_id}/challengers",
    status_code=status.HTTP_201_CREATED,
    response_model=ChallengerOut,
    summary="Add a challenger: a learner setting that learns off the log, never served",
    responses=ERRORS,
)
def create_challenger(
    policy_id: PolicyId, body: ChallengerCreate, session: SessionDep, caller: CallerDep, settings: SettingsDep
) -> ChallengerOut:
    challenger = service.create_challenger(session, policy_id, body, caller=caller)
    return service.get_challenger(
        session, policy_id, challenger.id, caller=caller, clip=settings.rollout_weight_clip
    )


@router.get(
    "/policies/{policy_id}/challengers",
    response_model=ChallengerList,
    summary="The challengers, each with its estimate, interval, effective sample size and the champion's",
    responses={404: NOT_FOUND},
)
def list_challengers(
    policy_id: PolicyId, session: SessionDep, caller: CallerDep, settings: SettingsDep
) -> ChallengerList:
    return service.list_challengers(session, policy_id, caller=caller, clip=settings.rollout_weight_clip)


@router.get(
    "/policies/{policy_id}/challengers/{challenger_id}",
    response_model=ChallengerOut,
    summary="One challenger and its scores",
    responses={404: NOT_FOUND},
)
def get_challenger(
    policy_id: PolicyId,
    challenger_id: ChallengerId,
    session: SessionDep,
    caller: CallerDep,
    settings: SettingsDep,
) -> ChallengerOut:
    return service.get_challenger(
        session, policy_id, challenger_id, caller=caller, clip=settings.rollout_weight_clip
    )


@router.get(
    "/policies/{policy_id}/challengers/{challenger_id}/theta",
    response_model=ChallengerTheta,
    summary="Export a challenger's theta and learner state",
    responses={404: NOT_FOUND},
)
def get_challenger_theta(
    policy_id: PolicyId,
    challenger_id: ChallengerId,
    session: SessionDep,
    caller: CallerDep,
    response: Response,
) -> ChallengerTheta:
    """Its version in `ETag`; send it back as `If-Match` to import a theta (PUT)."""
    out = service.challenger_theta(session, policy_id, challenger_id, caller=caller)
    response.headers["ETag"] = f'"{out.version}"'
    return out


@router.delete(
    "/policies/{policy_id}/challengers/{challenger_id}",
    status_code=status.HTTP_204_NO_CONTENT,
    summary="Remove a challenger",
    responses={404: NOT_FOUND},
)
def delete_challenger(
    policy_id: PolicyId, challenger_id: ChallengerId, session: SessionDep, caller: CallerDep
) -> Response:
    service.delete_challenger(session, policy_id, challenger_id, caller=caller)
    return Response(status_code=status.HTTP_204_NO_CONTENT)


@router.post(
    "/policies/{policy_id}/challengers/{challenger_id}/promote",
    response_model=RolloutEventOut,
    summary="Make a challenger the champion (if the rule allows it, or forced), as a new version",
    responses=ERRORS,
)
def promote_challenger(
    policy_id: PolicyId,
    challenger_id: ChallengerId,
    session: SessionDep,
    caller: CallerDep,
    settings: SettingsDep,
    body: PromoteIn | None = None,
) -> RolloutEventOut:
    event = service.promote_challenger(
        session,
        policy_id,
        challenger_id,
        body or PromoteIn(),
        caller=caller,
        clip=settings.rollout_weight_clip,
    )
    return service.event_out(event)


@router.post(
    "/policies/{policy_id}/rollback",
    response_model=RolloutEventOut,
    summary="Put back the champion the last promotion or rollback replaced, as a new version",
    responses={404: NOT_FOUND, 409: ERRORS[409]},
)
def rollback_policy(policy_id: PolicyId, session: SessionDep, caller: CallerDep) -> RolloutEventOut:
    return service.event_out(service.rollback_policy(session, policy_id, caller=caller))


@router.get(
    "/policies/{policy_id}/history",
    response_model=RolloutHistoryOut,
    summary="The audit log of promotions and rollbacks, newest first",
    responses={404: NOT_FOUND},
)
def rollout_history(policy_id: PolicyId, session: SessionDep, caller: CallerDep) -> RolloutHistoryOut:
    return service.history(session, policy_id, caller=caller)


@router.get(
    "/policies/{policy_id}/safe-rollout",
    response_model=SafeRolloutOut,
    summary="The promotion rule, confidence, reward range and rollback guard",
    responses={404: NOT_FOUND},
)
def get_rollout(policy_id: PolicyId, session: SessionDep, caller: CallerDep) -> SafeRolloutOut:
    return service.get_rollout(session, policy_id, caller=caller)


@router.patch(
    "/policies/{policy_id}/safe-rollout",
    response_model=SafeRolloutOut,
    summary="Change the promotion rule, confidence, reward range or rollback guard",
    responses=ERRORS,
)
def set_rollout(
    policy_id: PolicyId, body: RolloutSettings, session: SessionDep, caller: CallerDep
) -> SafeRolloutOut:
    return service.set_rollout(session, policy_id, body, caller=caller)
