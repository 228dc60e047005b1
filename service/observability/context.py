"""The request or job a line of log belongs to, carried in context variables.

Each asyncio task (one per request) and each thread has its own value, so concurrent requests
never see each other's ids.
"""

from __future__ import annotations

from contextvars import ContextVar

request_id: ContextVar[str | None] = ContextVar("pgs_request_id", default=None)
job_id: ContextVar[str | None] = ContextVar("pgs_job_id", default=None)
