"""Safe rollout for a Personalizer loop: a new champion installed as a new version with the audit
event of service/rollout (its table, `rollout_events`, holds a loop's events beside a policy's:
migration 0026), a rollback that puts back what the newest event replaced, and the history.

What a loop's champion is: its learning settings (`SETTINGS`: bits, interactions, the article
rule's learning rate, objective and baseline, the learner, the exploration, the policy's name
and kept flags) and its model (theta and the learner's state, the loop's sparse blobs). An
install (`install`) writes, in the caller's one transaction with the loop locked, the new
settings and model, the loop's version + 1, and the event with a snapshot of the replaced ones;
a rollback installs that snapshot the same way (and so writes its own event: a second rollback
undoes the first). A crash before COMMIT leaves all of it undone
(tests/personalizer/test_rollout.py). Who installs: applyFromEvaluation
(service/personalizer/apply_evaluation.py) and a challenger's promotion, by hand or by the chore
(service/personalizer/challengers.py); the event's `trigger` and `actor` say who and how.

Lock order: the loop's rollout row (`loop_rollouts`, when the caller changes the guard), then the
loop (as `configure` and the reward path: service/personalizer/service.py), `FOR NO KEY UPDATE` on
PostgreSQL, so the writer's inserts of rank events go on meanwhile.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from sqlalchemy.orm import Session

from service.db import iso_z, transaction, utcnow
from service.learners import settings_from_json
from service.personalizer import repository
from service.personalizer import theta as theta_store
from service.personalizer.errors import bad_request
from service.personalizer.models import ANONYMOUS_OWNER, PersonalizerLoop
from service.personalizer.policy import DEFAULT_NAME, render_arguments
from service.personalizer.service import Personalizer
from service.rollout.interface import LoopRollout, RolloutEvent, arm, disarm, events_of, latest_event

SETTINGS = (
    "bits", "interactions", "learning_rate", "objective", "baseline_kind", "baseline_rate",
    "baseline_value", "exploration_percentage", "policy_name", "policy_extra", "learner",
)  # fmt: skip
"""The loop's columns that make its champion besides theta and the learner's state (the reward
settings, learning mode and retention are the service configuration's, not the champion's)."""


@dataclass(frozen=True)
class Champion:
    """What an install makes the loop's: settings (names of SETTINGS; those absent stay) and model."""

    settings: dict[str, Any]
    theta: bytes
    learner_state: bytes | None


def actor_of(owner: str) -> str:
    """The audit log's actor of a loop's caller: its API key, as /v1's events name it."""
    return "anonymous" if owner == ANONYMOUS_OWNER else f"key:{owner}"


def locked_loop(session: Session, loop_id: str) -> PersonalizerLoop:
    """The loop's whole row (theta and state included), locked: repository.py's `lock_loop`."""
    return repository.lock_loop(session, loop_id, arrays=True)


ROLLOUT_DEFAULTS: dict[str, Any] = {
    "rule": "lower_vs_upper", "confidence": 0.95, "reward_low": 0.0, "reward_high": 1.0,
    "reward_range_declared": False, "guard_windows": 0,
}  # fmt: skip
"""A loop's rollout row (service/personalizer/safe_rollout.py) until it has one: the settings every
loop had before they could be changed."""


def rollout_of(session: Session, loop_id: str) -> LoopRollout:
    """The loop's rollout row, or its defaults (not stored) when it has none."""
    found = repository.rollout_row(session, loop_id)
    return found or LoopRollout(loop_id=loop_id, updated_at=utcnow(), **ROLLOUT_DEFAULTS)


def ensure(session: Session, loop_id: str) -> None:
    """Make the loop's rollout row at the defaults unless it has one: an INSERT that does nothing on
    a conflict, so two requests or workers making it at once never collide."""
    repository.insert_rollout_row(session, {"loop_id": loop_id, "updated_at": utcnow(), **ROLLOUT_DEFAULTS})


def locked_rollout(session: Session, loop_id: str) -> LoopRollout | None:
    """The loop's rollout row read afresh and locked (None: it has none), before the loop's lock."""
    return repository.lock_rollout_row(session, loop_id)


