"""The challengers' score history for the API, and a challenger's theta import. Every check comes
before the first write, so a refused import (422, 404, 409, 412, 428) changes nothing."""

from __future__ import annotations

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session

from service.auth.identity import Caller
from service.db import utcnow
from service.errors import Conflict, InvalidInput, NotFound, PreconditionFailed, PreconditionRequired
from service.learners import LearnerSpec, settings_to_json
from service.policies.interface import Policy, state_to_bytes, theta_to_bytes
from service.policies.service import check_learner, get_policy, theta_of
from service.rl.learner import LearnerState
from service.rollout.history_schemas import ChallengerScores, ChallengerThetaIn, ScoreHistoryOut, ScorePoint
from service.rollout.models import Challenger, PolicyRollout
from service.rollout.score_history import point_json, rows_of, segments
from service.rollout.service import _challenger, _field_error, default_range


def score_history(
    session: Session, policy_id: str, *, caller: Caller, challenger_id: str | None = None
) -> ScoreHistoryOut:
    """Every challenger of the policy (active or promoted; or the one asked for) with its points."""
    policy = get_policy(session, policy_id, caller=caller)
    query = select(Challenger).where(Challenger.policy_id == policy.id)
    if challenger_id is not None:
        query = query.where(Challenger.id == challenger_id)
    challengers = session.scalars(query.order_by(Challenger.created_at, Challenger.id)).all()
    if challenger_id is not None and not challengers:
        raise NotFound(f"Policy {policy.id} has no challenger {challenger_id}.")
    rows = rows_of(session, [c.id for c in challengers])
    rollout = session.get(PolicyRollout, policy.id)
    low, high = (rollout.reward_low, rollout.reward_high) if rollout else default_range(session, policy.id)
    items = []
    for c in challengers:
        mine = rows[c.id]
        points = [
            ScorePoint.model_validate(point_json(r, s)) for r, s in zip(mine, segments(mine), strict=True)
        ]
        items.append(
            ChallengerScores(
                challenger_id=c.id,
                name=c.name,
                learner=LearnerSpec.model_validate(c.learner),
                status=c.status,
                created_at=c.created_at,
                points=points,
            )
        )
    return ScoreHistoryOut(
        policy_id=policy.id, champion_version=policy.version, reward_range=(low, high), items=items
    )


def _if_match(header: str | None) -> int:
    if header is None:
        raise PreconditionRequired(
            "Send If-Match: <version> (the challenger's version you read, GET .../theta's ETag) to replace "
            "its theta."
        )
    tag = header.strip().removeprefix("W/").strip('"')
    try:
        return int(tag)
    except ValueError:
        raise InvalidInput(f"If-Match must be a challenger version (an integer); got {header!r}") from None


def _checked_theta(theta: list[list[float]], shape: tuple[int, int], field: str = "theta") -> np.ndarray:
    if len(theta) != shape[0] or any(len(row) != shape[1] for row in theta):
        got = f"{len(theta)} rows" + (f" of {sorted({len(r) for r in theta})} numbers" if theta else "")
        raise _field_error(
            field, f"must be {shape[0]} rows of {shape[1]} numbers (n_features x n_outputs); got {got}"
        )
    return np.asarray(theta, dtype=np.float64)


def import_theta(
    session: Session,
    policy_id: str,
    challenger_id: str,
    body: ChallengerThetaIn,
    if_match: str | None,
    *,
    caller: Caller,
) -> Challenger:
    """Replace an active challenger's theta (and its learner, state, floor when given; its b and W:
    the ones given, else b = 0 and W afresh, as a policy's import; a learner of another kind takes
    the champion's alpha if it is the article's, none if not) as its next version. Its scores
    start afresh (they were the old theta's: a promotion must compare the theta it would install)
    and its cursor stays: it learns from the rewards after it, as before."""
    expected = _if_match(if_match)
    policy: Policy = get_policy(session, policy_id, caller=caller)
    # locked first, the module order (service/rollout/promotion.py)
    challenger = _challenger(session, policy, challenger_id, for_update=True)
    if challenger.status != "active":
        raise Conflict(f"Challenger {challenger.id} was promoted; its theta is the champion's history now.")
    if challenger.version != expected:
        raise PreconditionFailed(
            f"Challenger {challenger.id} is at version {challenger.version}, not {expected}; read its theta "
            "again and retry.",
            headers={"ETag": f'"{challenger.version}"'},
        )
    shape = theta_of(policy).shape
    theta = _checked_theta(body.theta, (shape[0], shape[1]))
    weights = None
    if body.reward_model_weights is not None:
        weights = _checked_theta(body.reward_model_weights, (shape[0], shape[1]), "reward_model_weights")
    if body.learner is not None:  # a normalised learner has its own baseline and model
        check_learner(body.learner, challenger.baseline_kind, challenger.reward_model_kind)
    state = None
    if body.learner_state is not None:
        try:
            state = LearnerState.from_dict(body.learner_state.model_dump(), shape[0] * shape[1])
        except ValueError as exc:
            raise _field_error("learner_state", str(exc)) from None
    if body.min_probability is not None:
        largest = max(len(h["actions"]) for h in policy.heads)
        if body.min_probability * largest > 1.0:
            raise _field_error(
                "min_probability",
                f"{body.min_probability} is more than 1 / {largest} (the largest head's size): "
                "no distribution can give every action that much",
            )
        challenger.min_probability = body.min_probability
    if body.learner is not None:
        if body.learner.kind != challenger.learner.get("kind"):  # alpha is the article's alone
            challenger.learning_rate = policy.learning_rate if body.learner.kind == "article" else None
        challenger.learner = settings_to_json(body.learner.settings())
    challenger.theta = theta_to_bytes(theta)
    challenger.learner_state = None if state is None else state_to_bytes(state, (shape[0], shape[1]))
    challenger.baseline_value = 0.0 if body.baseline is None else body.baseline
    challenger.reward_model_weights = None if weights is None else theta_to_bytes(weights)
    challenger.score = {}  # afresh: service/rollout/promotion.py's board_of reads {} as a new board
    challenger.version += 1
    challenger.updated_at = utcnow()
    return challenger
