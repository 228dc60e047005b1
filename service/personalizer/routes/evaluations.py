"""Routes of the loop's offline evaluations, computed by the worker processes
(service/personalizer/evaluations.py), in both API shapes.

* /v1.0 (`add_evaluation_routes`): `POST evaluations` (201, the evaluation, `Location`),
  `GET evaluations` (an array), `GET evaluations/{evaluationId}`, `DELETE evaluations/{evaluationId}`.
* 2022-09-01-preview (`add_preview_evaluation_routes`): the client names the evaluation,
  `PUT evaluations/{evaluationId}` (200; 409 `EvaluationAlreadyExists` when the loop has one of that
  id), with `enablePolicyOptimization` for v1.0's `enableOfflineExperimentation`; `GET evaluations`
  is paged (`{value, nextLink}`, `top`, `skip`, `maxpagesize`, `filter`); `GET
  evaluations/{evaluationId}` takes the series' `startTime` and `endTime` (required),
  `intervalInMinutes` and `window`, and answers the reference's `Evaluation` with its `content`
  (service/personalizer/evaluation_series.py). `DELETE` is the same function in both shapes.
* Both: `POST configurations/applyFromEvaluation` `{evaluationId, policyName}` (204), a candidate's
  learning settings applied to the loop (service/personalizer/apply_evaluation.py).
"""

from __future__ import annotations

import re
from datetime import datetime
from typing import Annotated, Any

from fastapi import APIRouter, FastAPI, Path, Query, Request
from fastapi.responses import JSONResponse, Response
from pydantic import BaseModel, ConfigDict, Field

from service.personalizer import evaluation_series, evaluations
from service.personalizer.apply_evaluation import apply_from_evaluation
from service.personalizer.deps import Loops, Owner
from service.personalizer.errors import bad_request
from service.personalizer.evaluation_models import PersonalizerEvaluation
from service.personalizer.service import Personalizer

EvaluationId = Annotated[str, Path(min_length=1, max_length=256)]
MAX_PAGE = 100
"""The preview's `maxpagesize` default: evaluations per page of `GET evaluations`."""
_FILTER = re.compile(r"^\s*(?:metadata\s*=\s*)?evaluationType\s+eq\s+'(Manual|Auto)'\s*$", re.IGNORECASE)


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


class PreviewEvaluationContract(BaseModel):
    """The 2022-09-01-preview's body of `PUT evaluations/{evaluationId}`: `policies` is optional."""

    model_config = ConfigDict(populate_by_name=True, extra="ignore")

    name: str
    start_time: datetime = Field(alias="startTime")
    end_time: datetime = Field(alias="endTime")
    policies: list[PolicyContract] = Field(default_factory=list)
    enable_policy_optimization: bool = Field(False, alias="enablePolicyOptimization")


class PolicyReferenceContract(BaseModel):
    """The body of `POST configurations/applyFromEvaluation`: a candidate of an evaluation."""

    model_config = ConfigDict(populate_by_name=True, extra="ignore")

    evaluation_id: str = Field(alias="evaluationId", min_length=1, max_length=256)
    policy_name: str = Field(alias="policyName", min_length=1, max_length=256)


def _create(
    body: EvaluationContract | PreviewEvaluationContract,
    owner: str,
    loops: Personalizer,
    *,
    experiment: bool,
    evaluation_id: str | None = None,
) -> PersonalizerEvaluation:
    """Both shapes' creation: they differ in the experiment flag's name and who names the evaluation."""
    return evaluations.create_evaluation(
        loops,
        owner,
        name=body.name,
        start=body.start_time,
        end=body.end_time,
        policies=[{"name": p.name, "arguments": p.arguments} for p in body.policies],
        experiment=experiment,
        evaluation_id=evaluation_id,
    )


# --- v1.0 ------------------------------------------------------------------------------------


def create_evaluation(body: EvaluationContract, owner: Owner, loops: Loops) -> JSONResponse:
    evaluation = _create(body, owner, loops, experiment=body.enable_offline_experimentation)
    return JSONResponse(
        evaluations.evaluation_body(evaluation),
        status_code=201,
        headers={"Location": f"/personalizer/v1.0/evaluations/{evaluation.evaluation_id}"},
    )


def list_evaluations(owner: Owner, loops: Loops) -> list[dict[str, Any]]:
    return [evaluations.evaluation_body(e) for e in evaluations.list_evaluations(loops, owner)]


def get_evaluation(evaluationId: EvaluationId, owner: Owner, loops: Loops) -> dict[str, Any]:
    return evaluations.evaluation_body(evaluations.get_evaluation(loops, owner, evaluationId))


