"""A loop's offline evaluations: create (the request resolved and snapshotted), read, list, delete,
and the worker processes' chore that computes them.

Creation fixes what every attempt scores, so a retry gets the same result: the window
`[startTime, endTime)` of rank times, the events whose reward was learned from by the creation time,
every candidate (the loop's theta copied for the current model), and the bootstrap's seed.

The chore takes the oldest `pending` evaluation (a conditional update of `claimed_at`, so two
workers never take the same one; one whose worker died is taken again after `LEASE`), streams its
events in chunks (renewing the claim with each) through service/personalizer/offline.py, and
writes `completed` with the result (or `failed` with the reason) where the evaluation still
exists: a deleted one is simply dropped.
"""

from __future__ import annotations

import logging
import random
import threading
from collections.abc import Iterator
from datetime import datetime, timedelta
from typing import Any

import numpy as np
from sqlalchemy import Engine, and_, or_, select, update
from sqlalchemy.exc import DBAPIError, IntegrityError
from sqlalchemy.orm import Session, sessionmaker

from service.config import Settings
from service.db import as_utc, iso_z, make_sessionmaker, new_id, transaction, utcnow
from service.errors import Unavailable, database_refusal
from service.personalizer import theta as theta_store
from service.personalizer.errors import PersonalizerError, bad_request, not_found
from service.personalizer.evaluation_models import COMPLETED, FAILED, PENDING, PersonalizerEvaluation
from service.personalizer.models import PersonalizerEvent, PersonalizerLoop
from service.personalizer.offline import CandidateSpec, LoggedEvent, evaluate_events
from service.personalizer.service import Personalizer
from service.personalizer.vw_arguments import ArgumentsError, format_arguments, parse_arguments

log = logging.getLogger("service.personalizer")

