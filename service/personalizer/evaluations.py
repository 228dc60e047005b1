"""A loop's offline evaluations: create (the request resolved and snapshotted, queued in one
transaction), read, list, delete, and the task that the workers run for them.

Creation fixes what every attempt scores, so a retry gets the same result: the window
`[startTime, endTime)` of rank times, the events whose reward was learned from by the creation time,
every candidate (the loop's theta copied for the current model), and the bootstrap's seed.

An evaluation is a job of the queue (task `personalizer_evaluation`, the evaluation's row id), so
it is claimed, leased, heartbeaten, retried and resumed like every job: a worker that dies leaves it
to another once its lease lapses, and that one starts it over (an evaluation keeps no checkpoint;
same window, same seed, same result). The task streams the window's events in chunks through
service/personalizer/offline.py (and the multi-slot events through multislot/offline.py), looking
between chunks at whether to stop; the result (or `failed` with the reason) is written into the
job as it ends. Deleting an evaluation cancels its job: a queued one at once, a running one at its
next chunk.
"""

from __future__ import annotations

import contextlib
import logging
import random
import time
from collections.abc import Callable, Iterator, Sequence
from datetime import datetime
from typing import Any

import numpy as np
from sqlalchemy import Connection, Row
from sqlalchemy.exc import DBAPIError, IntegrityError
from sqlalchemy.orm import Session, sessionmaker

from service.db import as_utc, iso_z, make_sessionmaker, new_id, transaction, utcnow
from service.personalizer import repository
from service.personalizer import theta as theta_store
from service.personalizer.errors import PersonalizerError, bad_request, not_found
from service.personalizer.evaluation_models import PersonalizerEvaluation
from service.personalizer.models import PersonalizerEvent, PersonalizerLoop, PersonalizerSlotEvent
from service.personalizer.multislot.offline import LoggedSlotEvent, evaluate_slot_events
from service.personalizer.offline import CandidateSpec, LoggedRow, evaluate_events
from service.personalizer.offline_events import utc_datetime
from service.personalizer.service import Personalizer
from service.personalizer.vw_arguments import ArgumentsError, format_arguments, parse_arguments
from service.queue import finish
from service.queue.defer import AlreadyEnded, cancel, defer
from service.queue.lease import LeaseLost
from service.queue.models import JobStatus
from service.queue.worker import Execution, Task

log = logging.getLogger("service.personalizer")

MAX_POLICIES = 10
"""Custom policies per evaluation (each is learned over the whole window)."""
CHUNK = 5_000
"""Events read per query of the window (a short transaction each; the engine scores 1,000 at a time)."""
SLOT_CHUNK = 1_000
"""Multi-slot events read per query (each row's JSON parsed: several times a rank event's objects)."""
EVALUATION_EXISTS = "EvaluationAlreadyExists"
EXPERIMENT_RATES = (0.05, 0.1, 0.5, 1.0, 2.0)
"""enableOfflineExperimentation: the learning rates tried with the loop's other settings."""


def _learner(loop: PersonalizerLoop, settings: dict[str, Any]) -> dict[str, Any]:
    return {
        **settings,
        "objective": loop.objective,
        "baseline_kind": loop.baseline_kind,
        "baseline_rate": loop.baseline_rate,
    }


