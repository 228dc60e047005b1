"""create_app(): the FastAPI application, its routers, error handlers and lifespan."""

from __future__ import annotations

from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI

from service import health
from service.api.auth import ApiKeyAuth
from service.api.docs_pages import add_docs_pages, mount_docs_assets
from service.api.fast_routes import add_fast_routes
from service.api.idempotency import Idempotency
from service.api.limits import BodySizeLimit
from service.api.observe import ObserveRequests
from service.api.openapi import describe, operation_id
from service.api.problems import install_error_handlers
from service.auth.keys import KeyLookup
from service.backup import kept_open
from service.config import Settings
from service.db import make_engine, make_sessionmaker
from service.evaluation.router import router as evaluations_router
from service.gc_tuning import tune_for_serving
from service.jobs.router import router as jobs_router
from service.personalizer.fast_rank import FastRank
from service.personalizer.router import create_personalizer_app
from service.policies.episode_router import router as episodes_router
from service.policies.router import FAST_ROUTES
from service.policies.router import router as policies_router
from service.rollout.history_router import router as rollout_history_router
from service.rollout.router import router as rollout_router
from service.web import mount_dashboard
from service.writes.writer import Writer

PERSONALIZER_MOUNT = "/personalizer"

DESCRIPTION = f"""Policy-gradient learning as a service, after Kirk Roerig's article "Policy Gradient".

Create a softmax-linear policy, ask it for decisions, send rewards back; every error is
`application/problem+json`.

Azure Personalizer's API (rank, reward, activate, configurations; v1.0 and 2022-09-01-preview),
served under `{PERSONALIZER_MOUNT}` with its own key header and error body, has its own page:
[{PERSONALIZER_MOUNT}/docs]({PERSONALIZER_MOUNT}/docs)."""


def create_app(settings: Settings | None = None, *, tune_gc: bool = False) -> FastAPI:
    settings = settings or Settings()
    engine = make_engine(
        settings.database_url,
        busy_timeout_ms=settings.sqlite_busy_timeout_ms,
        timeout_seconds=settings.database_timeout_seconds,
    )

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        app.state.writer.start()
        if tune_gc:  # `pgs serve` (service/cli.py serve_app), not tests: see service/gc_tuning.py
            tune_for_serving()
        try:
            with kept_open(settings.database_url):  # `pgs restore` sees the database in use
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
        generate_unique_id_function=operation_id,
        # No OpenTelemetry provider is configured by this service; FastAPI's hooks would still
        # look one up on every request (about a tenth of a decision's cost, measured by py-spy).
        telemetry={"tracing": False, "metrics": False, "logs": False},
    )
    app.state.settings = settings
    app.state.engine = engine
    app.state.sessionmaker = make_sessionmaker(engine)
    app.state.writer = Writer(
        engine,
        batch_max=settings.write_batch_max,
        max_pending=settings.max_pending_writes,
        retry_after=settings.retry_after_seconds,
        max_batch=settings.max_batch,
    )
    install_error_handlers(app)
    app.include_router(policies_router)
    app.include_router(episodes_router)
    app.include_router(rollout_router)
    app.include_router(rollout_history_router)
    app.include_router(jobs_router)
    app.include_router(evaluations_router)
    app.include_router(health.router)
    # Its own error shape; its ranks are logged by the same writer (one SQLite writer per process).
    personalizer = create_personalizer_app(settings, engine, app.state.writer)
    app.mount(PERSONALIZER_MOUNT, personalizer)
    add_fast_routes(app, policies_router, FAST_ROUTES)  # inside the middleware below, which sees all
    app.add_middleware(FastRank, personalizer=personalizer, mount=PERSONALIZER_MOUNT)  # as the fast routes
    app.add_middleware(  # outside the fast routes (they get it too), inside the caller's authentication
        Idempotency, engine=engine, ttl_hours=settings.idempotency_ttl_hours,
        wait_seconds=settings.idempotency_wait_seconds,
    )  # fmt: skip
    mount_docs_assets(app)
    add_docs_pages(app, openapi_url="/openapi.json")
    add_docs_pages(personalizer, openapi_url=f"{PERSONALIZER_MOUNT}/openapi.json")
    mount_dashboard(app)
    # Outermost last: ids, logs and metrics see every answer, 401s and 413s included.
    app.add_middleware(BodySizeLimit, max_bytes=settings.max_body_bytes)
    if settings.auth == "required":
        app.add_middleware(ApiKeyAuth, lookup=KeyLookup(engine))
    app.add_middleware(ObserveRequests, retry_after=settings.retry_after_seconds)
    describe(app, auth_required=settings.auth == "required")
    return app
