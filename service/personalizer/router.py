"""The Personalizer API: a FastAPI sub-application mounted at /personalizer (its own error shape).

Routes are sync functions (FastAPI runs them in its thread pool): each is one or two short
transactions of service.py; but rank, the hot one, is async: its event is committed by the
application's writer in a group commit with the ranks in flight (service/personalizer/ranks.py).
Keys: service/personalizer/deps.py. The v1.0 shape is registered here: its configuration, and
the routes both shapes serve with one copy of each function (routes/: events.py, policy.py,
admin.py; evaluations.py, whose create, list and get differ by shape), under /v1.0;
the 2022-09-01-preview shape is service/personalizer/preview.py, on the same loops; multi-slot
rank (service/personalizer/multislot/) is under /v1.1-preview.1 and in the preview shape. Its OpenAPI
document is its own, `/personalizer/openapi.json` (service/personalizer/openapi.py); service/app.py
adds its docs pages.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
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
from service.personalizer.deps import Loops, Owner
from service.personalizer.errors import BAD_REQUEST, INTERNAL, NOT_FOUND, PersonalizerError
from service.personalizer.multislot.routes import V1_1_PREVIEW_1, add_multi_slot_routes
from service.personalizer.openapi import describe_personalizer, operation_id
from service.personalizer.preview import API_VERSION as PREVIEW_VERSION
from service.personalizer.preview import router as preview_router
from service.personalizer.routes.admin import add_admin_routes, get_apprentice
from service.personalizer.routes.evaluations import add_evaluation_routes
from service.personalizer.routes.events import add_event_routes
from service.personalizer.routes.policy import add_policy_routes
from service.personalizer.routes.rollout import add_rollout_routes
from service.personalizer.schemas import (
    ServiceConfiguration,
    configuration_body,
    configuration_changes,
)
from service.personalizer.service import Personalizer
from service.writes.writer import Writer

log = logging.getLogger("service.personalizer")

V1 = "/v1.0"
RANK_PATH = f"{V1}/rank"


def create_personalizer_app(settings: Settings, engine: Engine, writer: Writer | None = None) -> FastAPI:
    """`writer`: the application's, whose group commit logs the rank events (without one, each rank
    is a transaction of its own)."""
    app = FastAPI(
        title="Personalizer",
        version=f"v1.0 and {PREVIEW_VERSION}",
        openapi_url="/openapi.json",  # the docs pages are service/app.py's, on local assets
        docs_url=None,
        redoc_url=None,
        generate_unique_id_function=operation_id,
    )
    app.state.settings = settings
    app.state.keys = KeyLookup(engine)
    app.state.personalizer = Personalizer(engine, writer)
    _install_errors(app, settings)

    # Rank's common case is answered by service/personalizer/fast_rank.py, with the same function.
    add_event_routes(app, V1)

    @app.get(f"{V1}/configurations/service")
    def get_configuration(owner: Owner, loops: Loops) -> dict[str, Any]:
        return configuration_body(loops.loop(owner))

    @app.put(f"{V1}/configurations/service")
    def put_configuration(body: ServiceConfiguration, owner: Owner, loops: Loops) -> dict[str, Any]:
        return configuration_body(
            loops.configure(owner, configuration_changes(body, body.exploration_percentage))
        )

    add_policy_routes(app, V1)
    add_admin_routes(app, V1)
    app.add_api_route(f"{V1}/apprentice", get_apprentice, methods=["GET"])
    add_evaluation_routes(app, V1)
    add_rollout_routes(app, V1)  # this service's own: history and rollback of the loop's champions
    add_multi_slot_routes(app, V1_1_PREVIEW_1)  # multi-slot's own version (also in the preview shape)
    app.include_router(preview_router)  # /personalizer/{operation}?api-version=2022-09-01-preview
    describe_personalizer(app, auth_required=settings.auth == "required")
    return app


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
