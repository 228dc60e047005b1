"""Routes of the loop's model and log: `model`, `model/properties`, `logs`, `logs/properties`, and
this service's `apprentice` (service/personalizer/model_file.py and logs.py say what each does)."""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Annotated, Any

from fastapi import APIRouter, Query, Request
from fastapi.responses import Response
from starlette.concurrency import run_in_threadpool

from service.personalizer import logs, model_file
from service.personalizer.deps import Loops, Owner
from service.personalizer.errors import bad_request

router = APIRouter()


@router.get("/v1.0/model")
def get_model(owner: Owner, loops: Loops) -> Response:
    return Response(
        model_file.export_bytes(loops, owner),
        media_type="application/json",
        headers={"Content-Disposition": 'attachment; filename="personalizer-model.json"'},
    )


@router.put("/v1.0/model", status_code=204)
async def put_model(request: Request, owner: Owner, loops: Loops) -> Response:
    raw = await request.body()  # any content type: the export is JSON, SDKs send octet-stream
    await run_in_threadpool(model_file.import_model, loops, owner, raw)
    return Response(status_code=204)


@router.delete("/v1.0/model", status_code=204)
def delete_model(owner: Owner, loops: Loops) -> Response:
    model_file.reset_model(loops, owner)
    return Response(status_code=204)


@router.get("/v1.0/model/properties")
def get_model_properties(owner: Owner, loops: Loops) -> dict[str, Any]:
    return model_file.model_properties(loops, owner)


@router.get("/v1.0/logs/properties")
def get_log_properties(owner: Owner, loops: Loops) -> dict[str, Any]:
    return logs.log_properties(loops, owner)


@router.delete("/v1.0/logs", status_code=204)
def delete_logs(owner: Owner, loops: Loops) -> Response:
    logs.delete_logs(loops, owner)
    return Response(status_code=204)


@router.get("/v1.0/apprentice")
def get_apprentice(
    owner: Owner,
    loops: Loops,
    start_time: Annotated[datetime | None, Query(alias="startTime")] = None,
    end_time: Annotated[datetime | None, Query(alias="endTime")] = None,
) -> dict[str, Any]:
    since, until = _utc(start_time), _utc(end_time)
    if since is not None and until is not None and since > until:
        raise bad_request("startTime is after endTime.", "startTime")
    return logs.apprentice_agreement(loops, owner, since, until)


def _utc(value: datetime | None) -> datetime | None:
    if value is None:
        return None
    return value.replace(tzinfo=UTC) if value.tzinfo is None else value.astimezone(UTC)