MAX_POLICIES = 10
"""Custom policies per evaluation (each is learned over the whole window)."""
MAX_EVENTS = 100_000
"""Events read per evaluation: the first this many of the window (the result says when it was cut)."""
CHUNK = 1_000
LEASE = timedelta(minutes=10)
"""A claim not renewed for this long (its worker died) is taken again; it is renewed every chunk."""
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
            loop = session.scalars(select(PersonalizerLoop).where(PersonalizerLoop.id == loop_id)).one()
            specs = resolve_candidates(loop, policies, experiment)
            if evaluation_id is not None and _find(session, loop_id, evaluation_id) is not None:
                raise already_exists(evaluation_id)
            evaluation = PersonalizerEvaluation(
                id=row_id,
                evaluation_id=evaluation_id or row_id,
                loop_id=loop_id,
                name=name,
                start_time=start,
                end_time=end,
                status=PENDING,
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
    return session.scalars(
        select(PersonalizerEvaluation).where(
            PersonalizerEvaluation.loop_id == loop_id, PersonalizerEvaluation.evaluation_id == evaluation_id
        )
    ).one_or_none()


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
        return list(
            session.scalars(
                select(PersonalizerEvaluation)
                .where(PersonalizerEvaluation.loop_id == loop_id)
                .order_by(PersonalizerEvaluation.created_at.desc(), PersonalizerEvaluation.id)
            )
        )


def delete_evaluation(loops: Personalizer, owner: str, evaluation_id: str) -> None:
    loop_id = loops.loop(owner).id
    with transaction(loops.sessions) as session:
        session.delete(_owned(session, loop_id, evaluation_id))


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
    for key in ("optimalPolicy", "events", "skippedEvents", "observedMean", "truncated", "method"):
        if key in result:
            body[key] = result[key]
    if evaluation.error is not None:
        body["error"] = evaluation.error
    return body


# --- the workers' chore ------------------------------------------------------------------------


def _claim(sessions: sessionmaker[Session], now: datetime) -> str | None:
    e = PersonalizerEvaluation
    free = or_(e.claimed_at.is_(None), e.claimed_at < now - LEASE)
    with transaction(sessions) as session:
        candidate = session.scalar(
            select(e.id).where(e.status == PENDING, free).order_by(e.created_at).limit(1)
        )
        if candidate is None:
            return None
        taken = session.execute(
            update(e).where(e.id == candidate, e.status == PENDING, free).values(claimed_at=now)
        )
        return candidate if getattr(taken, "rowcount", 0) == 1 else None


class _WindowEvents:
    """The window's learned-from events, oldest first, read by keyset in chunks of CHUNK (one short
    transaction each) as the evaluation consumes them, so memory holds one chunk of events. Each
    chunk also renews the claim (`claimed_at`), so a long evaluation is not taken over by another
    worker while this one is alive. `truncated`: the window held more than MAX_EVENTS."""

    def __init__(
        self, sessions: sessionmaker[Session], evaluation: PersonalizerEvaluation, rewarded_before: datetime
    ) -> None:
        self.sessions = sessions
        self.evaluation = evaluation
        self.rewarded_before = rewarded_before
        self.truncated = False

    def __iter__(self) -> Iterator[LoggedEvent]:
        e, ev = PersonalizerEvent, self.evaluation
        where = [
            e.loop_id == ev.loop_id,
            e.created_at >= ev.start_time,
            e.created_at < ev.end_time,
            e.applied_at.is_not(None),
            e.applied_at <= self.rewarded_before,
            e.applied_reward.is_not(None),
        ]
        read = 0
        after: tuple[datetime, str] | None = None
        while True:
            query = select(e).where(*where).order_by(e.created_at, e.event_id).limit(CHUNK)
            if after is not None:  # the keyset, column by column: each bound takes its column's type
                query = query.where(
                    or_(e.created_at > after[0], and_(e.created_at == after[0], e.event_id > after[1]))
                )
            with transaction(self.sessions) as session:
                rows = list(session.scalars(query))
                session.execute(
                    update(PersonalizerEvaluation)
                    .where(PersonalizerEvaluation.id == ev.id, PersonalizerEvaluation.status == PENDING)
                    .values(claimed_at=utcnow())
                )
            for r in rows:
                if read == MAX_EVENTS:
                    self.truncated = True
                    return
                read += 1
                yield LoggedEvent(
                    created_at=r.created_at, context=r.context, actions=r.actions, excluded=r.excluded,
                    ranking=r.ranking, chosen=r.chosen, probability=r.probability,
                    reward=float(r.applied_reward or 0.0),
                )  # fmt: skip
            if len(rows) < CHUNK:
                return
            after = (rows[-1].created_at, rows[-1].event_id)


def _optimal(policy_results: list[dict[str, Any]]) -> str | None:
    """The learned or fixed policy with the best doubly robust estimate."""
    eligible = [
        (p["estimates"]["dr"]["estimate"], p["name"])
        for p in policy_results
        if p["policySource"] in ("Online", "CurrentModel", "Custom", "OfflineExperimentation")
        and p["estimates"]["dr"] is not None
    ]
    return max(eligible)[1] if eligible else None


def run_one(engine: Engine, *, now: datetime | None = None) -> str | None:
    """Computes the oldest pending evaluation; its id (None: nothing was pending)."""
    sessions = make_sessionmaker(engine)
    evaluation_id = _claim(sessions, now or utcnow())
    if evaluation_id is None:
        return None
    with transaction(sessions) as session:
        evaluation = session.get(PersonalizerEvaluation, evaluation_id)
    if evaluation is None:
        return evaluation_id
    request = evaluation.request
    try:
        events = _WindowEvents(sessions, evaluation, datetime.fromisoformat(request["rewarded_before"]))
        specs = [CandidateSpec.from_json(c) for c in request["candidates"]]
        result = evaluate_events(
            events, specs, seed=int(request["seed"]), start=evaluation.start_time, end=evaluation.end_time
        )
        result["truncated"] = events.truncated
        if request.get("enableOfflineExperimentation"):
            result["optimalPolicy"] = _optimal(result["policyResults"])
        values: dict[str, Any] = {"status": COMPLETED, "result": result}
    except DBAPIError:  # the database away: the chore is tried again, and the lease lets it be taken again
        raise
    except Exception as exc:  # a candidate that diverged, say: reported, not retried forever
        log.exception("personalizer evaluation %s failed", evaluation_id)
        values = {"status": FAILED, "error": f"The evaluation failed: {exc}"}
    with transaction(sessions) as session:
        session.execute(
            update(PersonalizerEvaluation)
            .where(PersonalizerEvaluation.id == evaluation_id, PersonalizerEvaluation.status == PENDING)
            .values(finished_at=utcnow(), **values)
        )
    return evaluation_id


_COMPUTING = threading.Lock()
"""Held while this process's evaluation thread works: one such thread per worker process."""


def personalizer_evaluations_chore(engine: Engine, settings: Settings) -> int:
    """The worker's chore: starts a thread that computes the pending evaluations, oldest first,
    unless this process's thread is still at it; 1 if it started one, else 0.

    A thread of its own because an evaluation can take minutes, and the worker's chores run one
    after another in one thread: the default rewards, whose times (`rewardWaitTime`) are promised
    to the application, must not wait behind it. The thread is a daemon: a worker that stops
    mid-evaluation leaves the evaluation claimed, and another worker takes it once the claim has
    lapsed (`LEASE`)."""
    if not _COMPUTING.acquire(blocking=False):
        return 0
    thread = threading.Thread(
        target=_compute_pending, args=(engine,), name="personalizer-evaluations", daemon=True
    )
    thread.start()
    return 1


def _compute_pending(engine: Engine) -> None:
    try:
        while run_one(engine) is not None:
            pass
    except Exception as exc:  # logged here: nothing else waits for this thread
        # The database away is one line (as the worker's chores log it), not a traceback every
        # sweep of an outage; anything else is logged with its traceback.
        away = isinstance(database_refusal(exc, retry_after=1), Unavailable)
        log.warning(
            "personalizer evaluations: computing failed (%s); tried again at the next sweep",
            exc,
            exc_info=not away,
        )
    finally:
        _COMPUTING.release()
