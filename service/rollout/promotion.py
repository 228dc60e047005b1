"""Promotion and rollback: one transaction each, shared by the API (manual) and the chore (auto,
guard). Lock order, everywhere: the challenger, then the policy's rollout row, then the policy (the
writer locks only the policy), so the API, the chore and the writer never wait in a cycle.

A promotion makes the challenger's learner, floor, theta and learner state, its baseline and
reward model with their state (b, W), and its article-rule learning rate, the champion's, as a new
version of the policy, and writes the audit event with the champion it replaced (all of these); a
rollback puts back the champion the newest event replaced (writing, in turn, the one it replaces).
Either commits whole or not at all: the policy row, the challenger's status, the rollout's guard
and the event are written in the caller's one transaction.
"""

from __future__ import annotations

from typing import Any

from sqlalchemy.orm import Session

from service.db import utcnow
from service.errors import Conflict
from service.policies.interface import Policy
from service.policies.schemas import BaselineOut, RewardModelSpec
from service.rollout.guard import arm, disarm
from service.rollout.log import Cursor, latest_event, latest_reward, scale_of
from service.rollout.models import Challenger, PolicyRollout, RolloutEvent
from service.rollout.scoring import Scoreboard


def board_of(challenger: Challenger, basis: str, confidence: float) -> Scoreboard:
    """The challenger's scoreboard, or a fresh one if it was started against another basis."""
    stored = challenger.score or {}
    if stored.get("basis") != basis:
        return Scoreboard.new(confidence)
    return Scoreboard.from_json(stored["board"])


def store_board(challenger: Challenger, basis: str, board: Scoreboard) -> None:
    challenger.score = {"basis": basis, "board": board.to_json()}


def lock(session: Session, row: Any) -> None:
    """Re-read `row` locked (PostgreSQL; SQLite's BEGIN IMMEDIATE already holds the database)."""
    if session.get_bind().dialect.name == "postgresql":
        session.refresh(row, with_for_update=True)


def _unlocked_champion(policy: Policy) -> None:
    if policy.training_job_id is not None:
        raise Conflict(
            f"Policy {policy.id} is being trained by job {policy.training_job_id}; its champion cannot "
            "change until the job ends."
        )


CONTROL_VARIATES = (
    "baseline_kind", "baseline_rate", "baseline_value",
    "reward_model_kind", "reward_model_rate", "reward_model_step", "reward_model_weights",
)  # fmt: skip
"""The article rule's baseline and reward model and their state: a challenger's columns as the
policy's (service/rollout/models.py)."""


def control_of(row: Challenger | Policy) -> dict[str, Any]:
    """A challenger's or policy's baseline and reward model, as the columns both have."""
    return {name: getattr(row, name) for name in CONTROL_VARIATES}


def _restored_control(event: RolloutEvent) -> dict[str, Any] | None:
    """The baseline and reward model an event replaced; None for an event from before migration
    0029, which did not keep them (its rollback leaves the policy's as they are, as it did)."""
    baseline, model = event.previous_baseline, event.previous_reward_model
    if baseline is None or model is None:
        return None
    return {
        "baseline_kind": baseline["kind"], "baseline_rate": baseline["rate"],
        "baseline_value": baseline["value"], "reward_model_kind": model["kind"],
        "reward_model_rate": model["rate"], "reward_model_step": model["step"],
        "reward_model_weights": event.previous_reward_model_weights,
    }  # fmt: skip


def _snapshot(policy: Policy, lower: float | None) -> dict[str, Any]:
    return {
        "previous_learner": policy.learner,
        "previous_min_probability": policy.min_probability,
        "previous_theta": policy.theta,
        "previous_learner_state": policy.learner_state,
        "previous_baseline": BaselineOut.of(policy).model_dump(),  # {kind, rate, value}
        "previous_reward_model": RewardModelSpec.of(policy).model_dump(),  # {kind, rate, step}
        "previous_reward_model_weights": policy.reward_model_weights,
        "previous_learning_rate": policy.learning_rate,
        "previous_lower": lower,
    }  # fmt: skip


