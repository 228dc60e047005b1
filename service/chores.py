"""What the worker processes run beside their jobs: every feature's chores, in one place.

A chore is `chore(engine, settings) -> int`, run by each worker's chore thread in this order, then
again after `PGS_DEFAULT_REWARD_INTERVAL_SECONDS` (service/queue/worker.py). Module-level
functions, so a supervisor can pickle them for the processes it spawns. Like service/tasks.py,
this is where the features meet, so that none of them imports another for it.
"""

from __future__ import annotations

from service.idempotency.store import idempotency_chore
from service.personalizer.defaults import personalizer_rewards_chore
from service.personalizer.logs import personalizer_retention_chore
from service.policies.abandonment import abandonment_chore
from service.policies.defaults import default_rewards_chore
from service.policies.retention import retention_chore

WORKER_CHORES = (
    default_rewards_chore,
    abandonment_chore,
    retention_chore,
    idempotency_chore,
    personalizer_rewards_chore,
    personalizer_retention_chore,
)
"""What `pgs worker` and `pgs serve`'s workers run beside their jobs."""