def resolve_candidates(
    loop: PersonalizerLoop, policies: list[dict[str, str]], experiment: bool
) -> list[CandidateSpec]:
    """The candidates of an evaluation; 400 naming the policy whose arguments cannot be used."""
    if len(policies) > MAX_POLICIES:
        raise bad_request(f"An evaluation takes at most {MAX_POLICIES} policies.", "policies")
    epsilon = loop.exploration_percentage / 100.0
    theta = theta_store.decode(loop.theta, 1 << loop.bits)
    nonzero = np.flatnonzero(theta)
    loop_settings = {
        "bits": loop.bits,
        "interactions": [list(p) for p in loop.interactions],
        "epsilon": epsilon,
    }
    specs = [
        CandidateSpec("Online policy", "the distributions served", "Online", "logging"),
        CandidateSpec("Baseline", "the first action not excluded", "Baseline", "baseline"),
        CandidateSpec("Random", "uniform over the actions not excluded", "Random", "uniform"),
        CandidateSpec(
            "Current model",
            f"theta at version {loop.version}, bits {loop.bits}, interactions {loop.interactions}, "
            f"epsilon {epsilon:g}",
            "CurrentModel",
            "theta",
            settings=loop_settings,
            theta={"indices": nonzero.tolist(), "values": theta[nonzero].tolist()},
        ),
    ]
    for i, policy in enumerate(policies):
        try:
            settings = parse_arguments(policy["arguments"])
        except ArgumentsError as exc:
            raise bad_request(f"policies[{i}].arguments: {exc}.", f"policies[{i}].arguments") from None
        specs.append(
            CandidateSpec(policy["name"], policy["arguments"], "Custom", "learner", _learner(loop, settings))
        )
    if experiment:
        for rate in EXPERIMENT_RATES:
            settings = {**loop_settings, "learning_rate": rate}
            arguments = format_arguments(settings)
            specs.append(
                CandidateSpec(f"Offline experimentation -l {rate:g}", arguments, "OfflineExperimentation",
                              "learner", _learner(loop, settings))
            )  # fmt: skip
    names = [s.name for s in specs]
    if len(set(names)) != len(names):
        raise bad_request(
            "Policy names must be unique (and not those of the built-in candidates).", "policies"
        )
    return specs


def create_evaluation(
    loops: Personalizer,
    owner: str,
    *,
    name: str,
    start: datetime,
    end: datetime,
    policies: list[dict[str, str]],
    experiment: bool,
    evaluation_id: str | None = None,
) -> PersonalizerEvaluation:
    """`evaluation_id`: the client's (the preview's `PUT evaluations/{evaluationId}`; 409
    `EvaluationAlreadyExists` when the loop has one of that id), else the service's (a UUID)."""
    start, end = as_utc(start), as_utc(end)
    if not 1 <= len(name) <= 256:
        raise bad_request("An evaluation's name must have 1 to 256 characters.", "name")
    if evaluation_id is not None and not 1 <= len(evaluation_id) <= 256:
        raise bad_request("An evaluation's id must have 1 to 256 characters.", "evaluationId")
    if start >= end:
        raise bad_request("startTime must be before endTime.", "startTime")
    loop_id = loops.loop(owner).id
    row_id = new_id()
    now = utcnow()
    try:
        with transaction(loops.sessions) as session:
            loop = repository.read_loop(session, loop_id)
            specs = resolve_candidates(loop, policies, experiment)
            if evaluation_id is not None and _find(session, loop_id, evaluation_id) is not None:
                raise already_exists(evaluation_id)
            job = defer(session, task=PERSONALIZER_EVALUATION_TASK, payload={}, job_id=row_id)
            evaluation = PersonalizerEvaluation(
                id=row_id,
                job=job,
                evaluation_id=evaluation_id or row_id,
                loop_id=loop_id,
                name=name,
                start_time=start,
                end_time=end,
                request={
                    "candidates": [s.to_json() for s in specs],
                    "rewarded_before": now.isoformat(),
                    "seed": random.SystemRandom().randrange(2**63),
                    "enableOfflineExperimentation": experiment,
                },
                created_at=now,
            )
            session.add(evaluation)
            session.flush()
            return evaluation
    except IntegrityError:  # the same id created by a concurrent request, between the check and the insert
        raise already_exists(evaluation_id or row_id) from None


def already_exists(evaluation_id: str) -> PersonalizerError:
    return PersonalizerError(409, EVALUATION_EXISTS, f"Evaluation with id {evaluation_id!r} already exists.")


def _find(session: Session, loop_id: str, evaluation_id: str) -> PersonalizerEvaluation | None:
    return repository.find_evaluation(session, loop_id, evaluation_id)


def _owned(session: Session, loop_id: str, evaluation_id: str) -> PersonalizerEvaluation:
    found = _find(session, loop_id, evaluation_id)
    if found is None:
        raise not_found(f"There is no evaluation {evaluation_id!r}.")
    return found


def get_evaluation(loops: Personalizer, owner: str, evaluation_id: str) -> PersonalizerEvaluation:
    loop_id = loops.loop(owner).id
    with transaction(loops.sessions) as session:
        return _owned(session, loop_id, evaluation_id)


