"""The attempt of a keyed request, as the write paths see it: a fence on the key's row.

The HTTP layer (service.api.idempotency) claims the key, then runs the request with its
`Fence` in `current_fence`. Each write path (the writer's batches, the ORM session of the other
routes) marks the key applied in the transaction of its write, and only while the attempt still
holds the key (`token`): an attempt taken over by a retry (its lease ran out) writes nothing. It
imports no web framework: the writer runs it.
"""

from __future__ import annotations

from contextvars import ContextVar
from dataclasses import dataclass

TAKEN_OVER = (
    "A retry with the same Idempotency-Key took this request over after it held the key for "
    "PGS_IDEMPOTENCY_WAIT_SECONDS without writing; nothing was changed by this one. The retry's "
    "answer is the key's answer: send the request again to read it."
)


@dataclass(frozen=True, slots=True)
class Fence:
    owner: str
    key: str
    token: str


current_fence: ContextVar[Fence | None] = ContextVar("pgs_idempotency_fence", default=None)
