"""What the worker processes run beside their jobs: every feature's chores, in one place.

A round of them runs on each worker's chore thread every `PGS_DEFAULT_REWARD_INTERVAL_SECONDS`
(service/queue/worker.py), default rewards first (a closing window is what a client waits for).
One chore serves both APIs, whose rules are the same: a default reward is applied exactly once and
never beside a client's (/v1 `reward IS NULL`, Personalizer `applied_at`); retention deletes only
closed rows and keeps the aggregates. Like service/tasks.py, this is where the features meet;
module-level functions, so that a supervisor can pickle them for the processes it spawns.
"""

from __future__ import annotations

from functools import partial

from sqlalchemy import Engine

from service.chores.runner import Chore, run_all
from service.config import Settings
from service.idempotency.store import prune_expired
from service.personalizer import chores as loops
from service.policies.abandonment import abandon_idle_episodes
from service.policies.defaults import apply_due_defaults
from service.policies.retention import prune_closed_decisions
from service.rollout.chore import guard_champions, learn_and_score
from service.rollout.score_history import ScoreSchedule, prune_score_history


def worker_chores(settings: Settings) -> tuple[Chore, ...]:
    """Every chore, in the order a round runs them, with its batch size and options from `settings`."""
    idle = partial(abandon_idle_episodes, timeout_seconds=settings.episode_timeout_seconds)
    old = partial(prune_closed_decisions, retention_days=settings.decision_retention_days)
    scores = ScoreSchedule(
        settings.rollout_score_every, settings.rollout_score_seconds, settings.rollout_score_points
    )
    learn = partial(learn_and_score, clip=settings.rollout_weight_clip, history=scores)
    scored = partial(prune_score_history, retention_days=settings.rollout_score_retention_days)
    guard = partial(guard_champions, clip=settings.rollout_weight_clip)
    loop_challengers = partial(loops.learn_and_score, clip=settings.rollout_weight_clip, history=scores)
    loop_guard = partial(loops.guard_loops, clip=settings.rollout_weight_clip)
    return (
        Chore(
            "default_rewards",
            settings.default_reward_batch,
            (apply_due_defaults, loops.apply_due_rewards, loops.apply_due_slot_rewards),
        ),
        Chore("rollout", settings.rollout_batch, (learn, guard, loop_challengers, loop_guard)),
        Chore("abandonment", settings.episode_abandon_batch, (idle,)),
        Chore("retention", settings.retention_batch, (old, loops.delete_expired_events, scored)),
        Chore("idempotency_keys", settings.retention_batch, (prune_expired,)),
    )


def run_chores(engine: Engine, settings: Settings) -> int:
    """One round of every chore; the number of rows they handled."""
    return run_all(engine, worker_chores(settings))


WORKER_CHORES = (run_chores,)
"""What `pgs worker` and `pgs serve`'s workers run beside their jobs."""
