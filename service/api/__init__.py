"""HTTP-only code shared by the routers and the app: nothing here runs in a worker process.

`deps` (typed FastAPI dependencies), `problems` (every error as problem+json), `fast_routes` (the
hot routes before FastAPI's routing), `openapi` (operation ids, the Problem schema, links),
`docs_pages` (/docs and /redoc from local assets), `health` (/healthz, /readyz, /metrics),
`limits` (413 for an oversize body) and `asgi` (the few pieces of the ASGI spec the middleware
needs). Features' routers and middleware import it; their services, repositories and tasks do not.
"""
