"""Offline evaluations: create (the request resolved and snapshotted, queued in one transaction),
read, list, cancel.

What creation fixes, so that every attempt scores the same thing on the same log:
- the window: `until` defaults to the creation time, and only rewards applied by then count
  (`rewarded_before`); a reward that arrives later is not seen by a retry either;
- every candidate's theta: `current` is this policy's theta now, `policy` the other policy's now
  (with the versions they had); `min_probability` defaults to the floor of the policy the theta
  comes from;
- the seed of the bootstrap (random when not given, and shown).
"""

from __future__ import annotations

import random
from typing import Any

import numpy as np
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from service.auth.caller import Caller
from service.db import as_utc, utcnow
from service.errors import Conflict, InvalidInput, NotFound
from service.evaluation.models import Evaluation
from service.evaluation.reader import Window
from service.evaluation.schemas import (
    CurrentCandidate,
    EvaluationCreate,
    PolicyCandidate,
    ThetaCandidate,
)
from service.evaluation.task import EVALUATION_TASK, nothing_else
from service.jobs.service import check_active_limit
from service.policies import service as policies
from service.policies.interface import Policy
from service.queue.defer import AlreadyEnded, cancel, defer
from service.queue.models import Job


def _invalid(pointer: str, message: str) -> InvalidInput:
    loc = ["body", *[p for p in pointer.split("/") if p]]
    return InvalidInput(
        f"{'.'.join(loc[1:])}: {message}",
        errors=[{"loc": loc, "pointer": pointer, "message": message, "type": "value_error"}],
    )


def head_sizes(policy: Policy) -> tuple[int, ...]:
    return tuple(len(h["actions"]) for h in policy.heads)


def shape_of(policy: Policy) -> dict[str, Any]:
    """The engine's PolicyShape of `policy`, as stored in the request."""
    return {
        "feature_map": policy.feature_map,
        "bias": policy.bias,
        "state_size": policy.state_size,
        "n_features": policy.n_features,
        "head_sizes": list(head_sizes(policy)),
    }


def _floor(value: float | None, default: float, sizes: tuple[int, ...], pointer: str) -> float:
    floor = default if value is None else value
    if floor * max(sizes) > 1.0:
        raise _invalid(
            pointer,
            f"{floor} is more than 1 / {max(sizes)} (the largest head's size): no distribution "
            "can give every action that much",
        )
    return floor


def _candidate(
    session: Session, policy: Policy, candidate: Any, index: int, *, caller: Caller
) -> dict[str, Any]:
    """One candidate as the worker will build it: kind, mode, floor, theta (copied), label."""
    pointer = f"/candidates/{index}"
    sizes = head_sizes(policy)
    out: dict[str, Any] = {"kind": candidate.kind, "mode": candidate.mode, "min_probability": 0.0}
    source: Policy | None = None
    if isinstance(candidate, CurrentCandidate):
        source = policy
    elif isinstance(candidate, PolicyCandidate):
        try:
            source = policies.get_policy(session, candidate.policy_id, caller=caller)
        except NotFound:
            raise NotFound(
                f"There is no policy {candidate.policy_id} (candidates[{index}].policy_id)."
            ) from None
        if shape_of(source) != shape_of(policy):
            raise _invalid(
                f"{pointer}/policy_id",
                f"policy {source.id} ({_describe(source)}) does not fit policy {policy.id} "
                f"({_describe(policy)}): a candidate needs the same feature map and heads",
            )
        out["policy_id"] = source.id
    if source is not None:
        out["theta"] = policies.theta_of(source).tolist()
        out["policy_version"] = source.version
        out["min_probability"] = _floor(
            candidate.min_probability, source.min_probability, sizes, f"{pointer}/min_probability"
        )
    elif isinstance(candidate, ThetaCandidate):
        expected = (policy.n_features, sum(sizes))
        rows = candidate.theta
        if len(rows) != expected[0] or any(len(r) != expected[1] for r in rows):
            got = f"{len(rows)} x {len(rows[0])}" if len({len(r) for r in rows}) == 1 else "ragged rows"
            raise _invalid(
                f"{pointer}/theta",
                f"expected a {expected[0]} x {expected[1]} theta (n_features x the heads' actions), "
                f"got {got}",
            )
        out["theta"] = np.asarray(rows, dtype=np.float64).tolist()
        out["min_probability"] = _floor(
            candidate.min_probability, policy.min_probability, sizes, f"{pointer}/min_probability"
        )
    return out


