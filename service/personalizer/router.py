"""The Personalizer API: a FastAPI sub-application mounted at /personalizer (its own error shape).

Routes are sync functions (FastAPI runs them in its thread pool): each is one or two short
transactions of service.py; but rank, the hot one, is async: its event is committed by the
application's writer in a group commit with the ranks in flight (service/personalizer/ranks.py).
Keys: `Ocp-Apim-Subscription-Key` must be one of our API keys when `PGS_AUTH=required` (each key
has its own loop); with authentication disabled the header is not checked and there is one loop.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Sequence
from typing import Annotated, Any

import orjson
from fastapi import Depends, FastAPI, Header, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from sqlalchemy import Engine
from sqlalchemy.exc import DBAPIError
from starlette.exceptions import HTTPException as StarletteHTTPException

from service.auth.keys import KeyLookup
from service.config import Settings
from service.errors import database_refusal
from service.personalizer.durations import format_duration, parse_duration
from service.personalizer.errors import BAD_REQUEST, INTERNAL, NOT_FOUND, PersonalizerError
from service.personalizer.models import ANONYMOUS_OWNER, PersonalizerLoop
from service.personalizer.schemas import (
    RankRequestBody,
    RankResponseBody,
    RewardRequestBody,
    ServiceConfiguration,
)
from service.personalizer.service import Personalizer, RankRequest
from service.policies.writer import Writer

log = logging.getLogger("service.personalizer")

KEY_HEADER = "Ocp-Apim-Subscription-Key"
ACCESS_DENIED = (
    "Access denied due to invalid subscription key or wrong API endpoint. "
    f"Send one of this service's API keys (`pgs keys create NAME`) in the {KEY_HEADER} header."
)
RANK_PATH = "/v1.0/rank"
MODEL_EXPORT_FREQUENCY = "PT5M"  # reported for Personalizer's clients; this service exports on request


async def owner_of(state: Any, key: str | None) -> str:
    """The loop's owner: the API key's id, or the one anonymous loop without authentication.

    Async, so that a route pays no thread hop for it: SQLite answers the key's primary-key read in
    microseconds (inline, as service/auth/middleware.py does); PostgreSQL's round trip is made in a
    thread."""
    if state.settings.auth != "required":
        return ANONYMOUS_OWNER
    key_id = None
    if key and state.keys.engine.dialect.name == "sqlite":
        key_id = state.keys.key_id_for(key.strip())
    elif key:
        key_id = await asyncio.to_thread(state.keys.key_id_for, key.strip())
    if key_id is None:
        raise PersonalizerError(401, "401", ACCESS_DENIED)
    return str(key_id)


async def _owner(request: Request, key: Annotated[str | None, Header(alias=KEY_HEADER)] = None) -> str:
    return await owner_of(request.app.state, key)


Owner = Annotated[str, Depends(_owner)]


async def _personalizer(request: Request) -> Personalizer:  # async: no thread hop
    personalizer: Personalizer = request.app.state.personalizer
    return personalizer


Loops = Annotated[Personalizer, Depends(_personalizer)]


def create_personalizer_app(settings: Settings, engine: Engine, writer: Writer | None = None) -> FastAPI:
    """`writer`: the application's, whose group commit logs the rank events (without one, each rank
    is a transaction of its own)."""
    app = FastAPI(title="Personalizer", openapi_url=None, docs_url=None, redoc_url=None)
    app.state.settings = settings
    app.state.keys = KeyLookup(engine)
    app.state.personalizer = Personalizer(engine, writer)
    _install_errors(app, settings)

    # Its common case is answered by service/personalizer/fast_rank.py, with the same function.
    @app.post(RANK_PATH, status_code=201, response_model=RankResponseBody, response_model_by_alias=True)
    async def rank(body: RankRequestBody, owner: Owner, loops: Loops) -> Response:
        return Response(await serve_rank(loops, owner, body), status_code=201, media_type="application/json")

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

    return app


async def serve_rank(loops: Personalizer, owner: str, body: RankRequestBody) -> bytes:
    """The rank's answer (JSON, RankResponseBody's shape), once its event is committed."""
    result = await loops.rank_batched(owner, _rank_request(body))
    # Written directly: validating our own answer again through the model cost a tenth of a rank.
    answer = {
        "ranking": result.ranking,
        "eventId": result.event_id,
        "rewardActionId": result.reward_action_id,
    }
    return orjson.dumps(answer)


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


def configuration_body(loop: PersonalizerLoop) -> dict[str, Any]:
    return {
        "rewardWaitTime": format_duration(loop.reward_wait_seconds),
        "defaultReward": loop.default_reward,
        "rewardAggregation": loop.reward_aggregation,
        "explorationPercentage": loop.exploration_percentage,
        "modelExportFrequency": MODEL_EXPORT_FREQUENCY,
        "logRetentionDays": loop.log_retention_days,
        "lastConfigurationEditDate": loop.configured_at.isoformat().replace("+00:00", "Z"),
        "learningMode": loop.learning_mode,
        "learningRate": loop.learning_rate,
        "bits": loop.bits,
        "interactions": loop.interactions,
        "objective": loop.objective,
        "baseline": loop.baseline_kind,
    }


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


def error_response(exc: PersonalizerError, headers: dict[str, str] | None = None) -> JSONResponse:
    return JSONResponse(exc.body(), status_code=exc.status, headers=headers or exc.headers)


def invalid_request(errors: Sequence[Any]) -> PersonalizerError:
    """FastAPI's validation errors (located under ``body``) as Personalizer's 400."""
    problems = "; ".join(
        f"{'.'.join(str(p) for p in err.get('loc', ())[1:]) or 'body'}: {err.get('msg', '')}"
        for err in errors
    )
    return PersonalizerError(400, BAD_REQUEST, f"The request is invalid: {problems}")


def database_error(exc: DBAPIError, settings: Settings) -> PersonalizerError:
    """A database error as Personalizer's: its refusal (503, 507) when it is one, else a 500."""
    refusal = database_refusal(exc, retry_after=settings.retry_after_seconds)
    if refusal is None:
        log.exception("database error", exc_info=exc)
        return PersonalizerError(500, INTERNAL, "The service failed; nothing was changed.")
    return PersonalizerError(refusal.status, INTERNAL, refusal.detail, headers=refusal.headers)


def unexpected_error(exc: Exception) -> PersonalizerError:
    log.exception("unexpected error", exc_info=exc)
    return PersonalizerError(500, INTERNAL, "The service failed unexpectedly.")


def _install_errors(app: FastAPI, settings: Settings) -> None:
    @app.exception_handler(PersonalizerError)
    async def _personalizer(_request: Request, exc: PersonalizerError) -> Response:
        return error_response(exc)

    @app.exception_handler(RequestValidationError)
    async def _validation(_request: Request, exc: RequestValidationError) -> Response:
        return error_response(invalid_request(exc.errors()))

    @app.exception_handler(StarletteHTTPException)
    async def _http(_request: Request, exc: StarletteHTTPException) -> Response:
        code = NOT_FOUND if exc.status_code == 404 else BAD_REQUEST
        return error_response(PersonalizerError(exc.status_code, code, str(exc.detail)))

    @app.exception_handler(DBAPIError)
    async def _database(_request: Request, exc: DBAPIError) -> Response:
        return error_response(database_error(exc, settings))

    @app.exception_handler(Exception)
    async def _unexpected(_request: Request, exc: Exception) -> Response:
        return error_response(unexpected_error(exc))
