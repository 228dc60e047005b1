"""A Personalizer loop's safe-rollout settings, its rollback guard and its challengers' scores over
time: what a /v1 policy has under `GET`/`PATCH /v1/policies/{id}/safe-rollout` and `GET
.../score-history`, on the loop's challenger routes in Personalizer's camelCase and error JSON.

The settings are /v1's, with its names, validation and meaning (service/rollout/schemas.py's
`RolloutSettings`, applied by service/rollout/service.py's `apply_settings`): `rule`, `confidence`,
`rewardRange`, `rollbackGuard: {window, confidence}`, `removeRollbackGuard`. They are kept in
`loop_rollouts` (migration 0027), one row per loop that has had a challenger or a PATCH; a loop
without one is at the defaults (`lower_vs_upper`, 0.95, the range [0, 1] until a reward leaves it).

The guard is /v1's code (service/rollout/guard.py): armed by a challenger's promotion with the
replaced champion's lower bound (service/personalizer/rollout.py's `install`), it reads the loop's
events after the promotion in the challengers' order (`events_after`), and when a look fires the
workers' chore (service/personalizer/chores.py's `guard_loops`) rolls the loop back (trigger
`guard`, actor `worker`) through the loop's install.
Lock order: the loop's rollout row, then the loop (as a promotion's after its challenger).
"""

from __future__ import annotations

from typing import Any

from pydantic import ConfigDict, model_validator
from pydantic.alias_generators import to_camel

from service.db import iso_z, transaction
from service.personalizer import repository
from service.personalizer.errors import not_found
from service.personalizer.rollout import ensure, locked_rollout, rollout_of
from service.personalizer.service import Personalizer
from service.rollout.interface import (
    LoopRollout,
    apply_settings,
    rows_of,
    segments,
)
from service.rollout.schemas import RolloutSettings


class SafeRolloutContract(RolloutSettings):
    """`PATCH safe-rollout`: /v1's settings in camelCase (`rewardRange`, `rollbackGuard`,
    `removeRollbackGuard`); omitted fields keep their value. Unknown fields are a 400, not ignored
    as Personalizer's own bodies' are: a snake_case name from /v1's docs would otherwise do nothing."""

    model_config = ConfigDict(alias_generator=to_camel, extra="forbid", populate_by_name=False)

    @model_validator(mode="after")
    def _range(self) -> SafeRolloutContract:
        if self.reward_range is not None and not self.reward_range[1] > self.reward_range[0]:
            raise ValueError("rewardRange: high must be above low")
        if self.remove_rollback_guard and self.rollback_guard is not None:
            raise ValueError("give rollbackGuard or removeRollbackGuard, not both")
        return self


def settings_body(rollout: LoopRollout) -> dict[str, Any]:
    guard = None
    if rollout.guard_window is not None:
        guard = {"window": rollout.guard_window, "confidence": rollout.guard_confidence}
    return {
        "rule": rollout.rule,
        "confidence": rollout.confidence,
        "rewardRange": [rollout.reward_low, rollout.reward_high],
        "rollbackGuard": guard,
        "guardArmed": rollout.guard_bound is not None,
    }


def get_settings(loops: Personalizer, owner: str) -> dict[str, Any]:
    loop_id = loops.loop(owner).id
    with transaction(loops.sessions) as session:
        return settings_body(rollout_of(session, loop_id))


def set_settings(loops: Personalizer, owner: str, body: SafeRolloutContract) -> dict[str, Any]:
    """The body validated before anything is written (a 400 changes nothing)."""
    loop_id = loops.loop(owner).id
    with transaction(loops.sessions) as session:
        ensure(session, loop_id)
        rollout = locked_rollout(session, loop_id)
        assert rollout is not None
        apply_settings(rollout, body)
        return settings_body(rollout)


# --- scores over time -----------------------------------------------------------------------------


def _estimate(estimate: float | None, lower: float, upper: float, ess: float, events: int) -> dict[str, Any]:
    return {
        "estimate": estimate, "lower": lower, "upper": upper, "effectiveSampleSize": ess, "events": events
    }  # fmt: skip


def score_history(loops: Personalizer, owner: str, challenger_id: str | None = None) -> dict[str, Any]:
    """`GET score-history`: every challenger of the loop (active or promoted; or the one asked for)
    with its points, oldest first: both sides' estimate and interval at a time on the loop's log."""
    loop = loops.loop(owner)
    with transaction(loops.sessions) as session:
        found = repository.challengers_of(session, loop.id, challenger_id)
        if challenger_id is not None and not found:
            raise not_found(f"There is no challenger {challenger_id!r}.")
        rows = rows_of(session, [c.id for c in found])
        rollout = rollout_of(session, loop.id)
        value = []
        for c in found:
            mine = rows[c.id]
            points = [
                {
                    "logTime": iso_z(r.log_time or r.recorded_at),
                    "loopVersion": r.log_version,
                    "segment": s,
                    "recordedAt": iso_z(r.recorded_at),
                    "estimate": _estimate(r.estimate, r.lower, r.upper, r.effective_sample_size, r.events),
                    "champion": _estimate(
                        r.champion_estimate, r.champion_lower, r.champion_upper, float(r.events), r.events
                    ),
                }
                for r, s in zip(mine, segments(mine), strict=True)
            ]
            value.append(
                {"challengerId": c.id, "name": c.name, "arguments": c.arguments, "status": c.status,
                 "createdAt": iso_z(c.created_at), "points": points}
            )  # fmt: skip
        return {
            "championVersion": loop.version,
            "rewardRange": [rollout.reward_low, rollout.reward_high],
            "value": value,
        }
