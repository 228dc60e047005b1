"""A Python client of the policy-gradient service: `Client`, `AsyncClient`, typed models and errors.

    from pgs_client import Client

    with Client("http://127.0.0.1:8000") as pgs:
        policy = pgs.create_policy({"template": "hello_world", "init": {"seed": 1}})
        decision = pgs.create_decision(policy.id, {"state": [1]})
        pgs.reward_decision(decision.id, {"reward": 1 if decision.heads[0].label == "middle" else -1})

The Gymnasium bridge is `pgs_client.gym` (install `pgs_client[gym]`). docs/client.md has the rest.
"""

from pgs_client import models
from pgs_client.async_client import AsyncClient
from pgs_client.client import Client
from pgs_client.errors import (
    ApiError,
    ClientError,
    Conflict,
    ConnectionFailed,
    InsufficientStorage,
    InternalServerError,
    InvalidInput,
    MalformedJson,
    MethodNotAllowed,
    NotFound,
    PayloadTooLarge,
    PgsError,
    PreconditionFailed,
    PreconditionRequired,
    ServerError,
    TooManyRequests,
    Unauthorized,
    Unavailable,
    UnprocessableContent,
    ValidationProblem,
)
from pgs_client.events import JobEvent
from pgs_client.retry import Retry
from pgs_client.version import VERSION

__version__ = VERSION
__all__ = [
    "ApiError",
    "AsyncClient",
    "Client",
    "ClientError",
    "Conflict",
    "ConnectionFailed",
    "InsufficientStorage",
    "InternalServerError",
    "InvalidInput",
    "JobEvent",
    "MalformedJson",
    "MethodNotAllowed",
    "NotFound",
    "PayloadTooLarge",
    "PgsError",
    "PreconditionFailed",
    "PreconditionRequired",
    "Retry",
    "ServerError",
    "TooManyRequests",
    "Unauthorized",
    "Unavailable",
    "UnprocessableContent",
    "ValidationProblem",
    "models",
]