def _install(
    policy: Policy,
    learner: Any,
    min_probability: float,
    theta: bytes,
    learner_state: bytes | None,
    control: dict[str, Any] | None,
    learning_rate: float | None,
    lower: float | None,
) -> tuple[dict[str, Any], int]:
    """Make these the champion's settings and arrays (`control`: its baseline and reward model and
    their state; `learning_rate`: the article rule's alpha; None: the policy's are kept), as a new
    version: the replaced champion's snapshot (what a rollback restores) and the version it had."""
    snapshot, from_version = _snapshot(policy, lower), policy.version
    policy.learner, policy.min_probability = learner, min_probability
    policy.theta, policy.learner_state = theta, learner_state
    for name, value in (control or {}).items():
        setattr(policy, name, value)
    if learning_rate is not None:
        policy.learning_rate = learning_rate
    policy.version += 1
    policy.updated_at = utcnow()
    return snapshot, from_version


def _arm_guard(rollout: PolicyRollout, bound: float | None, start: Cursor) -> None:
    """After a promotion: watch the new champion from now on against the old one's lower bound."""
    arm(rollout, bound)
    rollout.guard_cursor_version, rollout.guard_cursor_id = start


def promote(
    session: Session,
    challenger: Challenger,
    rollout: PolicyRollout,
    policy: Policy,
    board: Scoreboard,
    *,
    clip: float,
    trigger: str,
    actor: str,
    forced: bool = False,
) -> RolloutEvent:
    """Make `challenger` the champion of `policy` (all three rows locked by the caller, in the
    module's order); the event written."""
    _unlocked_champion(policy)
    if challenger.status != "active":
        raise Conflict(f"Challenger {challenger.id} was already promoted.")
    scale = scale_of(rollout, clip)
    challenger_estimate, champion_estimate = board.challenger_summary(scale), board.champion_summary(scale)
    previous_lower = champion_estimate["lower"] if board.events else None
    snapshot, from_version = _install(
        policy, challenger.learner, challenger.min_probability, challenger.theta, challenger.learner_state,
        control_of(challenger), challenger.learning_rate, previous_lower,
    )  # fmt: skip
    challenger.status = "promoted"
    challenger.updated_at = policy.updated_at
    _arm_guard(rollout, previous_lower, latest_reward(session, policy.id))
    event = RolloutEvent(
        policy_id=policy.id,
        kind="promotion",
        trigger=trigger,
        actor=actor,
        challenger_id=challenger.id,
        from_version=from_version,
        to_version=policy.version,
        details={
            "rule": rollout.rule,
            "confidence": rollout.confidence,
            "eligible": board.eligible(scale, rollout.rule),
            "forced": forced,
            "challenger": challenger_estimate,
            "champion": champion_estimate,
            "bound": {
                "challenger_lower": challenger_estimate["lower"],
                "champion_upper": champion_estimate["upper"],
                "champion_lower": champion_estimate["lower"],
            },
            "learner": challenger.learner,
            "min_probability": challenger.min_probability,
            "learning_rate": challenger.learning_rate,
        },
        created_at=policy.updated_at,
        **snapshot,
    )
    session.add(event)
    session.flush()
    return event


def rollback(
    session: Session,
    rollout: PolicyRollout,
    policy: Policy,
    *,
    trigger: str,
    actor: str,
    details: dict[str, Any] | None = None,
) -> RolloutEvent:
    """Put back the champion the newest promotion or rollback replaced, as a new version (rows
    locked by the caller: the rollout, then the policy); 409 if there is none."""
    _unlocked_champion(policy)
    newest = latest_event(session, policy.id)  # a policy's: its floor is never None (a loop's is)
    if newest is None:
        raise Conflict(f"Policy {policy.id} has no promotion to roll back (GET .../history is empty).")
    snapshot, from_version = _install(
        policy, newest.previous_learner, newest.previous_min_probability or 0.0, newest.previous_theta,
        newest.previous_learner_state, _restored_control(newest), newest.previous_learning_rate, None,
    )  # fmt: skip
    disarm(rollout)
    event = RolloutEvent(
        policy_id=policy.id,
        kind="rollback",
        trigger=trigger,
        actor=actor,
        challenger_id=None,
        from_version=from_version,
        to_version=policy.version,
        details={"restored": newest.id, "restored_version": newest.from_version, **(details or {})},
        created_at=policy.updated_at,
        **snapshot,
    )
    session.add(event)
    session.flush()
    return event
