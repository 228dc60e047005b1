"""The evaluation task: what a worker runs for a claimed evaluation job.

It reads the stored request (window, shape, candidates with their thetas, seed), counts the
window, and runs `service.evaluation.engine.evaluate` over the log read in chunks
(service/evaluation/reader.py: the first pass from the database, the second from a spool of the
first's arrays in a temporary directory, removed when the attempt ends). At least every
`checkpoint_interval` seconds it writes the progress under the lease, which also renews it and
notes a cancel request; the engine checks between chunks whether to stop. The result and the
job's end are one transaction (the execution's `final_transaction`, which also claims the
worker's next job).

An evaluation keeps no checkpoint: one given back at shutdown, or claimed again after its worker
died, starts over, and reads the same decisions (the window is fixed at creation) with the same
seed, so it gets the same result. A request the engine refuses (EvaluationInputError) fails at
once; any other error is retried like a training job's.
"""

from __future__ import annotations

import logging
import tempfile
import time
from typing import Any, cast

import numpy as np
from sqlalchemy import Connection, Table, update

from service.evaluation.engine import (
    Candidate,
    EvaluationCancelled,
    EvaluationInputError,
    EvaluationResult,
    PolicyShape,
    evaluate,
)
from service.evaluation.models import Evaluation
from service.evaluation.reader import LogReader, Spool, Window
from service.queue import finish
from service.queue.lease import LeaseLost
from service.queue.models import JobStatus
from service.queue.worker import Execution, Task

log = logging.getLogger("service.evaluation")  # its lines carry the job's id (service.observability.context)
evaluations = cast(Table, Evaluation.__table__)


def shape_from(request: dict[str, Any]) -> PolicyShape:
    s = request["shape"]
    return PolicyShape(
        feature_map=s["feature_map"],
        bias=bool(s["bias"]),
        state_size=int(s["state_size"]),
        n_features=int(s["n_features"]),
        head_sizes=tuple(int(k) for k in s["head_sizes"]),
    )


def candidates_from(request: dict[str, Any]) -> list[Candidate]:
    out = []
    for c in request["candidates"]:
        theta = c.get("theta")
        out.append(
            Candidate(
                kind=c["kind"],
                mode=c["mode"],
                theta=np.asarray(theta, dtype=np.float64) if theta is not None else None,
                min_probability=float(c["min_probability"]),
                label=c.get("policy_id"),
            )
        )
    return out


def _read_request(execution: Execution) -> tuple[str, dict[str, Any]]:
    with execution.transaction() as conn:
        row = conn.execute(
            evaluations.select().with_only_columns(evaluations.c.policy_id, evaluations.c.request)
            .where(evaluations.c.id == execution.lease.job_id)
        ).one()  # fmt: skip
    return row.policy_id, row.request


def _write_progress(conn: Connection, job_id: str, done: int, total: int | None) -> None:
    """Called only right after the lease-conditional update of the same transaction."""
    conn.execute(
        update(evaluations).where(evaluations.c.id == job_id).values(progress_done=done, progress_total=total)
    )


class _Progress:
    """The engine's progress calls, written (with a lease renewal) at most every checkpoint interval."""

    def __init__(self, execution: Execution, total: int) -> None:
        self.execution = execution
        self.done = 0
        self.total = total
        self.interval = execution.settings.checkpoint_interval
        self.last_write = time.monotonic()

    def __call__(self, done: int, total: int) -> None:
        self.done, self.total = done, total or self.total
        if time.monotonic() - self.last_write >= self.interval:
            self.write()

    def write(self) -> None:
        with self.execution.transaction() as conn:
            self.execution.renew(conn)
            _write_progress(conn, self.execution.lease.job_id, self.done, self.total)
        self.last_write = time.monotonic()

    def should_stop(self) -> bool:
        return self.execution.stop_reason() is not None


def run_evaluation(execution: Execution) -> None:
    lease = execution.lease
    policy_id, request = _read_request(execution)
    reader = LogReader(execution.worker.engine, Window.from_json(policy_id, request["window"]))
    decisions = reader.count()
    progress = _Progress(execution, 2 * decisions)
    progress.write()  # the total, at once: a client sees how big the window is
    log.info(
        "evaluation started: attempt %d, %d decisions, %d candidates",
        lease.attempt, decisions, len(request["candidates"]),
        extra={"attempt": lease.attempt, "decisions": decisions},
    )  # fmt: skip
    try:
        with tempfile.TemporaryDirectory(prefix="pgs-evaluation-") as spool:
            result = evaluate(
                shape_from(request),
                candidates_from(request),
                Spool(reader.chunks, spool),
                seed=int(request["seed"]),
                progress=progress,
                should_stop=progress.should_stop,
                total=decisions,
            )
    except EvaluationCancelled:
        _stopped(execution, progress)
        return
    except EvaluationInputError as exc:
        with execution.final_transaction() as conn:
            execution.end(conn, JobStatus.FAILED, values={"error": f"the engine refused the request: {exc}"})
            _write_progress(conn, lease.job_id, progress.done, progress.total)
        log.warning("evaluation failed: %s", exc)
        return
    _succeeded(execution, result, progress)


def _stopped(execution: Execution, progress: _Progress) -> None:
    lease = execution.lease
    reason = execution.stop_reason()
    if reason == "lost":
        raise LeaseLost(f"job {lease.job_id}: the heartbeat found the lease gone")
    if reason == "shutdown":
        with execution.transaction() as conn:
            finish.release(conn, lease)
            _write_progress(conn, lease.job_id, 0, progress.total)  # it starts over when claimed again
        log.info("evaluation handed back (shutdown); it starts over when claimed again")
        return
    with execution.final_transaction() as conn:
        execution.end(conn, JobStatus.CANCELLED)
        _write_progress(conn, lease.job_id, progress.done, progress.total)
    log.info("evaluation cancelled after %d of %d decisions", progress.done, progress.total)


def _succeeded(execution: Execution, result: EvaluationResult, progress: _Progress) -> None:
    lease = execution.lease
    with execution.final_transaction() as conn:
        execution.end(conn, JobStatus.SUCCEEDED, values={"result": result.to_json()})
        _write_progress(conn, lease.job_id, progress.total, progress.total)
    log.info(
        "evaluation succeeded: %d decisions, observed mean %s", result.decisions, result.observed_mean,
        extra={"decisions": result.decisions},
    )  # fmt: skip


def nothing_else(conn: Connection, job_id: str) -> None:
    """An evaluation's end changes nothing beyond its own rows: it holds no policy."""


EVALUATION_TASK = "evaluation"
"""The queue's task name of /v1 offline evaluations."""
EVALUATION = Task(run=run_evaluation, on_end=nothing_else)
"""What a worker runs for a job of the `evaluation` task."""
