"""What `Client` and `AsyncClient` share around a call: where, who, and whether to try again."""

from __future__ import annotations

import os
from collections.abc import Mapping

import httpx

from pgs_client.calls import Call
from pgs_client.errors import ConnectionFailed, error_for
from pgs_client.retry import Retry
from pgs_client.version import VERSION

DEFAULT_URL = "http://127.0.0.1:8000"
DEFAULT_TIMEOUT = httpx.Timeout(30.0, connect=5.0)
URL_VARIABLE, KEY_VARIABLE = "PGS_URL", "PGS_API_KEY"

Outcome = httpx.Response | httpx.TransportError


def base_url_of(base_url: str | None) -> str:
    """The service's address: the argument, else $PGS_URL, else `pgs serve`'s default."""
    return (base_url or os.environ.get(URL_VARIABLE) or DEFAULT_URL).rstrip("/")


def headers_of(api_key: str | None, extra: Mapping[str, str] | None) -> dict[str, str]:
    """Headers of every request: the API key (the argument, else $PGS_API_KEY) and who is asking."""
    headers = {"User-Agent": f"pgs-client/{VERSION}", **(extra or {})}
    key = api_key if api_key is not None else os.environ.get(KEY_VARIABLE)
    if key:
        headers["Authorization"] = f"Bearer {key}"
    return headers


def wait_before_next(retry: Retry, call: Call[object], attempt: int, outcome: Outcome) -> float | None:
    """Seconds to wait before trying `call` again after `outcome` of try `attempt`; None: it is final."""
    if not call.retry:
        return None
    if isinstance(outcome, httpx.Response):
        return retry.wait_after_answer(attempt, outcome) if outcome.status_code >= 400 else None
    return retry.wait_after_error(attempt, outcome)


def final(request: httpx.Request, outcome: Outcome) -> httpx.Response:
    """The successful answer, or the error it stands for raised (its body must have been read)."""
    if isinstance(outcome, httpx.TransportError):
        raise ConnectionFailed(f"{request.method} {request.url}: no answer ({outcome!r})") from outcome
    if outcome.status_code >= 400:
        raise error_for(outcome)
    return outcome