def list_evaluations(loops: Personalizer, owner: str) -> list[PersonalizerEvaluation]:
    loop_id = loops.loop(owner).id
    with transaction(loops.sessions) as session:
        return repository.evaluations_of(session, loop_id)


def delete_evaluation(loops: Personalizer, owner: str, evaluation_id: str) -> None:
    loop_id = loops.loop(owner).id
    with transaction(loops.sessions) as session:
        evaluation = _owned(session, loop_id, evaluation_id)
        with contextlib.suppress(AlreadyEnded):  # an ended job stays in the queue's history
            cancel(session, evaluation.job, on_end=_nothing_else)
        session.delete(evaluation)


def evaluation_body(evaluation: PersonalizerEvaluation) -> dict[str, Any]:
    """Personalizer's `Evaluation`, with this service's estimates inside each policy result."""
    result = evaluation.result or {}
    body: dict[str, Any] = {
        "id": evaluation.evaluation_id,
        "name": evaluation.name,
        "startTime": iso_z(evaluation.start_time),
        "endTime": iso_z(evaluation.end_time),
        "jobId": evaluation.evaluation_id,
        "status": evaluation.status,
        "creationTime": iso_z(evaluation.created_at),
        "evaluationType": "Manual",
        "policyResults": result.get("policyResults", []),
        "featureImportance": [],
    }
    kept = ("optimalPolicy", "events", "skippedEvents", "observedMean", "truncated", "method", "multiSlot")
    for key in kept:
        if key in result:
            body[key] = result[key]
    if evaluation.error is not None:
        body["error"] = evaluation.error
    return body


# --- the task the workers run -----------------------------------------------------------------


class _Stopped(Exception):
    """The worker is to stop the evaluation between two chunks: see Execution.stop_reason()."""


class _WindowEvents:
    """The window's learned-from events, oldest first, read by keyset in chunks (one short
    transaction each) as the evaluation consumes them, so memory holds one chunk of events: the
    rank events (iterating it: only the columns the evaluation reads, the JSON ones as their text,
    which service/personalizer/offline_events.py parses once each), then the multi-slot ones
    (`slot_events`). Between chunks it renews the job's lease (at
    most every checkpoint interval; the worker's heartbeat renews it too) and raises _Stopped when
    the worker is to stop (cancel, shutdown, lease lost)."""

    def __init__(
        self,
        execution: Execution,
        sessions: sessionmaker[Session],
        evaluation: PersonalizerEvaluation,
        rewarded_before: datetime,
    ) -> None:
        self.execution = execution
        self.sessions = sessions
        self.evaluation = evaluation
        self.rewarded_before = rewarded_before
        self._renewed = time.monotonic()

    def between_chunks(self) -> None:
        execution = self.execution
        if time.monotonic() - self._renewed >= execution.settings.checkpoint_interval:
            started = time.monotonic()
            with execution.transaction() as conn:
                execution.renew(conn)
            execution.renewed(started)
            self._renewed = started
        if execution.stop_reason() is not None:
            raise _Stopped

    def __iter__(self) -> Iterator[LoggedRow]:
        e = PersonalizerEvent
        columns, where = repository.EVENT_LOG_COLUMNS, (e.applied_reward.is_not(None),)
        return self._rows(e, columns, where, lambda row: utc_datetime(row.created_at), CHUNK)

    def slot_events(self) -> Iterator[LoggedSlotEvent]:
        """The window's multi-slot events whose every slot was learned from, as Core rows in chunks
        of SLOT_CHUNK (their JSON parsed by the columns' type)."""
        columns = repository.SLOT_LOG_COLUMNS
        for r in self._rows(PersonalizerSlotEvent, columns, (), lambda row: row.created_at, SLOT_CHUNK):
            yield LoggedSlotEvent(
                created_at=r.created_at,
                context=r.context,
                actions=r.actions,
                slots=r.slots,
                rewards=[None if s.get("applied") is None else float(s["applied"]) for s in r.rewards],
            )

    def _rows(
        self,
        table: type[PersonalizerEvent] | type[PersonalizerSlotEvent],
        columns: Sequence[Any],
        where: Sequence[Any],
        time_of: Callable[[Row[Any]], datetime],
        chunk: int,
    ) -> Iterator[Row[Any]]:
        """The `columns` of the loop's rows of `table` ranked in the window and learned from by the
        creation time, oldest first, by keyset (created_at, event_id), `chunk` a transaction."""
        ev = self.evaluation
        window = (ev.loop_id, ev.start_time, ev.end_time, self.rewarded_before)
        after: tuple[datetime, str] | None = None
        while True:
            self.between_chunks()
            with transaction(self.sessions) as session:
                rows = repository.log_chunk(session, table, columns, where, window, after, chunk)
            yield from rows
            if len(rows) < chunk:
                return
            after = (time_of(rows[-1]), rows[-1].event_id)


