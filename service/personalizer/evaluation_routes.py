"""Routes of the loop's offline evaluations (`POST/GET evaluations`, `GET/DELETE evaluations/{id}`),
computed by the worker processes (service/personalizer/evaluations.py)."""

from __future__ import annotations

from datetime import datetime
from typing import Any

from fastapi import APIRouter
from fastapi.responses import JSONResponse, Response
from pydantic import BaseModel, ConfigDict, Field

from service.personalizer import evaluations
from service.personalizer.deps import Loops, Owner

router = APIRouter()


class PolicyContract(BaseModel):
    model_config = ConfigDict(extra="ignore")

    name: str = Field(min_length=1, max_length=256)
    arguments: str = Field(max_length=4096)


class EvaluationContract(BaseModel):
    """Personalizer v1.0's body of `POST evaluations`."""

    model_config = ConfigDict(populate_by_name=True, extra="ignore")

    name: str
    start_time: datetime = Field(alias="startTime")
    end_time: datetime = Field(alias="endTime")
    policies: list[PolicyContract]
    enable_offline_experimentation: bool = Field(False, alias="enableOfflineExperimentation")


@router.post("/v1.0/evaluations", status_code=201)
def create_evaluation(body: EvaluationContract, owner: Owner, loops: Loops) -> JSONResponse:
    evaluation = evaluations.create_evaluation(
        loops,
        owner,
        name=body.name,
        start=body.start_time,
        end=body.end_time,
        policies=[{"name": p.name, "arguments": p.arguments} for p in body.policies],
        experiment=body.enable_offline_experimentation,
    )
    return JSONResponse(
        evaluations.evaluation_body(evaluation),
        status_code=201,
        headers={"Location": f"/personalizer/v1.0/evaluations/{evaluation.id}"},
    )


@router.get("/v1.0/evaluations")
def list_evaluations(owner: Owner, loops: Loops) -> list[dict[str, Any]]:
    return [evaluations.evaluation_body(e) for e in evaluations.list_evaluations(loops, owner)]


@router.get("/v1.0/evaluations/{evaluationId}")
def get_evaluation(evaluationId: str, owner: Owner, loops: Loops) -> dict[str, Any]:
    return evaluations.evaluation_body(evaluations.get_evaluation(loops, owner, evaluationId))


@router.delete("/v1.0/evaluations/{evaluationId}", status_code=204)
def delete_evaluation(evaluationId: str, owner: Owner, loops: Loops) -> Response:
    evaluations.delete_evaluation(loops, owner, evaluationId)
    return Response(status_code=204)
