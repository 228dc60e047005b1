"""HTTP routes of training jobs. Thin: parse, call the service, shape."""

from __future__ import annotations

import asyncio
import csv
import io
import json
from collections.abc import AsyncIterator
from typing import Annotated, Any

from fastapi import APIRouter, Header, Path, Query, Request, Response, status
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import StreamingResponse

from service.api.deps import PageDep, SessionDep, SettingsDep
from service.auth.caller import CallerDep, caller_of
from service.auth.keys import is_live
from service.errors import problem_body
from service.jobs import service
from service.jobs.schemas import (
    HistoryOut,
    HistoryPoint,
    JobCreate,
    JobOut,
    WindowedHistoryOut,
)
from service.jobs.service import TrainingJobView
from service.queue.models import ACTIVE, JobStatus
from service.schemas import ID_PATTERN, Page

router = APIRouter(prefix="/v1", tags=["jobs"])
JobId = Annotated[str, Path(pattern=ID_PATTERN, description="A job id.")]
PROBLEM: dict[str, Any] = {"content": {"application/problem+json": {}}}
# Epoch numbers are 32-bit integers in the database (job_history.epoch); a larger `since` would
# overflow the driver's parameter (SQLite's at 2**63: a 500) instead of matching nothing.
MAX_EPOCH = 2**31 - 1
EVENT_POLL_SECONDS = 0.5
EVENT_KEEPALIVE_SECONDS = 15.0
REVOKED_PROBLEM = problem_body(
    401, "The API key of this stream was revoked; the stream is closed.", slug="unauthorized"
)


def job_out(view: TrainingJobView) -> JobOut:
    job, training = view
    return JobOut(
        id=job.id,
        status=JobStatus(job.status),
        environment=training.environment,
        policy_id=training.policy_id,
        from_policy=training.from_policy_id,
        seed=training.seed,
        priority=job.priority,
        attempts=job.attempts,
        max_attempts=job.max_attempts,
        progress=service.progress(view),
        elapsed_seconds=service.elapsed_seconds(view),
        remaining_seconds=service.remaining_seconds(view),
        mean_return_10=training.mean_return_10,
        error=job.error,
        cancel_requested=job.cancel_requested,
        config=job.payload,
        created_at=job.created_at,
        started_at=job.started_at,
        finished_at=job.finished_at,
    )


@router.post(
    "/jobs",
    status_code=status.HTTP_202_ACCEPTED,
    response_model=JobOut,
    summary="Launch a training job",
    responses={
        404: {"description": "Unknown from_policy", **PROBLEM},
        422: {"description": "Invalid", **PROBLEM},
        429: {"description": "Too many of your jobs are queued or running; see Retry-After", **PROBLEM},
    },
)
def create_job(
    body: JobCreate, session: SessionDep, settings: SettingsDep, caller: CallerDep, response: Response
) -> JobOut:
    """Queues the job with a new policy of its own; while it runs, that policy serves decisions with
    the latest checkpointed theta and refuses rewards (409)."""
    service.check_active_limit(session, caller, settings.max_active_jobs_per_key)
    view = service.create_job(session, body, settings, caller=caller)
    response.headers["Location"] = f"/v1/jobs/{view.job.id}"
    return job_out(view)


@router.get("/jobs", response_model=Page[JobOut], summary="List jobs, newest first")
def list_jobs(
    session: SessionDep, page: PageDep, caller: CallerDep, status: JobStatus | None = None
) -> Page[JobOut]:
    items, total = service.list_jobs(
        session, caller=caller, status=status, limit=page.limit, offset=page.offset
    )
    return Page(items=[job_out(j) for j in items], total=total, limit=page.limit, offset=page.offset)


@router.get("/jobs/{job_id}", response_model=JobOut, summary="Read a job", responses={404: PROBLEM})
def get_job(job_id: JobId, session: SessionDep, caller: CallerDep) -> JobOut:
    return job_out(service.get_job(session, job_id, caller=caller))


@router.post(
    "/jobs/{job_id}/cancel",
    response_model=JobOut,
    summary="Cancel a job",
    responses={404: PROBLEM, 409: {"description": "The job already ended", **PROBLEM}},
)
def cancel_job(job_id: JobId, session: SessionDep, caller: CallerDep) -> JobOut:
    """A queued job is cancelled at once; a running one stops within about a second, keeping its history."""
    return job_out(service.cancel_job(session, job_id, caller=caller))


