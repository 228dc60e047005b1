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

Lock order: the loop only (as `configure` and the reward path: service/personalizer/service.py),
`FOR NO KEY UPDATE` on PostgreSQL, so the writer's inserts of rank events go on meanwhile.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from sqlalchemy.orm import Session

from service.db import iso_z, transaction, utcnow
from service.learners import settings_from_json
from service.personalizer import theta as theta_store
from service.personalizer.errors import bad_request
from service.personalizer.models import ANONYMOUS_OWNER, PersonalizerLoop
from service.personalizer.policy import DEFAULT_NAME, render_arguments
from service.personalizer.service import Personalizer, lock_loop
from service.rollout.interface import RolloutEvent, events_of, latest_event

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
    """The loop's whole row (theta and state included), locked: service.py's `lock_loop`."""
    return lock_loop(session, loop_id, arrays=True)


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
) -> RolloutEvent:
    """Make `champion` the loop's (locked by the caller) as a new version, and write the event with
    the replaced champion; both in the caller's transaction. The caller forgets the loop's cached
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
    session.add(event)
    session.flush()
    return event


def rollback(loops: Personalizer, owner: str) -> dict[str, Any]:
    """`POST rollback`: the champion the newest promotion or rollback replaced, back as a new
    version (its event in the answer); 400 when the loop has none (nothing changes)."""
    loop_id = loops.loop(owner).id
    with transaction(loops.sessions) as session:
        loop = locked_loop(session, loop_id)
        newest = latest_event(session, loop_id=loop_id)
        if newest is None or newest.previous_settings is None:
            raise bad_request("The loop has no promotion to roll back (GET history is empty).")
        restored = Champion(newest.previous_settings, newest.previous_theta, newest.previous_learner_state)
        event = install(
            session, loop, restored, kind="rollback", trigger="manual", actor=actor_of(owner),
            details={"restored": newest.id, "restoredVersion": newest.from_version},
        )  # fmt: skip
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
