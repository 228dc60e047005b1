"""Routes of a loop's safe rollout, this service's extension of the Personalizer API, in both
shapes (`/v1.0/...` and `...?api-version=2022-09-01-preview`) with one copy of each function:

* `POST challengers` `{name?, arguments, start?}` (201, the challenger), `GET challengers`
  (`{value: [challenger], rule, confidence, isAutoOptimizationEnabled, championVersion}`),
  `GET challengers/{challengerId}`, `DELETE challengers/{challengerId}` (204) and `POST
  challengers/{challengerId}/promote` `{force?}` (200, the promotion's event; 400 unless the
  rule allows it): service/personalizer/challengers.py;
* `GET history` (the loop's promotions and rollbacks, newest first: `{value: [event]}`) and `POST
  rollback` (200, the rollback's event; 400 when there is nothing to roll back):
  service/personalizer/rollout.py;
* `GET`/`PATCH safe-rollout` (`{rule, confidence, rewardRange, rollbackGuard, guardArmed}`; the
  PATCH takes /v1's settings in camelCase) and `GET score-history[?challengerId=]` (each
  challenger's points over the loop's log): service/personalizer/safe_rollout.py.

docs/rollout.md and docs/personalizer.md say what each does."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Depends, FastAPI, Path, Query, Request, Response

from service.personalizer import challengers, rollout, safe_rollout
from service.personalizer.challengers import ChallengerContract, PromoteContract
from service.personalizer.deps import Loops, Owner
from service.personalizer.safe_rollout import SafeRolloutContract

ChallengerId = Annotated[str, Path(min_length=1, max_length=36)]


def _clip(request: Request) -> float:
    """The importance weights' clip, as /v1's challengers use it (PGS_ROLLOUT_WEIGHT_CLIP)."""
    return float(request.app.state.settings.rollout_weight_clip)


Clip = Annotated[float, Depends(_clip)]


def get_history(owner: Owner, loops: Loops) -> dict[str, Any]:
    return rollout.history(loops, owner)


def post_rollback(owner: Owner, loops: Loops) -> dict[str, Any]:
    return rollout.rollback(loops, owner)


def create_challenger(body: ChallengerContract, owner: Owner, loops: Loops, clip: Clip) -> dict[str, Any]:
    return challengers.create(loops, owner, body, clip=clip)


def list_challengers(owner: Owner, loops: Loops, clip: Clip) -> dict[str, Any]:
    return challengers.list_all(loops, owner, clip=clip)


def get_challenger(challengerId: ChallengerId, owner: Owner, loops: Loops, clip: Clip) -> dict[str, Any]:
    return challengers.get(loops, owner, challengerId, clip=clip)


def delete_challenger(challengerId: ChallengerId, owner: Owner, loops: Loops) -> Response:
    challengers.delete(loops, owner, challengerId)
    return Response(status_code=204)


def promote_challenger(
    challengerId: ChallengerId, owner: Owner, loops: Loops, clip: Clip, body: PromoteContract | None = None
) -> dict[str, Any]:
    return challengers.promote(loops, owner, challengerId, body or PromoteContract(), clip=clip)


def get_safe_rollout(owner: Owner, loops: Loops) -> dict[str, Any]:
    return safe_rollout.get_settings(loops, owner)


def patch_safe_rollout(body: SafeRolloutContract, owner: Owner, loops: Loops) -> dict[str, Any]:
    return safe_rollout.set_settings(loops, owner, body)


def get_score_history(
    owner: Owner,
    loops: Loops,
    challenger_id: Annotated[str | None, Query(alias="challengerId", min_length=1, max_length=36)] = None,
) -> dict[str, Any]:
    return safe_rollout.score_history(loops, owner, challenger_id)


def add_rollout_routes(target: FastAPI | APIRouter, prefix: str = "") -> None:
    """The challengers, `GET {prefix}/history`, `POST {prefix}/rollback`, `{prefix}/safe-rollout` and
    `GET {prefix}/score-history` on `target`."""
    one = f"{prefix}/challengers/{{challengerId}}"
    target.add_api_route(f"{prefix}/challengers", create_challenger, methods=["POST"], status_code=201)
    target.add_api_route(f"{prefix}/challengers", list_challengers, methods=["GET"])
    target.add_api_route(one, get_challenger, methods=["GET"])
    target.add_api_route(one, delete_challenger, methods=["DELETE"], status_code=204)
    target.add_api_route(f"{one}/promote", promote_challenger, methods=["POST"])
    target.add_api_route(f"{prefix}/history", get_history, methods=["GET"])
    target.add_api_route(f"{prefix}/rollback", post_rollback, methods=["POST"])
    target.add_api_route(f"{prefix}/safe-rollout", get_safe_rollout, methods=["GET"])
    target.add_api_route(f"{prefix}/safe-rollout", patch_safe_rollout, methods=["PATCH"])
    target.add_api_route(f"{prefix}/score-history", get_score_history, methods=["GET"])
