"""`configurations/policy` (GET, PUT, DELETE): the loop's learning settings, in both API shapes.

Personalizer's v1.0 and 2022-09-01-preview references give the policy the same body, `{name,
arguments}` with Vowpal Wabbit's command line, where `--epsilon` is a fraction in both (the
service configuration's `explorationPercentage` is what differs between the shapes, not this), so
one copy of each function serves both (`add_policy_routes`). service/personalizer/policy.py says
which arguments are honoured (read by service/personalizer/vw_arguments.py).
"""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, FastAPI
from pydantic import BaseModel, ConfigDict, Field, field_validator

from service.learners import RECOMMENDED, LearnerSpec, settings_from_json, settings_to_json
from service.personalizer.deps import Loops, Owner
from service.personalizer.errors import PersonalizerError
from service.personalizer.models import PersonalizerLoop
from service.personalizer.policy import DEFAULT_NAME, PolicyError, parse_arguments, render_arguments
from service.personalizer.service import DEFAULTS

INVALID_POLICY = "InvalidPolicyConfiguration"


class PolicyContract(BaseModel):
    """Personalizer's learning settings: a name, and Vowpal Wabbit's command line."""

    model_config = ConfigDict(extra="ignore")

    name: str = Field(min_length=1, max_length=256)
    arguments: str = Field(max_length=1024)

    @field_validator("name")
    @classmethod
    def _named(cls, value: str) -> str:
        if not value.strip():
            raise ValueError("name must not be blank")
        return value


def get_policy(owner: Owner, loops: Loops) -> dict[str, str]:
    return policy_body(loops.loop(owner))


def put_policy(body: PolicyContract, owner: Owner, loops: Loops) -> dict[str, str]:
    try:
        settings = parse_arguments(body.arguments)
    except PolicyError as exc:
        raise PersonalizerError(400, INVALID_POLICY, f"Invalid policy configuration: {exc}") from None
    changes: dict[str, Any] = {
        "bits": settings.bits,
        "interactions": settings.interactions,
        "policy_name": body.name,
        "policy_extra": settings.extra or None,
    }
    if settings.exploration_percentage is not None:
        changes["exploration_percentage"] = settings.exploration_percentage
    if settings.learner:  # --softmax, --lambda, -l: the loop's learner with those fields changed
        current = settings_to_json(settings_from_json(loops.loop(owner).learner))
        changes["learner"] = settings_to_json(
            LearnerSpec.model_validate({**current, **settings.learner}).settings()
        )
    return policy_body(loops.configure(owner, changes))


def reset_policy(owner: Owner, loops: Loops) -> dict[str, str]:
    """Back to the default learning settings (bits, interactions, a new loop's learner; exploration
    is the service configuration's)."""
    changes = {
        "learner": settings_to_json(RECOMMENDED),
        "bits": DEFAULTS.bits,
        "interactions": [list(pair) for pair in DEFAULTS.interactions],
        "policy_name": None,
        "policy_extra": None,
    }
    return policy_body(loops.configure(owner, changes))


def policy_body(loop: PersonalizerLoop) -> dict[str, str]:
    arguments = render_arguments(
        bits=loop.bits,
        interactions=[list(p) for p in loop.interactions],
        exploration_percentage=loop.exploration_percentage,
        extra=loop.policy_extra,
        learner=settings_from_json(loop.learner),
    )
    return {"name": loop.policy_name or DEFAULT_NAME, "arguments": arguments}


def add_policy_routes(target: FastAPI | APIRouter, prefix: str = "") -> None:
    """`GET`, `PUT` and `DELETE {prefix}/configurations/policy` on `target` (each answers 200 the policy)."""
    path = f"{prefix}/configurations/policy"
    target.add_api_route(path, get_policy, methods=["GET"])
    target.add_api_route(path, put_policy, methods=["PUT"])
    target.add_api_route(path, reset_policy, methods=["DELETE"])