@router.get(
    "/jobs/{job_id}/history",
    response_model=HistoryOut | WindowedHistoryOut,
    summary="Per-epoch history, or the mean return per window of epochs",
    responses={
        200: {"content": {"text/csv": {}}, "description": "JSON, or CSV with Accept: text/csv"},
        404: PROBLEM,
    },
)
def job_history(
    job_id: JobId,
    session: SessionDep,
    caller: CallerDep,
    window: Annotated[
        int | None, Query(ge=1, le=1_000_000, description="e.g. 10: the article's plot")
    ] = None,
    since: Annotated[
        int, Query(ge=0, le=MAX_EPOCH, description="Only epochs after this one (no window)")
    ] = 0,
    accept: Annotated[str | None, Header()] = None,
) -> Any:
    """One point per epoch (epoch, return, steps, reached); available while the job runs."""
    (job, _), points = service.history(session, job_id, caller=caller, since=0 if window else since)
    as_csv = accept is not None and "text/csv" in accept
    if window:
        out_w = WindowedHistoryOut(
            job_id=job.id, status=JobStatus(job.status), window=window, points=service.windows(points, window)
        )
        if as_csv:
            return _csv(
                ["epoch", "mean_return", "count"], [[p.epoch, p.mean_return, p.count] for p in out_w.points]
            )
        return out_w
    if as_csv:
        return _csv(
            ["epoch", "return", "steps", "reached"],
            [[p.epoch, repr(p.return_), p.steps, p.reached] for p in points],
        )
    return HistoryOut(
        job_id=job.id,
        status=JobStatus(job.status),
        count=len(points),
        points=[
            HistoryPoint(epoch=p.epoch, return_=p.return_, steps=p.steps, reached=p.reached) for p in points
        ],
    )


def _csv(header: list[str], rows: list[list[Any]]) -> Response:
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(header)
    writer.writerows(rows)
    return Response(buffer.getvalue(), media_type="text/csv")


@router.get(
    "/jobs/{job_id}/events",
    summary="Server-sent events of a job's progress",
    response_class=StreamingResponse,
    responses={200: {"content": {"text/event-stream": {}}}, 404: PROBLEM},
)
def job_events(job_id: JobId, request: Request) -> StreamingResponse:
    """`event: progress` whenever the job changes; `event: end` when it ends, then the stream closes.

    A stream can outlive its key: if the key is revoked, the stream sends `event: unauthorized`
    (a 401 problem) and closes, within one poll, as a new request with that key would get 401.
    """
    factory = request.app.state.sessionmaker
    caller = caller_of(request)

    def read() -> JobOut | None:
        # A short transaction per poll: on SQLite every transaction holds the write lock.
        with factory() as s, s.begin():
            if caller.key_id is not None and not is_live(s, caller.key_id):
                return None
            return job_out(service.get_job(s, job_id, caller=caller))

    read()  # 404 before the stream starts

    async def stream() -> AsyncIterator[str]:
        last: tuple[Any, ...] | None = None
        quiet = 0.0
        while not await request.is_disconnected():
            job = await run_in_threadpool(read)
            if job is None:
                yield f"event: unauthorized\ndata: {json.dumps(REVOKED_PROBLEM)}\n\n"
                return
            key = (job.status, job.progress.epoch, job.attempts, job.cancel_requested, job.error)
            if job.status.value not in ACTIVE:
                yield _event("end", job)
                return
            if key != last:
                last, quiet = key, 0.0
                yield _event("progress", job)
            elif quiet >= EVENT_KEEPALIVE_SECONDS:
                quiet = 0.0
                yield ": keep-alive\n\n"
            await asyncio.sleep(EVENT_POLL_SECONDS)
            quiet += EVENT_POLL_SECONDS

    return StreamingResponse(stream(), media_type="text/event-stream", headers={"Cache-Control": "no-cache"})


def _event(name: str, job: JobOut) -> str:
    return f"event: {name}\nid: {job.progress.epoch}\ndata: {json.dumps(job.model_dump(mode='json'))}\n\n"