def _optimal(policy_results: list[dict[str, Any]]) -> str | None:
    """The learned or fixed policy with the best doubly robust estimate."""
    eligible = [
        (p["estimates"]["dr"]["estimate"], p["name"])
        for p in policy_results
        if p["policySource"] in ("Online", "CurrentModel", "Custom", "OfflineExperimentation")
        and p["estimates"]["dr"] is not None
    ]
    return max(eligible)[1] if eligible else None


def run_evaluation(execution: Execution) -> None:
    """Computes a claimed evaluation and ends its job (or hands it back, at shutdown)."""
    sessions = make_sessionmaker(execution.worker.engine)
    with transaction(sessions) as session:
        evaluation = repository.evaluation_of_job(session, execution.lease.job_id)
    if evaluation is None:  # deleted (with its loop) before it was claimed
        with execution.final_transaction() as conn:
            execution.end(conn, JobStatus.CANCELLED)
        return
    request = evaluation.request
    values: dict[str, Any]
    try:
        events = _WindowEvents(
            execution, sessions, evaluation, datetime.fromisoformat(request["rewarded_before"])
        )
        specs = [CandidateSpec.from_json(c) for c in request["candidates"]]
        result = evaluate_events(
            events, specs, seed=int(request["seed"]), start=evaluation.start_time, end=evaluation.end_time
        )
        result["truncated"] = False  # the whole window (until 2026-12-24 it stopped at 100,000 events)
        seed, start, end = int(request["seed"]), evaluation.start_time, evaluation.end_time
        # the whole window too (until 2026-12-25 its first 100,000 multi-slot events)
        multi_slot = evaluate_slot_events(events.slot_events(), specs, seed=seed, start=start, end=end)
        if multi_slot["events"]:  # the multi-slot log's report (service/personalizer/multislot/offline.py)
            result["multiSlot"] = multi_slot
        if request.get("enableOfflineExperimentation"):
            result["optimalPolicy"] = _optimal(result["policyResults"])
        status, values = JobStatus.SUCCEEDED, {"result": result}
    except _Stopped:
        _stop(execution)
        return
    except (DBAPIError, LeaseLost):  # the database away, or the job no longer ours: the worker's call
        raise
    except Exception as exc:  # a candidate that diverged, say: reported, not retried forever
        log.exception("personalizer evaluation %s failed", evaluation.id)
        status, values = JobStatus.FAILED, {"error": f"The evaluation failed: {exc}"}
    with execution.final_transaction() as conn:
        execution.end(conn, status, values=values)


def _stop(execution: Execution) -> None:
    reason = execution.stop_reason()
    if reason == "lost":
        raise LeaseLost(f"job {execution.lease.job_id}: the heartbeat found the lease gone")
    if reason == "shutdown":
        with execution.transaction() as conn:
            finish.release(conn, execution.lease)
        log.info("personalizer evaluation handed back (shutdown); it starts over when claimed again")
        return
    with execution.final_transaction() as conn:
        execution.end(conn, JobStatus.CANCELLED)
    log.info("personalizer evaluation cancelled (deleted)")


def _nothing_else(conn: Connection, job_id: str) -> None:
    """An evaluation's end changes nothing beyond the job: its result is the job's."""


PERSONALIZER_EVALUATION_TASK = "personalizer_evaluation"
"""The queue's task name of Personalizer's offline evaluations."""
PERSONALIZER_EVALUATION = Task(run=run_evaluation, on_end=_nothing_else)
"""What a worker runs for a job of the `personalizer_evaluation` task."""
