"""The training task: what a worker runs for a claimed job.

It resumes from the job's checkpoint (or starts from the seed), trains epoch by epoch, and
at least every `checkpoint_interval` seconds writes, in ONE transaction under the lease: the
new history points, theta into the job's policy, the trainer state into `jobs.checkpoint`,
the progress figures, and the renewed lease. The last checkpoint and the job's end are one
transaction too, so a job that succeeded has all its history and its final theta; that
transaction is the execution's `final_transaction`, which also claims the worker's next job.

The database away (stopped, restarting) is not the job's failure. A checkpoint that cannot be
written is tried again an interval later while training goes on; the job's last write (its end,
or its hand-back at shutdown) is tried again every poll interval. Both only while the lease lasts:
once it could not be renewed for its whole length, the task stops (`LeaseLost`), and the job,
claimed again after the outage, resumes from its last checkpoint. A COMMIT whose connection was
lost may have been applied: the next checkpoint then skips the history points already written.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from contextlib import AbstractContextManager
from typing import Any

import numpy as np
from sqlalchemy import Connection

from service.db import utcnow
from service.jobs import repository as repo
from service.policies import interface as policies
from service.queue import finish
from service.queue.lease import LeaseLost
from service.queue.models import JobStatus
from service.queue.worker import Execution, Task, transient
from service.rl.reinforce import DivergenceError, EpochRecord, Trainer, TrainingConfig

log = logging.getLogger("service.task")  # its lines carry the job's id (service.observability.context)


class _Progress:
    """Epochs trained since the last checkpoint, and the training time so far."""

    def __init__(self, execution: Execution, trainer: Trainer, training: Any) -> None:
        self.execution = execution
        self.trainer = trainer
        self.policy_id: str = training.policy_id
        self.pending: list[EpochRecord] = []
        self.elapsed = float(training.elapsed_seconds)
        self.figures: dict[str, Any] = {}
        self._mark = time.monotonic()
        self.last_write = self._mark
        self.unconfirmed = False  # a write of the points raised: it may have committed all the same

    def values(self) -> dict[str, Any]:
        """The queue's values of a checkpoint (the trainer's state); the training's own figures
        (progress, mean return, time) are taken at the same moment and written by write_points."""
        now = time.monotonic()
        self.elapsed += now - self._mark
        self._mark = now
        t = self.trainer
        self.figures = {
            "progress_epoch": t.epoch,
            "mean_return_10": float(np.mean(t.recent_returns)) if t.recent_returns else None,
            "elapsed_seconds": self.elapsed,
            "checkpointed_at": utcnow(),
        }
        return {"checkpoint": t.state_dict()}

    def write_points(self, conn: Connection) -> None:
        """History and theta; after the lease-conditional update of the same transaction, which
        raises LeaseLost (and rolls everything back) when the job is no longer ours. The points
        stay pending until the transaction has committed (`written`)."""
        lease = self.execution.lease
        if self.unconfirmed:  # the last write's COMMIT may have gone through before its error
            done = repo.last_history_epoch(conn, lease.job_id)
            self.pending = [r for r in self.pending if r.epoch > done]
        repo.insert_history(conn, lease.job_id, self.pending)
        policies.write_theta(conn, self.policy_id, self.trainer.theta)
        repo.write_progress(conn, lease.job_id, self.figures)

    def written(self, started: float) -> None:
        """The transaction begun at `started` that wrote the points (and renewed the lease) committed."""
        self.pending = []
        self.unconfirmed = False
        self.last_write = time.monotonic()
        self.execution.renewed(started)

    def failed(self, exc: Exception) -> None:
        """A write met the database away: try again later, while the lease lasts."""
        self.unconfirmed = True
        self.last_write = time.monotonic()
        self.execution.renewal_failed(exc)
        log.warning("checkpoint at epoch %d not written (%s); trying again", self.trainer.epoch, exc)


def _checkpoint(execution: Execution, progress: _Progress) -> None:
    """The points so far, theta, the trainer's state and a renewed lease, in one transaction; with
    the database away, training goes on and the next interval tries again."""
    started = time.monotonic()
    try:
        with execution.transaction() as conn:
            execution.renew(conn, progress.values())
            progress.write_points(conn)
    except Exception as exc:
        if not transient(exc):
            raise
        progress.failed(exc)
        return
    progress.written(started)


def _last_write(
    progress: _Progress,
    transaction: Callable[[], AbstractContextManager[Connection]],
    write: Callable[[Connection], None],
) -> None:
    """The task's last write (`write` in `transaction()`), tried again every poll interval while
    the database is away, until the lease runs out unrenewed: then LeaseLost, and the job is
    resumed from its last checkpoint by whoever claims it next."""
    execution = progress.execution
    while True:
        started = time.monotonic()
        try:
            with transaction() as conn:
                write(conn)
        except Exception as exc:
            if not transient(exc):
                raise
            progress.failed(exc)
            if execution.stop_reason() == "lost":
                raise LeaseLost(
                    f"job {execution.lease.job_id}: the lease ran out with the database away"
                ) from exc
            time.sleep(execution.settings.poll_interval)
            continue
        progress.written(started)
        return


def _trainer(execution: Execution, config: TrainingConfig) -> tuple[Trainer, Any]:
    """The trainer (from the checkpoint, or new from the seed) and the job's training row."""
    claimed = execution.claimed
    with execution.transaction() as conn:
        training = repo.read_training(conn, claimed.lease.job_id)
        # The job's policy was created holding a copy of the source's theta; it is locked since.
        fresh = claimed.checkpoint is None and training.from_policy_id is not None
        theta = policies.read_theta(conn, training.policy_id) if fresh else None
    if claimed.checkpoint is not None:
        return Trainer.from_state_dict(config, claimed.checkpoint), training
    return Trainer(config, seed=int(training.seed), theta=theta), training


