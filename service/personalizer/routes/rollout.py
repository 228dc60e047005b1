"""Routes of a loop's safe rollout, this service's extension of the Personalizer API, in both
shapes (`/v1.0/...` and `...?api-version=2022-09-01-preview`) with one copy of each function:
`GET history` (the loop's promotions and rollbacks, newest first: `{value: [event]}`) and `POST
rollback` (200, the rollback's event; 400 when there is nothing to roll back).
service/personalizer/rollout.py does the work; docs/rollout.md and docs/personalizer.md say what
installs a new champion (applyFromEvaluation)."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, FastAPI

from service.personalizer import rollout
from service.personalizer.deps import Loops, Owner


def get_history(owner: Owner, loops: Loops) -> dict[str, Any]:
    return rollout.history(loops, owner)


def post_rollback(owner: Owner, loops: Loops) -> dict[str, Any]:
    return rollout.rollback(loops, owner)


def add_rollout_routes(target: FastAPI | APIRouter, prefix: str = "") -> None:
    """`GET {prefix}/history` and `POST {prefix}/rollback` on `target`."""
    target.add_api_route(f"{prefix}/history", get_history, methods=["GET"])
    target.add_api_route(f"{prefix}/rollback", post_rollback, methods=["POST"])
