"""HTTP routes of offline evaluations. Thin: parse, call the service, shape."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Path, Response, status

from service.api.deps import PageDep, PolicyId, SessionDep, SettingsDep
from service.auth.caller import CallerDep
from service.evaluation import service
from service.evaluation.models import Evaluation
from service.evaluation.schemas import (
    CandidateOut,
    EvaluationCreate,
    EvaluationOut,
    EvaluationProgress,
    EvaluationWindow,
)
from service.queue.models import Job, JobStatus
from service.schemas import ID_PATTERN, Page

router = APIRouter(prefix="/v1", tags=["evaluations"])
EvaluationId = Annotated[str, Path(pattern=ID_PATTERN, description="An evaluation id.")]
PROBLEM: dict[str, Any] = {"content": {"application/problem+json": {}}}


def evaluation_out(evaluation: Evaluation, job: Job) -> EvaluationOut:
    request, result = evaluation.request, job.result or {}
    results = result.get("candidates") or [{} for _ in request["candidates"]]
    candidates = [
        CandidateOut(
            kind=asked["kind"],
            mode=asked["mode"],
            policy_id=asked.get("policy_id"),
            policy_version=asked.get("policy_version"),
            min_probability=asked["min_probability"],
            estimates=got.get("estimates"),
            effective_sample_size=got.get("effective_sample_size"),
            max_weight=got.get("max_weight"),
            unsupported_share=got.get("unsupported_share"),
            warnings=got.get("warnings", []),
        )
        for asked, got in zip(request["candidates"], results, strict=True)
    ]
    return EvaluationOut(
        id=evaluation.id,
        policy_id=evaluation.policy_id,
        status=JobStatus(job.status),
        progress=EvaluationProgress(done=evaluation.progress_done, total=evaluation.progress_total),
        window=EvaluationWindow.model_validate(request["window"]),
        seed=request["seed"],
        attempts=job.attempts,
        max_attempts=job.max_attempts,
        error=job.error,
        cancel_requested=job.cancel_requested,
        observed_mean=result.get("observed_mean"),
        decisions=result.get("decisions"),
        candidates=candidates,
        method=result.get("method"),
        created_at=evaluation.created_at,
        started_at=job.started_at,
        finished_at=job.finished_at,
    )


@router.post(
    "/policies/{policy_id}/evaluations",
    status_code=status.HTTP_202_ACCEPTED,
    response_model=EvaluationOut,
    summary="Evaluate candidate policies on this policy's logged decisions",
    responses={
        404: {"description": "Unknown policy, or unknown candidate policy", **PROBLEM},
        422: {"description": "Invalid window or candidate", **PROBLEM},
        429: {"description": "Too many of your jobs are queued or running; see Retry-After", **PROBLEM},
    },
)
def create_evaluation(
    policy_id: PolicyId,
    body: EvaluationCreate,
    session: SessionDep,
    settings: SettingsDep,
    caller: CallerDep,
    response: Response,
) -> EvaluationOut:
    """Queues an evaluation job: IPS, SNIPS and doubly robust estimates, with 95% intervals, of each
    candidate's mean reward on the rewarded decisions of the window. Poll GET /v1/evaluations/{id}."""
    evaluation, job = service.create_evaluation(
        session, policy_id, body, caller=caller, active_limit=settings.max_active_jobs_per_key
    )
    response.headers["Location"] = f"/v1/evaluations/{evaluation.id}"
    return evaluation_out(evaluation, job)


@router.get(
    "/policies/{policy_id}/evaluations",
    response_model=Page[EvaluationOut],
    summary="List a policy's evaluations, newest first",
    responses={404: PROBLEM},
)
def list_evaluations(
    policy_id: PolicyId, session: SessionDep, page: PageDep, caller: CallerDep
) -> Page[EvaluationOut]:
    rows, total = service.list_evaluations(
        session, policy_id, caller=caller, limit=page.limit, offset=page.offset
    )
    return Page(
        items=[evaluation_out(e, j) for e, j in rows], total=total, limit=page.limit, offset=page.offset
    )


@router.get(
    "/evaluations/{evaluation_id}",
    response_model=EvaluationOut,
    summary="Read an evaluation: status, progress, and the estimates once it succeeded",
    responses={404: PROBLEM},
)
def get_evaluation(evaluation_id: EvaluationId, session: SessionDep, caller: CallerDep) -> EvaluationOut:
    return evaluation_out(*service.get_evaluation(session, evaluation_id, caller=caller))


@router.post(
    "/evaluations/{evaluation_id}/cancel",
    response_model=EvaluationOut,
    summary="Cancel an evaluation",
    responses={404: PROBLEM, 409: {"description": "The evaluation already ended", **PROBLEM}},
)
def cancel_evaluation(evaluation_id: EvaluationId, session: SessionDep, caller: CallerDep) -> EvaluationOut:
    """A queued evaluation is cancelled at once; a running one stops within about a second."""
    return evaluation_out(*service.cancel_evaluation(session, evaluation_id, caller=caller))
