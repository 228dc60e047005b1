"""A Personalizer loop's challengers: Personalizer `arguments` strings that are never served, each
learning off-policy from the loop's rank and reward log and scored on it beside the loop, promoted
by hand (`POST challengers/{id}/promote`) or by the workers' chore (service/personalizer/chores.py)
when the loop's `isAutoOptimizationEnabled` is on, through the loop's install
(service/personalizer/rollout.py).

The maths is safe rollout's (service/rollout, reached through service/rollout/interface.py): the
weight ``w = pi / mu`` and the order "weight, scores, update" (offpolicy.py's `observe`), the clip
``C`` (`PGS_ROLLOUT_WEIGHT_CLIP`), the two PrPl-EB confidence sequences (scoring.py, confidence.py),
the rule, confidence and reward range of the loop's rollout settings
(service/personalizer/safe_rollout.py; by default ``lower_vs_upper`` at 0.95, the range [0, 1]
widened by the rewards read until one is declared), and the scores over time (score_history.py).
What is the loop's own is here: a challenger's settings are what `PUT configurations/policy` with
its arguments would make of the loop (bits, interactions, exploration, the learner's `--softmax`,
`--lambda`, `-l`: the one reader, service/personalizer/policy.py), and its policy is the loop's
maths (learning.py) on them: ``pi`` its served probability of the event's chosen action (softmax of
``theta . phi`` over the event's allowed actions, floored by its exploration), ``mu`` the event's
logged probability (1 for an Apprentice or LoggingOnly event, which served the baseline: such events
teach a challenger with ``w = pi`` and are not scored, as /v1's greedy decisions), the update
`learning.learn` with the importance ``min(w, C)``, and the reward the one the loop learned from
(`applied_reward`, a default reward included); and each filled slot of a multi-slot event, as the
loop learns from it (service/personalizer/challenger_slots.py).

**The cursor.** Each challenger reads the loop's events in `(applied_at, event_id)` order after its
cursor, through the index on `applied_at` (no new index on the events, whose writes are the hot
path), up to `SETTLE_SECONDS` before now: `applied_at` is taken inside the transaction that applies
the reward, so a row may commit after a later one; a transaction slower than that between taking
the time and committing is passed over by the challengers (not by the loop). Which events are
passed over depends on commit latency, not on their rewards, so the scores stay what they say over
the events read; on SQLite writers are serialised and nothing is passed over.

Lock order: the challenger, the loop's rollout row, the loop (the reward path locks the event, then
the loop; it never locks a challenger or the rollout row).
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from sqlalchemy.orm import Session

from service.db import iso_z, transaction, utcnow
from service.learners import LearnerSpec, settings_from_json, settings_to_json
from service.personalizer import learning, ranks, repository
from service.personalizer import theta as theta_store
from service.personalizer.challenger_slots import ChallengerDecision, SlotDecision
from service.personalizer.errors import PersonalizerError, bad_request, not_found
from service.personalizer.learning import LoopMaths
from service.personalizer.models import PersonalizerLoop
from service.personalizer.policy import PolicyError, parse_arguments
from service.personalizer.rollout import (
    Champion,
    actor_of,
    ensure,
    event_body,
    install,
    locked_loop,
    locked_rollout,
    rollout_of,
)
from service.personalizer.service import Personalizer
from service.rl import ranking
from service.rl.hashing import SparseRows
from service.rl.policy import BoolArray
from service.rollout.interface import (
    MAX_CHALLENGERS,
    Challenger,
    LoopRollout,
    RolloutEvent,
    Scale,
    Scoreboard,
    latest_event,
    scale_of,
)

SETTLE_SECONDS = 5.0
"""Events applied this long ago are read (the module's docstring says why)."""
INVALID_POLICY = "InvalidPolicyConfiguration"
WORKER = "worker"


class ChallengerContract(BaseModel):
    """`POST challengers`: a name, Personalizer's arguments, and where its theta starts."""

    model_config = ConfigDict(extra="ignore", populate_by_name=True)

    name: str | None = Field(None, min_length=1, max_length=256)
    arguments: str = Field(max_length=1024)
    start: Literal["champion", "zeros"] = Field(
        "champion",
        description="champion: the loop's theta and state where the arguments keep its features and "
        "learner; zeros: theta = 0",
    )


class PromoteContract(BaseModel):
    model_config = ConfigDict(extra="ignore")

    force: bool = Field(False, description="Promote although the rule does not allow it (recorded).")


@dataclass(frozen=True)
class LoopDecision(ChallengerDecision):
    """A learned-from rank event as a challenger reads it."""

    excluded: list[str]

    def allowed(self) -> BoolArray:
        return learning.allowed_of(self.actions, self.excluded)

    def phi(self, maths: LoopMaths) -> SparseRows:
        # Through the caches the event's rank filled, as the loop's own learning reads it.
        return ranks.logged_rows(maths, self.context, self.actions)


Decision = LoopDecision | SlotDecision
"""What a challenger reads: a single-slot rank event, or one slot of a multi-slot one
(service/personalizer/challenger_slots.py)."""


class LoopChallengerModel:
    """A challenger's policy on the loop's events: its theta, learner state and baseline."""

    def __init__(self, settings: dict[str, Any], theta: bytes, state: bytes | None) -> None:
        self.maths = learning.maths_from(settings)
        dimension = 1 << self.maths.bits
        self.theta = theta_store.decode(theta, dimension)
        self.state = theta_store.decode_state(state, dimension) if self.maths.learner.normalized else None
        self.baseline = float(settings["baseline_value"])
        self._rows: tuple[str, Any] | None = None  # the last event's phi: probability, then learn

    def rows(self, decision: Decision) -> Any:
        if self._rows is None or self._rows[0] != decision.event_id:
            self._rows = (decision.event_id, decision.phi(self.maths))
        return self._rows[1]

    def probability(self, decision: Decision) -> float:
        """``pi``: its served probability of the event's chosen action (learning.py's sampling)."""
        allowed = decision.allowed()
        z = ranking.scores(self.theta, self.rows(decision))
        with np.errstate(all="ignore"):
            pi = ranking.served_flat(z, np.array([0, z.shape[0]]), allowed, self.maths.exploration)
        return float(pi[decision.chosen])

    def learn(self, decision: Decision, weight: float) -> bool:
        allowed = decision.allowed()
        floor = ranking.shared_floor(self.maths.exploration, int(allowed.sum()))
        try:
            self.baseline = learning.learn(
                self.maths, self.theta, self.baseline, self.rows(decision), allowed, decision.chosen, floor,
                decision.reward, self.state, importance=weight,
            )  # fmt: skip
        except FloatingPointError:  # as the loop does: not learned from, theta stays finite
            return False
        return True


# --- the API ------------------------------------------------------------------------------------


def _settings(loop: PersonalizerLoop, body: ChallengerContract) -> dict[str, Any]:
    """What `PUT configurations/policy` with these arguments would make of the loop's settings."""
    try:
        parsed = parse_arguments(body.arguments)
    except PolicyError as exc:
        raise PersonalizerError(
            400, INVALID_POLICY, f"Invalid policy configuration: {exc}", "arguments"
        ) from None
    learner = loop.learner
    if parsed.learner:
        current = settings_to_json(settings_from_json(loop.learner))
        learner = settings_to_json(LearnerSpec.model_validate({**current, **parsed.learner}).settings())
    exploration = loop.exploration_percentage
    if parsed.exploration_percentage is not None:
        exploration = parsed.exploration_percentage
    return {
        "bits": parsed.bits, "interactions": parsed.interactions, "learning_rate": loop.learning_rate,
        "objective": loop.objective, "baseline_kind": loop.baseline_kind, "baseline_rate": loop.baseline_rate,
        "baseline_value": loop.baseline_value, "exploration_percentage": exploration,
        "policy_name": body.name, "policy_extra": parsed.extra or None, "learner": learner,
    }  # fmt: skip


def create(loops: Personalizer, owner: str, body: ChallengerContract, *, clip: float) -> dict[str, Any]:
    loop_id = loops.loop(owner).id
    with transaction(loops.sessions) as session:
        ensure(session, loop_id)  # the rollout row its scores and promotion read
        loop = locked_loop(session, loop_id)
        settings = _settings(loop, body)
        active = repository.count_active_challengers(session, loop.id)
        if (active or 0) >= MAX_CHALLENGERS:
            raise bad_request(
                f"The loop has {MAX_CHALLENGERS} challengers, the most it may have; delete one."
            )
        same_features = settings["bits"] == loop.bits and settings["interactions"] == loop.interactions
        same_learner = (settings["learner"] or {}).get("kind") == (loop.learner or {}).get("kind")
        if body.start == "champion" and same_features:
            theta, state = loop.theta, loop.learner_state if same_learner else None
        else:
            theta, state, settings["baseline_value"] = theta_store.encode(np.zeros(1)), None, 0.0
        now = utcnow()
        challenger = Challenger(
            loop_id=loop.id, policy_id=None, name=body.name, arguments=body.arguments, settings=settings,
            learner=settings["learner"] or settings_to_json(learning.ARTICLE_RULE), min_probability=0.0,
            theta=theta, learner_state=state, version=0, auto_promote=False, status="active",
            cursor_time=now, cursor_event="", slot_cursor_time=now, slot_cursor_event="", learned=0, score={},
            created_at=now, updated_at=now,
        )  # fmt: skip
        session.add(challenger)
        session.flush()
        return challenger_body(session, challenger, clip)


def _owned(session: Session, loop_id: str, challenger_id: str, *, lock: bool = False) -> Challenger:
    found = repository.challenger(session, loop_id, challenger_id, lock=lock)
    if found is None:
        raise not_found(f"There is no challenger {challenger_id!r}.")
    return found


def get(loops: Personalizer, owner: str, challenger_id: str, *, clip: float) -> dict[str, Any]:
    loop = loops.loop(owner)
    with transaction(loops.sessions) as session:
        return challenger_body(session, _owned(session, loop.id, challenger_id), clip)


def list_all(loops: Personalizer, owner: str, *, clip: float) -> dict[str, Any]:
    loop = loops.loop(owner)
    with transaction(loops.sessions) as session:
        rows = repository.active_challengers(session, loop.id)
        rollout = rollout_of(session, loop.id)
        return {
            "value": [challenger_body(session, c, clip) for c in rows],
            "rule": rollout.rule,
            "confidence": rollout.confidence,
            "rewardRange": [rollout.reward_low, rollout.reward_high],
            "isAutoOptimizationEnabled": loop.auto_optimization,
            "championVersion": loop.version,
        }


def delete(loops: Personalizer, owner: str, challenger_id: str) -> None:
    loop_id = loops.loop(owner).id
    with transaction(loops.sessions) as session:
        session.delete(_owned(session, loop_id, challenger_id, lock=True))


def promote(
    loops: Personalizer, owner: str, challenger_id: str, body: PromoteContract, *, clip: float
) -> dict[str, Any]:
    """By hand: 400 unless the rule allows it (or `force`, recorded). Lock order: the challenger,
    the loop's rollout row, the loop (as the chore's)."""
    loop_id = loops.loop(owner).id
    with transaction(loops.sessions) as session:
        challenger = _owned(session, loop_id, challenger_id, lock=True)
        ensure(session, loop_id)  # a challenger from before migration 0027 has one; this costs nothing
        rollout = locked_rollout(session, loop_id)
        assert rollout is not None
        loop = locked_loop(session, loop_id)
        if challenger.status != "active":
            raise bad_request(f"Challenger {challenger_id!r} was already promoted.")
        board, scale = scoreboard(session, challenger, rollout, clip)
        eligible = board.eligible(scale, rollout.rule)
        if not eligible and not body.force:
            mine, theirs = board.challenger_summary(scale), board.champion_summary(scale)
            side = "upper" if rollout.rule == "lower_vs_upper" else "lower"
            raise bad_request(
                f"Challenger {challenger_id!r} is not eligible under {rollout.rule}: its lower bound "
                f"{mine['lower']:.6g} (after {board.events} events) is not above the loop's {side} bound "
                f'{theirs[side]:.6g}. Wait for more events or send {{"force": true}} to promote it anyway.'
            )
        event = promote_locked(session, challenger, rollout, loop, board, scale, trigger="manual",
                         actor=actor_of(owner), forced=not eligible)  # fmt: skip
        answer = event_body(event)
    theta_store.CACHE.forget(loop_id)
    return answer


def promote_locked(
    session: Session, challenger: Challenger, rollout: LoopRollout, loop: PersonalizerLoop, board: Scoreboard,
    scale: Scale, *, trigger: str, actor: str, forced: bool,
) -> RolloutEvent:  # fmt: skip
    """Install the challenger (the three rows locked by the caller) and mark it promoted, the guard
    armed with the loop's lower bound over the challenger's events; the event."""
    assert challenger.settings is not None
    mine, theirs = board.challenger_summary(scale), board.champion_summary(scale)
    previous_lower = theirs["lower"] if board.events else None
    details = {
        "source": "challenger", "arguments": challenger.arguments, "rule": rollout.rule,
        "confidence": rollout.confidence, "eligible": board.eligible(scale, rollout.rule), "forced": forced,
        "challenger": mine, "champion": theirs,
        "bound": {"challengerLower": mine["lower"], "championUpper": theirs["upper"],
                  "championLower": theirs["lower"]},
    }  # fmt: skip
    champion = Champion(dict(challenger.settings), challenger.theta, challenger.learner_state)
    event = install(
        session, loop, champion, kind="promotion", trigger=trigger, actor=actor, challenger_id=challenger.id,
        previous_lower=previous_lower, details=details, rollout=rollout,
    )  # fmt: skip
    challenger.status = "promoted"
    challenger.updated_at = event.created_at
    return event


# --- scores ---------------------------------------------------------------------------------------


def basis_of(session: Session, rollout: LoopRollout) -> str:
    """What a board was started against: the loop's newest promotion or rollback, the range and the
    confidence (a new one of any starts every board afresh, as a policy's: service/rollout/log.py)."""
    event = latest_event(session, loop_id=rollout.loop_id)
    low, high = rollout.reward_low, rollout.reward_high
    return f"{event.id if event else '-'}|{low!r}|{high!r}|{rollout.confidence!r}"


def scoreboard(
    session: Session, challenger: Challenger, rollout: LoopRollout, clip: float
) -> tuple[Scoreboard, Scale]:
    """The challenger's board and scale, started afresh if its basis changed since."""
    stored = challenger.score or {}
    if stored.get("basis") != basis_of(session, rollout):
        return Scoreboard.new(rollout.confidence), scale_of(rollout, clip)
    return Scoreboard.from_json(stored["board"]), scale_of(rollout, clip)


def challenger_body(session: Session, challenger: Challenger, clip: float) -> dict[str, Any]:
    """A challenger in Personalizer's camelCase, with its scores and the loop's over the same events."""
    assert challenger.loop_id is not None
    rollout = rollout_of(session, challenger.loop_id)
    board, scale = scoreboard(session, challenger, rollout, clip)
    mine, theirs = board.challenger_summary(scale), board.champion_summary(scale)
    return {
        "id": challenger.id,
        "name": challenger.name,
        "arguments": challenger.arguments,
        "status": challenger.status,
        "version": challenger.version,
        "learned": challenger.learned,
        "estimate": _estimate(mine),
        "champion": _estimate(theirs),
        "eligible": board.eligible(scale, rollout.rule),
        "outOfRange": board.out_of_range,
        "rewardRange": [scale.low, scale.high],
        "createdAt": iso_z(challenger.created_at),
        "updatedAt": iso_z(challenger.updated_at),
    }


def _estimate(summary: dict[str, Any]) -> dict[str, Any]:
    return {
        "estimate": summary["estimate"],
        "lower": summary["lower"],
        "upper": summary["upper"],
        "effectiveSampleSize": summary["effective_sample_size"],
        "events": summary["events"],
    }


# --- the log, as the workers' chores read it (service/personalizer/chores.py) -------------


def events_after(
    session: Session, loop_id: str, cursor: tuple[datetime | None, str | None], until: datetime, limit: int
) -> list[LoopDecision]:
    """At most `limit` learned-from events of the loop after `cursor` in (applied_at, event_id)
    order, applied by `until`."""
    rows = repository.learned_events_after(session, loop_id, cursor, until, limit)
    return [
        LoopDecision(r.event_id, r.applied_at, r.context, r.actions, r.chosen, r.probability, r.learning_mode,
                     float(r.applied_reward), excluded=r.excluded)
        for r in rows
    ]  # fmt: skip