def delete_evaluation(evaluationId: EvaluationId, owner: Owner, loops: Loops) -> Response:
    evaluations.delete_evaluation(loops, owner, evaluationId)
    return Response(status_code=204)


def apply_evaluation(body: PolicyReferenceContract, owner: Owner, loops: Loops) -> Response:
    apply_from_evaluation(loops, owner, body.evaluation_id, body.policy_name)
    return Response(status_code=204)


def _add_apply_route(target: FastAPI | APIRouter, prefix: str) -> None:
    path = f"{prefix}/configurations/applyFromEvaluation"
    target.add_api_route(path, apply_evaluation, methods=["POST"], status_code=204)


def add_evaluation_routes(target: FastAPI | APIRouter, prefix: str) -> None:
    """The v1.0 evaluation routes under `prefix` (`/v1.0`), and applyFromEvaluation."""
    _add_apply_route(target, prefix)
    target.add_api_route(f"{prefix}/evaluations", create_evaluation, methods=["POST"], status_code=201)
    target.add_api_route(f"{prefix}/evaluations", list_evaluations, methods=["GET"])
    target.add_api_route(f"{prefix}/evaluations/{{evaluationId}}", get_evaluation, methods=["GET"])
    target.add_api_route(
        f"{prefix}/evaluations/{{evaluationId}}", delete_evaluation, methods=["DELETE"], status_code=204
    )


# --- 2022-09-01-preview ----------------------------------------------------------------------


def put_evaluation(
    evaluationId: EvaluationId, body: PreviewEvaluationContract, request: Request, owner: Owner, loops: Loops
) -> JSONResponse:
    evaluation = _create(
        body, owner, loops, experiment=body.enable_policy_optimization, evaluation_id=evaluationId
    )
    return JSONResponse(
        evaluation_series.details_body(evaluation),
        status_code=200,
        headers={"Location": str(request.url)},
    )


def list_preview_evaluations(
    request: Request,
    owner: Owner,
    loops: Loops,
    filter_expression: Annotated[str | None, Query(alias="filter")] = None,
    top: Annotated[int | None, Query(ge=0)] = None,
    skip: Annotated[int, Query(ge=0)] = 0,
    max_page: Annotated[int, Query(alias="maxpagesize", ge=1)] = MAX_PAGE,
) -> dict[str, Any]:
    """Newest first; `nextLink` (this URL with the next `skip` and the remaining `top`) while more remain."""
    found = evaluations.list_evaluations(loops, owner)
    if filter_expression is not None:
        matched = _FILTER.match(filter_expression)
        if matched is None:
            raise bad_request(
                "filter must be evaluationType eq 'Manual' or evaluationType eq 'Auto'.", "filter"
            )
        if matched.group(1).lower() != "manual":  # every evaluation here is created by a call
            found = []
    wanted = found[skip:] if top is None else found[skip : skip + top]
    page = wanted[:max_page]
    body: dict[str, Any] = {"value": [evaluation_series.details_body(e) for e in page]}
    if len(wanted) > len(page):
        following: dict[str, Any] = {"skip": skip + len(page)}
        if top is not None:
            following["top"] = top - len(page)
        body["nextLink"] = str(request.url.include_query_params(**following))
    return body


def get_preview_evaluation(
    evaluationId: EvaluationId,
    owner: Owner,
    loops: Loops,
    start_time: Annotated[datetime, Query(alias="startTime")],
    end_time: Annotated[datetime, Query(alias="endTime")],
    interval: Annotated[int | None, Query(alias="intervalInMinutes")] = None,
    window: str | None = None,
) -> dict[str, Any]:
    start, end, window = evaluation_series.check_series_query(start_time, end_time, interval, window)
    evaluation = evaluations.get_evaluation(loops, owner, evaluationId)
    return evaluation_series.evaluation_content_body(evaluation, start, end, window)


def add_preview_evaluation_routes(target: FastAPI | APIRouter) -> None:
    """The 2022-09-01-preview evaluation routes on its router, and applyFromEvaluation."""
    _add_apply_route(target, "")
    target.add_api_route("/evaluations/{evaluationId}", put_evaluation, methods=["PUT"], status_code=200)
    target.add_api_route("/evaluations", list_preview_evaluations, methods=["GET"])
    target.add_api_route("/evaluations/{evaluationId}", get_preview_evaluation, methods=["GET"])
    target.add_api_route(
        "/evaluations/{evaluationId}", delete_evaluation, methods=["DELETE"], status_code=204
    )
