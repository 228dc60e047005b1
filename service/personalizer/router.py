"""The Personalizer API: a FastAPI sub-application mounted at /personalizer (its own error shape).

Routes are sync functions (FastAPI runs them in its thread pool): each is one or two short
transactions of service.py. Keys: service/personalizer/deps.py. The v1.0 shape is here; the
2022-09-01-preview shape is service/personalizer/preview.py, on the same loops.
"""

from __future__ import annotations

import logging
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from sqlalchemy import Engine
from sqlalchemy.exc import DBAPIError
from starlette.exceptions import HTTPException as StarletteHTTPException

from service.auth.keys import KeyLookup
from service.config import Settings
from service.errors import database_refusal
from service.personalizer import admin_routes, evaluation_routes
from service.personalizer.deps import Loops, Owner
from service.personalizer.durations import parse_duration
from service.personalizer.errors import BAD_REQUEST, INTERNAL, NOT_FOUND, PersonalizerError
from service.personalizer.preview import router as preview_router
from service.personalizer.schemas import (
    RankedAction,
    RankRequestBody,
    RankResponseBody,
    RewardRequestBody,
    ServiceConfiguration,
    configuration_body,
)
from service.personalizer.service import Personalizer, RankRequest

log = logging.getLogger("service.personalizer")


def create_personalizer_app(settings: Settings, engine: Engine) -> FastAPI:
    app = FastAPI(title="Personalizer", openapi_url=None, docs_url=None, redoc_url=None)
    app.state.settings = settings
    app.state.keys = KeyLookup(engine)
    app.state.personalizer = Personalizer(engine)
    _install_errors(app, settings)

    @app.post("/v1.0/rank", status_code=201, response_model=RankResponseBody, response_model_by_alias=True)
    def rank(body: RankRequestBody, owner: Owner, loops: Loops) -> RankResponseBody:
        result = loops.rank(owner, _rank_request(body))
        return RankResponseBody(
            ranking=[RankedAction(**r) for r in result.ranking],
            event_id=result.event_id,
            reward_action_id=result.reward_action_id,
        )

    @app.post("/v1.0/events/{eventId}/reward", status_code=204)
    def reward(eventId: str, body: RewardRequestBody, owner: Owner, loops: Loops) -> Response:
        loops.reward(owner, eventId, body.value)
        return Response(status_code=204)

    @app.post("/v1.0/events/{eventId}/activate", status_code=204)
    def activate(eventId: str, owner: Owner, loops: Loops) -> Response:
        loops.activate(owner, eventId)
        return Response(status_code=204)

    @app.get("/v1.0/configurations/service")
    def get_configuration(owner: Owner, loops: Loops) -> dict[str, Any]:
        return configuration_body(loops.loop(owner))

    @app.put("/v1.0/configurations/service")
    def put_configuration(body: ServiceConfiguration, owner: Owner, loops: Loops) -> dict[str, Any]:
        return configuration_body(loops.configure(owner, _changes(body)))

    app.include_router(admin_routes.router)
    app.include_router(evaluation_routes.router)
    app.include_router(preview_router)  # /personalizer/{operation}?api-version=2022-09-01-preview
    return app


def _rank_request(body: RankRequestBody) -> RankRequest:
    def objects(features: Any) -> list[dict[str, Any]]:
        return [features] if isinstance(features, dict) else list(features or [])

    return RankRequest(
        context=objects(body.context_features),
        actions=[{"id": a.id, "features": objects(a.features)} for a in body.actions],
        excluded=list(body.excluded_actions or []),
        event_id=body.event_id,
        defer_activation=bool(body.defer_activation),
    )


def _changes(body: ServiceConfiguration) -> dict[str, Any]:
    changes: dict[str, Any] = {
        "reward_wait_seconds": parse_duration(body.reward_wait_time),
        "default_reward": body.default_reward,
        "reward_aggregation": body.reward_aggregation,
        "exploration_percentage": body.exploration_percentage,
        "log_retention_days": body.log_retention_days,
    }
    optional = {
        "learning_mode": body.learning_mode,
        "learning_rate": body.learning_rate,
        "bits": body.bits,
        "interactions": None if body.interactions is None else [list(p) for p in body.interactions],
        "objective": body.objective,
        "baseline_kind": body.baseline,
    }
    changes.update({k: v for k, v in optional.items() if v is not None})
    return changes


def _error(exc: PersonalizerError, headers: dict[str, str] | None = None) -> JSONResponse:
    return JSONResponse(exc.body(), status_code=exc.status, headers=headers)


def _install_errors(app: FastAPI, settings: Settings) -> None:
    @app.exception_handler(PersonalizerError)
    async def _personalizer(_request: Request, exc: PersonalizerError) -> Response:
        return _error(exc)

    @app.exception_handler(RequestValidationError)
    async def _validation(_request: Request, exc: RequestValidationError) -> Response:
        problems = "; ".join(
            f"{'.'.join(str(p) for p in err.get('loc', ())[1:]) or 'body'}: {err.get('msg', '')}"
            for err in exc.errors()
        )
        return _error(PersonalizerError(400, BAD_REQUEST, f"The request is invalid: {problems}"))

    @app.exception_handler(StarletteHTTPException)
    async def _http(_request: Request, exc: StarletteHTTPException) -> Response:
        code = NOT_FOUND if exc.status_code == 404 else BAD_REQUEST
        return _error(PersonalizerError(exc.status_code, code, str(exc.detail)))

    @app.exception_handler(DBAPIError)
    async def _database(_request: Request, exc: DBAPIError) -> Response:
        refusal = database_refusal(exc, retry_after=settings.retry_after_seconds)
        if refusal is None:
            log.exception("database error", exc_info=exc)
            return _error(PersonalizerError(500, INTERNAL, "The service failed; nothing was changed."))
        return _error(PersonalizerError(refusal.status, INTERNAL, refusal.detail), headers=refusal.headers)

    @app.exception_handler(Exception)
    async def _unexpected(_request: Request, exc: Exception) -> Response:
        log.exception("unexpected error", exc_info=exc)
        return _error(PersonalizerError(500, INTERNAL, "The service failed unexpectedly."))
