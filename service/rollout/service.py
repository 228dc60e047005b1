"""Safe rollout for the API: challengers (create, list, read, delete, promote), rollback, the
rollout's settings and the audit history. Every check comes before the first write, so a refused
request (422, 404, 409) changes nothing."""

from __future__ import annotations

from typing import Any

import numpy as np
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from service.auth.identity import Caller
from service.db import utcnow
from service.errors import Conflict, InvalidInput, NotFound
from service.learners import LearnerSpec, settings_from_json, settings_to_json
from service.policies.interface import (
    Policy,
    RewardLogEntry,
    state_from_bytes,
    theta_from_bytes,
    theta_to_bytes,
)
from service.policies.schemas import BaselineOut, LearnerStateBody, RewardModelSpec
from service.policies.service import check_learner, check_one_control_variate, get_policy, theta_of
from service.rollout.log import apply_settings, basis_of, events_of, latest_reward, scale_of
from service.rollout.models import MAX_CHALLENGERS, Challenger, PolicyRollout, RolloutEvent
from service.rollout.promotion import board_of, lock, promote, rollback
from service.rollout.schemas import (
    ChallengerCreate,
    ChallengerList,
    ChallengerOut,
    ChallengerTheta,
    Estimate,
    PromoteIn,
    RolloutEventOut,
    RolloutHistoryOut,
    RolloutSettings,
    SafeRolloutOut,
)


def _field_error(field: str, message: str) -> InvalidInput:
    return InvalidInput(
        f"{field}: {message}",
        errors=[{"loc": ["body", field], "pointer": f"/{field}", "message": message, "type": "value_error"}],
    )


def actor_of(caller: Caller) -> str:
    return "anonymous" if caller.key_id is None else f"key:{caller.key_id}"


def default_range(session: Session, policy_id: str) -> tuple[float, float]:
    """The reward range assumed when none is declared: [0, 1] or [-1, 1] if every reward logged so
    far lies in it, else the logged minimum and maximum (fixed from then on; declare it to be sure)."""
    low, high = session.execute(
        select(func.min(RewardLogEntry.reward), func.max(RewardLogEntry.reward)).where(
            RewardLogEntry.policy_id == policy_id
        )
    ).one()
    if low is None or (low >= 0.0 and high <= 1.0):
        return 0.0, 1.0
    if low >= -1.0 and high <= 1.0:
        return -1.0, 1.0
    return (float(low), float(high)) if high > low else (float(low) - 1.0, float(low) + 1.0)


def rollout_of(session: Session, policy: Policy) -> PolicyRollout:
    """The policy's rollout row, made with the defaults if it has none."""
    rollout = session.get(PolicyRollout, policy.id)
    if rollout is None:
        low, high = default_range(session, policy.id)
        rollout = PolicyRollout(
            policy_id=policy.id, rule="lower_vs_upper", confidence=0.95, reward_low=low, reward_high=high,
            reward_range_declared=False, guard_windows=0, updated_at=utcnow(),
        )  # fmt: skip
        session.add(rollout)
        session.flush()
    return rollout


def _control_variates(body: ChallengerCreate, policy: Policy) -> dict[str, Any]:
    """The challenger's baseline and reward model, checked as a policy's create checks them, and
    the state they start from. Neither given: an article-rule challenger takes the champion's (a
    normalised learner has its own, so it takes none); either given: the other is none unless given
    too (a policy has one or the other). With `start: champion`, b and W are the champion's when
    the challenger has the champion's kind of each; otherwise b = 0 and W starts afresh."""
    given = body.reward_model or RewardModelSpec()
    baseline: tuple[str, float] = (body.baseline.kind, body.baseline.rate) if body.baseline else ("none", 0.1)
    model_spec: tuple[str, float, str] = (given.kind, given.rate, given.step)
    if body.baseline is None and body.reward_model is None and body.learner.kind == "article":
        baseline = (policy.baseline_kind, policy.baseline_rate)
        model_spec = (policy.reward_model_kind, policy.reward_model_rate, policy.reward_model_step)
    check_one_control_variate(baseline[0], model_spec[0])
    check_learner(body.learner, baseline[0], model_spec[0])
    champion = body.start == "champion"
    same_baseline = champion and baseline[0] == policy.baseline_kind != "none"
    same_model = champion and model_spec[0] == policy.reward_model_kind != "none"
    return {
        "baseline_kind": baseline[0], "baseline_rate": baseline[1],
        "baseline_value": policy.baseline_value if same_baseline else 0.0,
        "reward_model_kind": model_spec[0], "reward_model_rate": model_spec[1],
        "reward_model_step": model_spec[2],
        "reward_model_weights": policy.reward_model_weights if same_model else None,
    }  # fmt: skip