def run_training(execution: Execution) -> None:
    config = TrainingConfig.from_dict(execution.claimed.payload)
    trainer, training = _trainer(execution, config)
    progress = _Progress(execution, trainer, training)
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

                def hand_back(conn: Connection) -> None:
                    finish.release(conn, lease, values=progress.values())
                    progress.write_points(conn)

                _last_write(progress, execution.transaction, hand_back)
                log.info("job handed back at epoch %d (shutdown)", trainer.epoch)
                return
            if reason == "cancel":

                def cancel(conn: Connection) -> None:
                    execution.end(conn, JobStatus.CANCELLED, values=progress.values())
                    progress.write_points(conn)

                _last_write(progress, execution.final_transaction, cancel)
                log.info("job cancelled at epoch %d", trainer.epoch)
                return
            progress.pending.append(trainer.step())
            if time.monotonic() - progress.last_write >= interval:
                _checkpoint(execution, progress)
    except DivergenceError as exc:
        # theta is still the last finite one: the failed step left it unchanged.
        error = str(exc)

        def fail(conn: Connection) -> None:
            execution.end(conn, JobStatus.FAILED, values={**progress.values(), "error": error})
            progress.write_points(conn)

        _last_write(progress, execution.final_transaction, fail)
        log.warning("job failed: %s", exc)
        return

    def succeed(conn: Connection) -> None:
        execution.end(conn, JobStatus.SUCCEEDED, values=progress.values())
        progress.write_points(conn)

    _last_write(progress, execution.final_transaction, succeed)
    figures = progress.figures
    log.info(
        "job succeeded: %d epochs in %.2f s of training, mean return of the last 10 epochs %.1f",
        trainer.epoch, figures["elapsed_seconds"], figures["mean_return_10"] or 0.0,
        extra={"epochs": trainer.epoch, "elapsed_seconds": figures["elapsed_seconds"]},
    )  # fmt: skip


TRAINING_TASK = "training"
"""The queue's task name of training jobs."""
TRAINING = Task(run=run_training, on_end=repo.release_policy)
"""What a worker runs for a job of the `training` task, and the job's policy given back when it ends."""
