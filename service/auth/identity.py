"""Who makes a request: the API key it presented, or nobody when authentication is disabled.

Plain data, with no web framework: the writer and the worker processes' chores use it too
(service.auth.caller resolves it for a request).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True, slots=True)
class Caller:
    """`key_id` is the caller's API key, or None with `PGS_AUTH=disabled`.

    With a key, the caller sees and changes only what that key created; anything else is
    reported as not found (404), so that existence does not leak. Without authentication the
    service has one user, who owns everything.
    """

    key_id: str | None

    def owns(self, owner_id: str | None) -> bool:
        return self.key_id is None or owner_id == self.key_id

    def where(self, owner_column: Any) -> list[Any]:
        """The WHERE clause that limits a query to the caller's rows (none without a key)."""
        return [] if self.key_id is None else [owner_column == self.key_id]


ANONYMOUS = Caller(key_id=None)