def _learning_rate(body: ChallengerCreate, policy: Policy) -> float | None:
    """The article rule's alpha of an article-rule challenger: the one given, else the champion's
    now. None for a normalised learner, whose rate is its learner's (given one: 422)."""
    if body.learner.kind != "article":
        if body.learning_rate is not None:
            raise _field_error(
                "learning_rate",
                f"is the article rule's alpha, and this challenger's learner is {body.learner.kind}: "
                "its rate is learner.learning_rate",
            )
        return None
    return policy.learning_rate if body.learning_rate is None else body.learning_rate


def create_challenger(
    session: Session, policy_id: str, body: ChallengerCreate, *, caller: Caller
) -> Challenger:
    policy = get_policy(session, policy_id, caller=caller)
    sizes = [len(h["actions"]) for h in policy.heads]
    if body.min_probability * max(sizes) > 1.0:
        raise _field_error(
            "min_probability",
            f"{body.min_probability} is more than 1 / {max(sizes)} (the largest head's size): "
            "no distribution can give every action that much",
        )
    active = session.scalar(
        select(func.count())
        .select_from(Challenger)
        .where(Challenger.policy_id == policy.id, Challenger.status == "active")
    )
    if (active or 0) >= MAX_CHALLENGERS:
        raise InvalidInput(
            f"Policy {policy.id} has {MAX_CHALLENGERS} challengers, the most it may have; delete one."
        )
    control = _control_variates(body, policy)
    learning_rate = _learning_rate(body, policy)
    settings = body.learner.settings()
    champion = settings_from_json(policy.learner)
    if body.start == "champion":
        theta, state = policy.theta, policy.learner_state if settings.kind == champion.kind else None
    else:
        theta, state = theta_to_bytes(np.zeros_like(theta_of(policy))), None
    rollout_of(session, policy)
    cursor_version, cursor_id = latest_reward(session, policy.id)
    now = utcnow()
    challenger = Challenger(
        policy_id=policy.id, name=body.name, learner=settings_to_json(settings),
        min_probability=body.min_probability, theta=theta, learner_state=state, version=0,
        auto_promote=body.auto_promote, status="active", cursor_version=cursor_version, cursor_id=cursor_id,
        learned=0, score={}, created_at=now, updated_at=now, learning_rate=learning_rate, **control,
    )  # fmt: skip
    session.add(challenger)
    session.flush()
    return challenger


def _challenger(
    session: Session, policy: Policy, challenger_id: str, *, for_update: bool = False
) -> Challenger:
    challenger = session.get(Challenger, challenger_id)
    if challenger is None or challenger.policy_id != policy.id:
        raise NotFound(f"Policy {policy.id} has no challenger {challenger_id}.")
    if for_update:
        lock(session, challenger)
    return challenger


def challenger_out(
    session: Session, challenger: Challenger, rollout: PolicyRollout, clip: float
) -> ChallengerOut:
    scale = scale_of(rollout, clip)
    board = board_of(challenger, basis_of(session, rollout), rollout.confidence)
    return ChallengerOut(
        id=challenger.id, policy_id=challenger.policy_id, name=challenger.name,
        learner=LearnerSpec.model_validate(challenger.learner), min_probability=challenger.min_probability,
        baseline=BaselineOut.of(challenger), reward_model=RewardModelSpec.of(challenger),
        learning_rate=challenger.learning_rate,
        auto_promote=challenger.auto_promote, status=challenger.status, version=challenger.version,
        learned=challenger.learned, estimate=Estimate(**board.challenger_summary(scale)),
        champion=Estimate(**board.champion_summary(scale)), eligible=board.eligible(scale, rollout.rule),
        out_of_range=board.out_of_range, created_at=challenger.created_at, updated_at=challenger.updated_at,
    )  # fmt: skip


def list_challengers(session: Session, policy_id: str, *, caller: Caller, clip: float) -> ChallengerList:
    policy = get_policy(session, policy_id, caller=caller)
    rollout = session.get(PolicyRollout, policy.id)
    items: list[ChallengerOut] = []
    if rollout is not None:
        rows = session.scalars(
            select(Challenger)
            .where(Challenger.policy_id == policy.id, Challenger.status == "active")
            .order_by(Challenger.created_at, Challenger.id)
        ).all()
        items = [challenger_out(session, c, rollout, clip) for c in rows]
    low, high = (rollout.reward_low, rollout.reward_high) if rollout else default_range(session, policy.id)
    return ChallengerList(
        policy_id=policy.id, champion_version=policy.version,
        rule=rollout.rule if rollout else "lower_vs_upper",
        confidence=rollout.confidence if rollout else 0.95, reward_range=(low, high), items=items,
    )  # fmt: skip


def get_challenger(
    session: Session, policy_id: str, challenger_id: str, *, caller: Caller, clip: float
) -> ChallengerOut:
    policy = get_policy(session, policy_id, caller=caller)
    challenger = _challenger(session, policy, challenger_id)
    return challenger_out(session, challenger, rollout_of(session, policy), clip)


