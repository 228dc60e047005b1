"""Routes of the loop's model and log: `GET/PUT/DELETE model`, `GET model/properties`, `GET
logs/properties`, `DELETE logs` (service/personalizer/model_file.py and logs.py say what each does),
and this service's own `GET apprentice`.

One copy of each function; `add_admin_routes` registers the model and log routes under a shape's
prefix (`/v1.0`, or none for the 2022-09-01-preview router), as both references give them the same
paths, methods, bodies and codes. The preview's `GET model?signed=true` asks for Azure's signed zip
of a VW model: there is none here (the model is this service's JSON export), so it is a 400, and
`signed=false` (what the SDK sends by default) is the export. `apprentice` is /v1.0's only.
"""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Any

from fastapi import APIRouter, FastAPI, Query, Request
from fastapi.responses import Response
from starlette.concurrency import run_in_threadpool

from service.db import as_utc
from service.personalizer import logs, model_file
from service.personalizer.deps import Loops, Owner
from service.personalizer.errors import bad_request


def get_model(owner: Owner, loops: Loops, signed: bool = False) -> Response:
    if signed:
        raise bad_request(
            "Signed model archives are not served: this service's model is its JSON export "
            "(GET model with signed=false), which PUT model takes back.",
            "signed",
        )
    return Response(
        model_file.export_bytes(loops, owner),
        media_type="application/json",
        headers={"Content-Disposition": 'attachment; filename="personalizer-model.json"'},
    )


async def put_model(request: Request, owner: Owner, loops: Loops) -> Response:
    raw = await request.body()  # any content type: the export is JSON, SDKs send octet-stream
    await run_in_threadpool(model_file.import_model, loops, owner, raw)
    return Response(status_code=204)


def delete_model(owner: Owner, loops: Loops) -> Response:
    model_file.reset_model(loops, owner)
    return Response(status_code=204)


def get_model_properties(owner: Owner, loops: Loops) -> dict[str, Any]:
    return model_file.model_properties(loops, owner)


def get_log_properties(owner: Owner, loops: Loops) -> dict[str, Any]:
    return logs.log_properties(loops, owner)


def delete_logs(owner: Owner, loops: Loops) -> Response:
    logs.delete_logs(loops, owner)
    return Response(status_code=204)


def get_apprentice(
    owner: Owner,
    loops: Loops,
    start_time: Annotated[datetime | None, Query(alias="startTime")] = None,
    end_time: Annotated[datetime | None, Query(alias="endTime")] = None,
) -> dict[str, Any]:
    since, until = as_utc(start_time), as_utc(end_time)
    if since is not None and until is not None and since > until:
        raise bad_request("startTime is after endTime.", "startTime")
    return logs.apprentice_agreement(loops, owner, since, until)


def add_admin_routes(target: FastAPI | APIRouter, prefix: str = "") -> None:
    """`{prefix}/model` (GET, PUT, DELETE), `{prefix}/model/properties`, `{prefix}/logs/properties`
    and `DELETE {prefix}/logs` on `target`."""
    target.add_api_route(f"{prefix}/model", get_model, methods=["GET"])
    target.add_api_route(f"{prefix}/model", put_model, methods=["PUT"], status_code=204)
    target.add_api_route(f"{prefix}/model", delete_model, methods=["DELETE"], status_code=204)
    target.add_api_route(f"{prefix}/model/properties", get_model_properties, methods=["GET"])
    target.add_api_route(f"{prefix}/logs/properties", get_log_properties, methods=["GET"])
    target.add_api_route(f"{prefix}/logs", delete_logs, methods=["DELETE"], status_code=204)
