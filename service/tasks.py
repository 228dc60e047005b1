"""The task of `pgs worker` and `pgs serve`'s workers: each job runs the task of its kind.

The queue hands a worker one `Task` and knows no kinds; this module is where the packages that
queue jobs meet: training (service/jobs/task.py) and offline evaluation
(service/evaluation/task.py). Module-level functions, so a supervisor can pickle the task for the
processes it spawns.
"""

from __future__ import annotations

from sqlalchemy import Connection

from service.evaluation.task import EVALUATION
from service.idempotency.store import idempotency_chore
from service.jobs.task import TRAINING
from service.personalizer.defaults import personalizer_rewards_chore
from service.policies.abandonment import abandonment_chore
from service.policies.defaults import default_rewards_chore
from service.policies.retention import retention_chore
from service.queue.models import JobKind
from service.queue.worker import Execution, Task

BY_KIND: dict[str, Task] = {JobKind.TRAINING.value: TRAINING, JobKind.EVALUATION.value: EVALUATION}


def run_by_kind(execution: Execution) -> None:
    task = BY_KIND.get(execution.claimed.kind)
    if task is None:  # a newer service queued it: fail the attempt (retried, then failed), say why
        raise RuntimeError(f"this worker cannot run jobs of kind {execution.claimed.kind!r}")
    task.run(execution)


def end_any(conn: Connection, job_id: str, policy_id: str) -> None:
    """Every kind's end: each is conditional on its own rows (a training job gives its policy back
    only where `policies.training_job_id` is this job), so running all of them is exact."""
    for task in BY_KIND.values():
        task.on_end(conn, job_id, policy_id)


WORKER_TASK = Task(run=run_by_kind, on_end=end_any)
"""What `pgs worker` runs: training and evaluation jobs."""


WORKER_CHORES = (
    default_rewards_chore,
    abandonment_chore,
    retention_chore,
    idempotency_chore,
    personalizer_rewards_chore,
)
"""What `pgs worker` and `pgs serve`'s workers run beside their jobs (here, where the features meet:
service.policies.defaults listed them before the Personalizer's rank path used the policies' writer,
and service.policies importing service.personalizer made a cycle)."""
