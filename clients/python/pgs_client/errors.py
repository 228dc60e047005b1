"""The errors the client raises: one class per problem type or status family of the API.

Every error answer of the service is RFC 9457 problem+json (docs/api.md#errors); it becomes an
`ApiError` subclass chosen by its `type` first (two 422s differ: a body that failed validation, and
input the service refused after reading it), then by its status, then by its status class (an
unknown 4xx is a `ClientError`, an unknown 5xx a `ServerError`). The exception keeps the problem
whole: `status`, `type`, `title`, `detail`, the field errors (`errors`), `retry_after` and the
`X-Request-ID` to quote to an operator. An answer that is not problem+json (a proxy's HTML page)
still becomes the class of its status, with its text as `detail`.

    try:
        pgs.reward_decision(decision_id, {"reward": 2e6})
    except ValidationProblem as exc:
        print(exc.detail, [e.pointer for e in exc.errors])   # reward: Input should be ... ['/reward']
"""

from __future__ import annotations

import contextlib
import email.utils
import json
import time
from collections.abc import Mapping

import httpx
from pydantic import ValidationError

from pgs_client.models import FieldError, Problem


class PgsError(Exception):
    """Anything this client raises on its own account (not a bug in the calling code)."""


class ConnectionFailed(PgsError):
    """The service gave no answer (refused, reset, timed out), the retries included; `__cause__`
    is httpx's error. A write may or may not have been applied: call again with the same
    `idempotency_key` to find out without applying it twice."""


class ApiError(PgsError):
    """An error answer of the service (4xx or 5xx), with its problem+json."""

    def __init__(self, response: httpx.Response, problem: Problem) -> None:
        super().__init__(str(problem.detail))
        self.response = response
        self.problem = problem
        self.status: int = problem.status
        self.type: str = problem.type
        self.title: str = problem.title
        self.detail: str = problem.detail
        self.errors: list[FieldError] = list(problem.errors or [])
        self.request_id: str | None = response.headers.get("x-request-id")
        self.retry_after: float | None = retry_after(response.headers)

    def __str__(self) -> str:
        fields = "".join(f"\n  {e.pointer or '.'.join(e.loc)}: {e.message} ({e.type})" for e in self.errors)
        return f"{self.status} {self.title}: {self.detail}{fields}"


class ClientError(ApiError):
    """A 4xx: the request was at fault; sending it again unchanged gets the same answer."""


class MalformedJson(ClientError):
    """400 `/problems/malformed-json`: the body was not JSON."""


class Unauthorized(ClientError):
    """401: no API key, or an unknown or revoked one (`Client(api_key=...)`, `PGS_API_KEY`)."""


class NotFound(ClientError):
    """404: an unknown id, another key's row, or a path the service does not have."""


class MethodNotAllowed(ClientError):
    """405: the path exists, the method does not."""


class Conflict(ClientError):
    """409: the state forbids it (a second reward, a job's policy, an episode already ended)."""


class PreconditionFailed(ClientError):
    """412: theta changed since the version sent in `If-Match`; read it again."""


class PayloadTooLarge(ClientError):
    """413: the body is over the service's PGS_MAX_BODY_BYTES."""


class UnprocessableContent(ClientError):
    """422: the body was read but cannot be done; `errors` name the fields at fault."""


class ValidationProblem(UnprocessableContent):
    """422 `/problems/validation-error`: the body does not match the schema (an empty state, a
    reward beyond +-1e6); `errors` has one entry per field, with its JSON pointer."""


class InvalidInput(UnprocessableContent):
    """422 `/problems/invalid-input`: well-formed, but refused by the policy (a state of the wrong
    length, a theta of the wrong shape, an unknown action in a mask, an update that would make
    theta non-finite); `errors` names the field when there is one."""


class PreconditionRequired(ClientError):
    """428: a theta import needs `If-Match` (`put_theta(..., if_match=version)`)."""


class TooManyRequests(ClientError):
    """429: too many of this key's jobs are queued or running; `retry_after` says when to try."""


class ServerError(ApiError):
    """A 5xx: the service could not do it now; nothing was changed unless the detail says so."""


class InternalServerError(ServerError):
    """500: a bug in the service; quote `request_id` when reporting it."""


class Unavailable(ServerError):
    """503: overloaded, the database busy, or shutting down; try again after `retry_after`."""


class InsufficientStorage(ServerError):
    """507: the database is full. Waiting alone does not cure it, so it is not retried."""


BY_TYPE: Mapping[str, type[ApiError]] = {
    "/problems/malformed-json": MalformedJson,
    "/problems/validation-error": ValidationProblem,
    "/problems/invalid-input": InvalidInput,
}
BY_STATUS: Mapping[int, type[ApiError]] = {
    400: ClientError,
    401: Unauthorized,
    404: NotFound,
    405: MethodNotAllowed,
    409: Conflict,
    412: PreconditionFailed,
    413: PayloadTooLarge,
    422: UnprocessableContent,
    428: PreconditionRequired,
    429: TooManyRequests,
    500: InternalServerError,
    503: Unavailable,
    507: InsufficientStorage,
}


def error_for(response: httpx.Response) -> ApiError:
    """The exception for an error answer (status >= 400), whatever its body."""
    problem = _problem(response)
    cls = BY_TYPE.get(problem.type) or BY_STATUS.get(response.status_code)
    if cls is None:
        cls = ServerError if response.status_code >= 500 else ClientError
    return cls(response, problem)


def _problem(response: httpx.Response) -> Problem:
    """The body as a Problem; one that is not (HTML from a proxy, an empty body) is wrapped as one."""
    try:
        problem = Problem.model_validate_json(response.content)
    except ValidationError:
        pass
    else:
        if problem.status == response.status_code:
            return problem
    text = response.text.strip()
    with contextlib.suppress(ValueError, AttributeError):  # JSON with a detail, but not a problem
        text = str(json.loads(text).get("detail", text))
    phrase = response.reason_phrase or f"HTTP {response.status_code}"
    return Problem(type="about:blank", title=phrase, status=response.status_code, detail=text[:500] or phrase)


def retry_after(headers: Mapping[str, str]) -> float | None:
    """`Retry-After` in seconds from now (RFC 9110: delay-seconds or an HTTP date), or None."""
    value = headers.get("retry-after")
    if value is None:
        return None
    try:
        return max(0.0, float(value))
    except ValueError:
        pass
    try:
        when = email.utils.parsedate_to_datetime(value)
    except (TypeError, ValueError):
        return None
    return max(0.0, when.timestamp() - time.time())
