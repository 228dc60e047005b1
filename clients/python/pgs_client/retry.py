"""When the client tries a call again, and how long it waits first.

A call is tried again when no answer came (connection refused or dropped, a timeout) or when the
answer says to (429, 502, 503, 504); never for another 4xx (the same request gets the same answer),
a 500 (a bug) or a 507 (a full database does not empty itself). Every call of this API can be tried
again safely: reads, PUT and PATCH are idempotent, and every POST carries an `Idempotency-Key`
(one per logical call, the same for all its tries), so the service answers a repeat with its first
answer instead of doing it twice.

The wait before try n+1 is `backoff * 2**(n-1)`, capped at `max_backoff`, of which a random half
is taken off (so that many clients refused together do not come back together); an answer's
`Retry-After` replaces it. A `Retry-After` longer than `max_backoff` ends the retries: the error is
raised with its `retry_after`, for the caller to decide.
"""

from __future__ import annotations

import random
from dataclasses import dataclass, field

import httpx

from pgs_client.errors import retry_after

RETRY_STATUSES = frozenset({429, 502, 503, 504})
# Errors after which the request may or may not have reached the service. LocalProtocolError and
# UnsupportedProtocol are not among them: they are this side's mistakes, and a retry repeats them.
RETRY_ERRORS: tuple[type[httpx.TransportError], ...] = (
    httpx.TimeoutException,
    httpx.NetworkError,
    httpx.RemoteProtocolError,
)


@dataclass(frozen=True)
class Retry:
    """How often and how patiently to try a call; `Retry(attempts=1)` tries once."""

    attempts: int = 4
    """Tries in all, the first included."""
    backoff: float = 0.2
    """Seconds before the second try; each further one doubles it."""
    max_backoff: float = 10.0
    """The longest wait between two tries, and the longest `Retry-After` honoured."""
    statuses: frozenset[int] = field(default=RETRY_STATUSES)
    """The answers that are tried again."""

    def __post_init__(self) -> None:
        if self.attempts < 1 or self.backoff < 0 or self.max_backoff < 0:
            raise ValueError("Retry needs attempts >= 1 and backoffs >= 0")

    def wait_after_error(self, attempt: int, error: Exception) -> float | None:
        """Seconds to wait before try `attempt + 1` after a transport error, or None: give up."""
        if attempt >= self.attempts or not isinstance(error, RETRY_ERRORS):
            return None
        return self._backoff(attempt)

    def wait_after_answer(self, attempt: int, response: httpx.Response) -> float | None:
        """Seconds to wait before try `attempt + 1` after this answer, or None: it is final."""
        asked = retry_after(response.headers)
        # A 409 with Retry-After: the first try with this Idempotency-Key is still in flight.
        in_flight = response.status_code == 409 and asked is not None
        if attempt >= self.attempts or not (response.status_code in self.statuses or in_flight):
            return None
        if asked is None:
            return self._backoff(attempt)
        return asked if asked <= self.max_backoff else None

    def _backoff(self, attempt: int) -> float:
        full = min(self.max_backoff, self.backoff * 2.0 ** (attempt - 1))
        return full / 2 + random.uniform(0, full / 2)