def _describe(policy: Policy) -> str:
    return (
        f"{policy.state_size} numbers, {policy.feature_map}{' with bias' if policy.bias else ''}, "
        f"heads {list(head_sizes(policy))}"
    )


def create_evaluation(
    session: Session,
    policy_id: str,
    body: EvaluationCreate,
    *,
    caller: Caller,
    active_limit: int,
    max_attempts: int = 3,
) -> tuple[Evaluation, Job]:
    """The evaluation and its queue entry, in one transaction; nothing at all on a bad request.
    Evaluations count towards the caller's limit of active jobs (`PGS_MAX_ACTIVE_JOBS_PER_KEY`)."""
    policy = policies.get_policy(session, policy_id, caller=caller)
    now = utcnow()
    since, until = as_utc(body.since), as_utc(body.until) or now
    if since is not None and since > until:
        raise _invalid("/since", f"since ({since.isoformat()}) is after until ({until.isoformat()})")
    if body.min_version is not None and body.max_version is not None and body.min_version > body.max_version:
        raise _invalid(
            "/min_version", f"min_version ({body.min_version}) is above max_version ({body.max_version})"
        )
    window = Window(
        policy_id=policy.id, since=since, until=until, rewarded_before=now,
        min_version=body.min_version, max_version=body.max_version,
    )  # fmt: skip
    candidates = [_candidate(session, policy, c, i, caller=caller) for i, c in enumerate(body.candidates)]
    seed = body.seed if body.seed is not None else random.SystemRandom().randrange(2**63)
    check_active_limit(session, caller, active_limit)
    job = defer(session, task=EVALUATION_TASK, payload={}, owner_id=caller.key_id, max_attempts=max_attempts)
    evaluation = Evaluation(
        id=job.id,
        policy_id=policy.id,
        owner_id=caller.key_id,
        request={
            "window": window.to_json(),
            "shape": shape_of(policy),
            "candidates": candidates,
            "seed": seed,
        },
        progress_done=0,
        created_at=now,
    )
    session.add(evaluation)
    session.flush()
    return evaluation, job


def get_evaluation(session: Session, evaluation_id: str, *, caller: Caller) -> tuple[Evaluation, Job]:
    """The evaluation and its job, if they exist and are the caller's (else not found either way)."""
    row = session.execute(
        select(Evaluation, Job).join(Job, Job.id == Evaluation.id).where(Evaluation.id == evaluation_id)
    ).first()
    if row is None or not caller.owns(row[0].owner_id):
        raise NotFound(f"There is no evaluation {evaluation_id}.")
    return row[0], row[1]


def list_evaluations(
    session: Session, policy_id: str, *, caller: Caller, limit: int, offset: int
) -> tuple[list[tuple[Evaluation, Job]], int]:
    """A policy's evaluations, newest first (the policy must be the caller's)."""
    policies.get_policy(session, policy_id, caller=caller)
    where = [Evaluation.policy_id == policy_id, *caller.where(Evaluation.owner_id)]
    total = session.scalar(select(func.count()).select_from(Evaluation).where(*where)) or 0
    rows = session.execute(
        select(Evaluation, Job)
        .join(Job, Job.id == Evaluation.id)
        .where(*where)
        .order_by(Evaluation.created_at.desc(), Evaluation.id)
        .limit(limit)
        .offset(offset)
    ).all()
    return [(r[0], r[1]) for r in rows], total


def cancel_evaluation(session: Session, evaluation_id: str, *, caller: Caller) -> tuple[Evaluation, Job]:
    """Queued (or abandoned by a dead worker): cancelled now. Running: its worker stops at its next
    chunk, within about a second (as training jobs are cancelled, service/jobs/service.py)."""
    evaluation, job = get_evaluation(session, evaluation_id, caller=caller)
    try:
        cancel(session, job, on_end=nothing_else)
    except AlreadyEnded as exc:
        raise Conflict(
            f"Evaluation {evaluation_id} already {exc.status}; only a queued or running one can be cancelled."
        ) from None
    return evaluation, job

