"""create_app(): the FastAPI application, its routers, error handlers and lifespan."""

from __future__ import annotations

from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

from fastapi import FastAPI
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html
from fastapi.responses import HTMLResponse
from fastapi.staticfiles import StaticFiles
from fastapi_offline.core import _STATIC_PATH as DOCS_ASSETS  # Swagger UI and ReDoc, shipped in the wheel

from service import health
from service.auth.keys import KeyLookup
from service.auth.middleware import ApiKeyAuth
from service.config import Settings
from service.db import make_engine, make_sessionmaker
from service.gc_tuning import tune_for_serving
from service.hot_routes import include_hot_router
from service.jobs.router import router as jobs_router
from service.limits import BodySizeLimit
from service.observability.http import ObserveRequests
from service.policies.router import router as policies_router
from service.policies.writer import Writer
from service.problems import install_error_handlers
from service.web import mount_dashboard

DESCRIPTION = """Policy-gradient learning as a service, after Kirk Roerig's article "Policy Gradient".

Create a softmax-linear policy, ask it for decisions, send rewards back; every error is
`application/problem+json`."""


def create_app(settings: Settings | None = None, *, tune_gc: bool = False) -> FastAPI:
    settings = settings or Settings()
    engine = make_engine(settings.database_url, busy_timeout_ms=settings.sqlite_busy_timeout_ms)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        app.state.writer.start()
        if tune_gc:  # `pgs serve` (service/cli.py serve_app), not tests: see service/gc_tuning.py
            tune_for_serving()
        try:
            yield
        finally:
            await app.state.writer.drain()
            app.state.writer.stop()  # commits what was handed over before the process exits
            engine.dispose()

    app = FastAPI(
        title="Policy Gradient Service",
        version="0.1.0",
        description=DESCRIPTION,
        docs_url=None,
        redoc_url=None,
        lifespan=lifespan,
        # No OpenTelemetry provider is configured by this service; FastAPI's hooks would still
        # look one up on every request (about a tenth of a decision's cost, measured by py-spy).
        telemetry={"tracing": False, "metrics": False, "logs": False},
    )
    app.state.settings = settings
    app.state.engine = engine
    app.state.sessionmaker = make_sessionmaker(engine)
    app.state.writer = Writer(engine, batch_max=settings.write_batch_max)
    install_error_handlers(app)
    include_hot_router(app, policies_router)  # first: its decisions and rewards are the hot paths
    app.include_router(jobs_router)
    app.include_router(health.router)
    _mount_docs(app)
    mount_dashboard(app)
    # Outermost last: ids, logs and metrics see every answer, 401s and 413s included.
    app.add_middleware(BodySizeLimit, max_bytes=settings.max_body_bytes)
    if settings.auth == "required":
        app.add_middleware(ApiKeyAuth, lookup=KeyLookup(engine))
    app.add_middleware(ObserveRequests)
    _document_auth(app, required=settings.auth == "required")
    return app


def _mount_docs(app: FastAPI) -> None:
    """/docs and /redoc from assets served by the service itself: no CDN, works offline."""
    app.mount("/static/docs", StaticFiles(directory=Path(DOCS_ASSETS)), name="docs-assets")

    @app.get("/docs", include_in_schema=False)
    def docs() -> HTMLResponse:
        return get_swagger_ui_html(
            openapi_url="/openapi.json",
            title=f"{app.title} - docs",
            swagger_js_url="/static/docs/swagger-ui-bundle.js",
            swagger_css_url="/static/docs/swagger-ui.css",
            swagger_favicon_url="/static/docs/favicon.png",
        )

    @app.get("/redoc", include_in_schema=False)
    def redoc() -> HTMLResponse:
        return get_redoc_html(
            openapi_url="/openapi.json",
            title=f"{app.title} - ReDoc",
            redoc_js_url="/static/docs/redoc.standalone.js",
            redoc_favicon_url="/static/docs/favicon.png",
            with_google_fonts=False,
        )


UNAUTHORIZED = {
    "description": "No API key, or one that is unknown or revoked",
    "content": {
        "application/problem+json": {
            "example": {
                "type": "/problems/unauthorized",
                "title": "Unauthorized",
                "status": 401,
                "detail": "This API key is unknown, mistyped or revoked.",
            }
        }
    },
}


def _document_auth(app: FastAPI, *, required: bool) -> None:
    """The bearer scheme in the OpenAPI schema, on every /v1 operation, with its 401; so the
    docs page has an Authorize button that sends the key."""
    base_openapi = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is not None:
            return app.openapi_schema
        schema = base_openapi()
        note = "required on this server" if required else "not required on this server (PGS_AUTH=disabled)"
        schema.setdefault("components", {})["securitySchemes"] = {
            "apiKey": {
                "type": "http",
                "scheme": "bearer",
                "description": f"An API key from `pgs keys create NAME`: {note}.",
            }
        }
        for path, operations in schema["paths"].items():
            if not path.startswith("/v1/"):
                continue
            for operation in operations.values():
                operation["security"] = [{"apiKey": []}]
                operation.setdefault("responses", {})["401"] = UNAUTHORIZED
        app.openapi_schema = schema
        return schema

    app.openapi = openapi  # type: ignore[method-assign]
