"""HTTP-only code: nothing here runs in a worker process.

`deps` (typed FastAPI dependencies), `problems` (every error as problem+json), `fast_routes` (the
hot routes before FastAPI's routing), `openapi` (operation ids, the Problem schema, links),
`docs_pages` (/docs and /redoc from local assets), `limits` (413 for an oversize body), `asgi` (the
few pieces of the ASGI spec the middleware needs), and the service's own middleware over the
cross-cutting packages: `observe` (request ids, access logs, metrics), `auth` (API keys) and
`idempotency` (`Idempotency-Key` retries). The app and the features' routers import it; their
services, repositories and tasks do not.
"""