def challenger_theta(
    session: Session, policy_id: str, challenger_id: str, *, caller: Caller
) -> ChallengerTheta:
    policy = get_policy(session, policy_id, caller=caller)
    challenger = _challenger(session, policy, challenger_id)
    shape = theta_of(policy).shape
    state = None
    if challenger.learner_state is not None:
        state = LearnerStateBody.model_validate(state_from_bytes(challenger.learner_state, shape).to_dict())
    theta = theta_from_bytes(challenger.theta, shape)
    weights = challenger.reward_model_weights
    return ChallengerTheta(
        id=challenger.id, version=challenger.version, theta=theta.tolist(),
        learner=LearnerSpec.model_validate(challenger.learner), learner_state=state,
        min_probability=challenger.min_probability, baseline=challenger.baseline_value,
        reward_model_weights=None if weights is None else theta_from_bytes(weights, shape).tolist(),
    )  # fmt: skip


def delete_challenger(session: Session, policy_id: str, challenger_id: str, *, caller: Caller) -> None:
    policy = get_policy(session, policy_id, caller=caller)
    session.delete(_challenger(session, policy, challenger_id, for_update=True))


def promote_challenger(
    session: Session, policy_id: str, challenger_id: str, body: PromoteIn, *, caller: Caller, clip: float
) -> RolloutEvent:
    """Lock order: the challenger, the rollout, the policy (service/rollout/promotion.py)."""
    policy = get_policy(session, policy_id, caller=caller)
    challenger = _challenger(session, policy, challenger_id, for_update=True)
    rollout = rollout_of(session, policy)
    lock(session, rollout)
    lock(session, policy)
    board = board_of(challenger, basis_of(session, rollout), rollout.confidence)
    scale = scale_of(rollout, clip)
    if challenger.status == "active" and not body.force and not board.eligible(scale, rollout.rule):
        mine, theirs = board.challenger_summary(scale), board.champion_summary(scale)
        bound = theirs["upper"] if rollout.rule == "lower_vs_upper" else theirs["lower"]
        side = "upper" if rollout.rule == "lower_vs_upper" else "lower"
        raise Conflict(
            f"Challenger {challenger.id} is not eligible under {rollout.rule}: its lower bound "
            f"{mine['lower']:.6g} (after {board.events} events) is not above the champion's {side} bound "
            f'{bound:.6g}. Wait for more events, or send {{"force": true}} to promote it anyway.'
        )
    return promote(
        session, challenger, rollout, policy, board, clip=clip, trigger="manual", actor=actor_of(caller),
        forced=body.force and not board.eligible(scale, rollout.rule),
    )  # fmt: skip


def rollback_policy(session: Session, policy_id: str, *, caller: Caller) -> RolloutEvent:
    policy = get_policy(session, policy_id, caller=caller)
    rollout = session.get(PolicyRollout, policy.id)
    if rollout is None:
        raise Conflict(f"Policy {policy.id} has no promotion to roll back (GET .../history is empty).")
    lock(session, rollout)
    lock(session, policy)
    return rollback(session, rollout, policy, trigger="manual", actor=actor_of(caller))


def event_out(event: RolloutEvent) -> RolloutEventOut:
    return RolloutEventOut(
        id=event.id, kind=event.kind, trigger=event.trigger, actor=event.actor,
        challenger_id=event.challenger_id, from_version=event.from_version, to_version=event.to_version,
        details=event.details,
        previous_learner=None if event.previous_learner is None
        else LearnerSpec.model_validate(event.previous_learner),
        previous_min_probability=event.previous_min_probability or 0.0,  # a policy's is never None
        previous_lower=event.previous_lower,
        created_at=event.created_at,
    )  # fmt: skip


def history(session: Session, policy_id: str, *, caller: Caller) -> RolloutHistoryOut:
    policy = get_policy(session, policy_id, caller=caller)
    return RolloutHistoryOut(policy_id=policy.id, items=[event_out(e) for e in events_of(session, policy.id)])


def rollout_out(rollout: PolicyRollout) -> SafeRolloutOut:
    guard = None
    if rollout.guard_window is not None:
        guard = {"window": rollout.guard_window, "confidence": rollout.guard_confidence}
    return SafeRolloutOut(
        policy_id=rollout.policy_id, rule=rollout.rule,
        confidence=rollout.confidence, reward_range=(rollout.reward_low, rollout.reward_high),
        rollback_guard=guard, guard_armed=rollout.guard_bound is not None,
    )  # fmt: skip


def get_rollout(session: Session, policy_id: str, *, caller: Caller) -> SafeRolloutOut:
    policy = get_policy(session, policy_id, caller=caller)
    return rollout_out(rollout_of(session, policy))


def set_rollout(session: Session, policy_id: str, body: RolloutSettings, *, caller: Caller) -> SafeRolloutOut:
    """A change of range or confidence starts every challenger's scores afresh (their basis changes)."""
    policy = get_policy(session, policy_id, caller=caller)
    rollout = rollout_of(session, policy)
    lock(session, rollout)
    apply_settings(rollout, body)
    return rollout_out(rollout)
