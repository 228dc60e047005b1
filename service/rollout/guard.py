"""The rollback guard, for a /v1 policy's champion and a Personalizer loop's alike: after a
promotion it watches the new champion's sampled rewards in tumbling windows of `window` events;
each full window is one look, a PrPl-EB sequence over that window at the guard's confidence
(service/rollout/confidence.py), and a look whose upper bound is below the previous champion's
lower bound says: roll back. docs/rollout.md ("Rollback and the guard") says what a look's error is.

Only the looking is here; each owner reads its own log (the reward log's order for a policy, the
loop's `(applied_at, event_id)` for a loop), keeps its cursor, and rolls back through its own
install (service/rollout/promotion.py, service/personalizer/rollout.py).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, Protocol, TypeVar

from service.db import utcnow
from service.rollout.confidence import ConfidenceSequence
from service.rollout.models import RolloutColumns
from service.rollout.scoring import Scale

C = TypeVar("C")


class Rewarded(Protocol):
    """What the guard reads of a logged decision or rank event."""

    @property
    def sampled(self) -> bool: ...

    @property
    def reward(self) -> float: ...


def arm(rollout: RolloutColumns, bound: float | None) -> None:
    """After a promotion: watch the new champion against the old one's lower bound `bound` (None, or
    no guard set: disarmed). The caller starts the guard's cursor at the log's end."""
    rollout.guard_bound = bound if rollout.guard_window is not None else None
    rollout.guard_score = None
    rollout.guard_windows = 0
    rollout.updated_at = utcnow()


def disarm(rollout: RolloutColumns) -> None:
    """After a rollback: the restored champion has no predecessor to be compared with."""
    rollout.guard_bound = None
    rollout.guard_score = None
    rollout.updated_at = utcnow()


def watch(
    rollout: RolloutColumns,
    scale: Scale,
    rows: Sequence[tuple[Rewarded, C]],
    advance: Callable[[C], None],
) -> dict[str, Any] | None:
    """Feed the armed guard `rows` (each with its cursor, passed to `advance` as it is read), one
    look per full window; the details of the rollback if a look fires (the rows after it stay
    unread), else None. The current window is kept in the rollout (a rollback's `disarm` clears it)."""
    assert rollout.guard_bound is not None and rollout.guard_window is not None
    alpha = 1.0 - (rollout.guard_confidence or rollout.confidence)
    stored = rollout.guard_score
    window = ConfidenceSequence.from_json(stored) if stored else ConfidenceSequence(alpha)
    fired: dict[str, Any] | None = None
    for decision, cursor in rows:
        advance(cursor)
        if not decision.sampled:
            continue
        window.add(scale.champion_term(decision.reward))
        if window.t < rollout.guard_window:
            continue
        rollout.guard_windows += 1
        lower, upper = (scale.champion_value(b) for b in window.bounds())
        if upper < rollout.guard_bound:
            fired = {
                "window": rollout.guard_window,
                "windows_looked_at": rollout.guard_windows,
                "window_estimate": scale.champion_value(window.mean or 0.0),
                "window_lower": lower,
                "window_upper": upper,
                "previous_champion_lower": rollout.guard_bound,
            }
            break
        window = ConfidenceSequence(alpha)
    rollout.guard_score = window.to_json()
    rollout.updated_at = utcnow()
    return fired