def install(
    session: Session,
    loop: PersonalizerLoop,
    champion: Champion,
    *,
    kind: str,
    trigger: str,
    actor: str,
    details: dict[str, Any],
    challenger_id: str | None = None,
    previous_lower: float | None = None,
    rollout: LoopRollout | None = None,
) -> RolloutEvent:
    """Make `champion` the loop's (locked by the caller) as a new version, and write the event with
    the replaced champion; both in the caller's transaction. The guard (`rollout`, the loop's
    rollout row, locked before the loop) is armed by a promotion with `previous_lower`, watching the
    events applied from now on, and disarmed by a rollback. The caller forgets the loop's cached
    theta after the commit (service/personalizer/theta.py's CACHE: it is keyed by version anyway)."""
    replaced = {name: getattr(loop, name) for name in SETTINGS}
    previous_theta, previous_state, from_version = loop.theta, loop.learner_state, loop.version
    for name, value in champion.settings.items():
        if name not in SETTINGS:
            raise ValueError(f"{name} is not a champion's setting")
        setattr(loop, name, value)
    loop.theta, loop.learner_state = champion.theta, champion.learner_state
    loop.version += 1
    now = utcnow()
    loop.model_created_at = loop.configured_at = now
    event = RolloutEvent(
        loop_id=loop.id, policy_id=None, kind=kind, trigger=trigger, actor=actor, challenger_id=challenger_id,
        from_version=from_version, to_version=loop.version, details=details, previous_learner=None,
        previous_min_probability=None, previous_settings=replaced, previous_theta=previous_theta,
        previous_learner_state=previous_state, previous_lower=previous_lower, created_at=now,
    )  # fmt: skip
    if rollout is not None and kind == "promotion":
        arm(rollout, previous_lower)
        rollout.guard_cursor_time, rollout.guard_cursor_event = now, ""
        rollout.guard_slot_cursor_time, rollout.guard_slot_cursor_event = now, ""
    elif rollout is not None:
        disarm(rollout)
    session.add(event)
    session.flush()
    return event


def restore(
    session: Session,
    loop: PersonalizerLoop,
    rollout: LoopRollout | None,
    *,
    trigger: str,
    actor: str,
    details: dict[str, Any] | None = None,
) -> RolloutEvent:
    """Install what the newest promotion or rollback replaced (the loop and its rollout row locked by
    the caller, the row first), as a new version with its own event; 400 when there is none."""
    newest = latest_event(session, loop_id=loop.id)
    if newest is None or newest.previous_settings is None:
        raise bad_request("The loop has no promotion to roll back (GET history is empty).")
    restored = Champion(newest.previous_settings, newest.previous_theta, newest.previous_learner_state)
    return install(
        session, loop, restored, kind="rollback", trigger=trigger, actor=actor, rollout=rollout,
        details={"restored": newest.id, "restoredVersion": newest.from_version, **(details or {})},
    )  # fmt: skip


def rollback(loops: Personalizer, owner: str) -> dict[str, Any]:
    """`POST rollback`: the champion the newest promotion or rollback replaced, back as a new
    version (its event in the answer); 400 when the loop has none (nothing changes)."""
    loop_id = loops.loop(owner).id
    with transaction(loops.sessions) as session:
        rollout = locked_rollout(session, loop_id)
        loop = locked_loop(session, loop_id)
        event = restore(session, loop, rollout, trigger="manual", actor=actor_of(owner))
        body = event_body(event)
    theta_store.CACHE.forget(loop_id)
    return body


def history(loops: Personalizer, owner: str) -> dict[str, Any]:
    """`GET history`: the loop's promotions and rollbacks, newest first."""
    loop_id = loops.loop(owner).id
    with transaction(loops.sessions) as session:
        return {"value": [event_body(e) for e in events_of(session, loop_id=loop_id)]}


def _policy_of(settings: dict[str, Any]) -> dict[str, str]:
    """Personalizer's `{name, arguments}` of a champion's settings (as `configurations/policy`)."""
    arguments = render_arguments(
        bits=settings["bits"],
        interactions=[list(p) for p in settings["interactions"]],
        exploration_percentage=settings["exploration_percentage"],
        extra=settings["policy_extra"],
        learner=settings_from_json(settings["learner"]),
    )
    return {"name": settings["policy_name"] or DEFAULT_NAME, "arguments": arguments}


def event_body(event: RolloutEvent) -> dict[str, Any]:
    """An audit event in Personalizer's camelCase: who, when, the versions, the details (an
    evaluation's estimates, or what a rollback restored) and the replaced champion's policy."""
    return {
        "id": event.id,
        "kind": event.kind,
        "trigger": event.trigger,
        "actor": event.actor,
        "challengerId": event.challenger_id,
        "fromVersion": event.from_version,
        "toVersion": event.to_version,
        "createdAt": iso_z(event.created_at),
        "details": event.details,
        "previousPolicy": None if event.previous_settings is None else _policy_of(event.previous_settings),
    }
