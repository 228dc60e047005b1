"""The training task: what a worker runs for a claimed job.

It resumes from the job's checkpoint (or starts from the seed), trains epoch by epoch, and
at least every `checkpoint_interval` seconds writes, in ONE transaction under the lease: the
new history points, theta into the job's policy, the trainer state into `jobs.checkpoint`,
the progress figures, and the renewed lease. The last checkpoint and the job's end are one
transaction too, so a job that succeeded has all its history and its final theta; that
transaction is the execution's `final_transaction`, which also claims the worker's next job.
"""

from __future__ import annotations

import logging
import time
from typing import Any

import numpy as np
from sqlalchemy import Connection

from service.db import utcnow
from service.jobs import repository as repo
from service.queue import finish
from service.queue.lease import LeaseLost
from service.queue.models import JobStatus
from service.queue.worker import Execution, Task
from service.rl.reinforce import DivergenceError, EpochRecord, Trainer, TrainingConfig

log = logging.getLogger("service.task")  # its lines carry the job's id (service.observability.context)


class _Progress:
    """Epochs trained since the last checkpoint, and the training time so far."""

    def __init__(self, execution: Execution, trainer: Trainer) -> None:
        self.execution = execution
        self.trainer = trainer
        self.pending: list[EpochRecord] = []
        self.elapsed = execution.claimed.elapsed_seconds
        self._mark = time.monotonic()
        self.last_write = self._mark

    def values(self) -> dict[str, Any]:
        now = time.monotonic()
        self.elapsed += now - self._mark
        self._mark = now
        t = self.trainer
        return {
            "checkpoint": t.state_dict(),
            "progress_epoch": t.epoch,
            "mean_return_10": float(np.mean(t.recent_returns)) if t.recent_returns else None,
            "elapsed_seconds": self.elapsed,
            "checkpointed_at": utcnow(),
        }

    def write_points(self, conn: Connection) -> None:
        """History and theta; after the lease-conditional update of the same transaction, which
        raises LeaseLost (and rolls everything back) when the job is no longer ours."""
        lease = self.execution.lease
        repo.insert_history(conn, lease.job_id, self.pending)
        repo.write_theta(conn, self.execution.claimed.policy_id, self.trainer.theta)
        self.pending = []
        self.last_write = time.monotonic()


def _trainer(execution: Execution, config: TrainingConfig) -> Trainer:
    claimed = execution.claimed
    if claimed.checkpoint is not None:
        return Trainer.from_state_dict(config, claimed.checkpoint)
    theta = None
    if claimed.from_policy_id is not None:
        # The job's policy was created holding a copy of the source's theta; it is locked since.
        with execution.transaction() as conn:
            theta = repo.read_theta(conn, claimed.policy_id)
    return Trainer(config, seed=claimed.seed, theta=theta)


def run_training(execution: Execution) -> None:
    config = TrainingConfig.from_dict(execution.claimed.config)
    trainer = _trainer(execution, config)
    progress = _Progress(execution, trainer)
    lease = execution.lease
    interval = execution.settings.checkpoint_interval
    log.info(
        "job started: attempt %d, epoch %d of %d, %s",
        lease.attempt, trainer.epoch, config.epochs, config.environment,
        extra={"attempt": lease.attempt, "epoch": trainer.epoch, "epochs": config.epochs},
    )  # fmt: skip
    try:
        while trainer.epoch < config.epochs:
            reason = execution.stop_reason()
            if reason == "lost":
                raise LeaseLost(f"job {lease.job_id}: the heartbeat found the lease gone")
            if reason == "shutdown":
                with execution.transaction() as conn:
                    finish.release(conn, lease, values=progress.values())
                    progress.write_points(conn)
                log.info("job handed back at epoch %d (shutdown)", trainer.epoch)
                return
            if reason == "cancel":
                with execution.final_transaction() as conn:
                    execution.end(conn, JobStatus.CANCELLED, values=progress.values())
                    progress.write_points(conn)
                log.info("job cancelled at epoch %d", trainer.epoch)
                return
            progress.pending.append(trainer.step())
            if time.monotonic() - progress.last_write >= interval:
                with execution.transaction() as conn:
                    execution.renew(conn, progress.values())
                    progress.write_points(conn)
    except DivergenceError as exc:
        # theta is still the last finite one: the failed step left it unchanged.
        with execution.final_transaction() as conn:
            execution.end(conn, JobStatus.FAILED, values={**progress.values(), "error": str(exc)})
            progress.write_points(conn)
        log.warning("job failed: %s", exc)
        return
    with execution.final_transaction() as conn:
        values = progress.values()
        execution.end(conn, JobStatus.SUCCEEDED, values=values)
        progress.write_points(conn)
    log.info(
        "job succeeded: %d epochs in %.2f s of training, mean return of the last 10 epochs %.1f",
        trainer.epoch, values["elapsed_seconds"], values["mean_return_10"] or 0.0,
        extra={"epochs": trainer.epoch, "elapsed_seconds": values["elapsed_seconds"]},
    )  # fmt: skip


TRAINING = Task(run=run_training, on_end=repo.release_policy)
"""What `pgs worker` runs: training, and the job's policy given back when the job ends."""
