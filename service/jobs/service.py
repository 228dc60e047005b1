"""Training jobs: create (with their policy, in one transaction), read, list, cancel; history."""

from __future__ import annotations

import random
from dataclasses import replace
from datetime import datetime
from typing import Any, NamedTuple

import numpy as np
from sqlalchemy import select, text
from sqlalchemy.orm import Session

from service.auth.caller import Caller
from service.config import Settings
from service.db import newest_first_page, utcnow
from service.errors import Conflict, InvalidInput, NotFound, TooManyRequests
from service.jobs import repository as repo
from service.jobs.models import JobEpoch, TrainingJob
from service.jobs.schemas import JobCreate, Progress, WindowPoint
from service.jobs.task import TRAINING_TASK
from service.policies import service as policies
from service.policies.schemas import PolicyCreate
from service.queue.defer import AlreadyEnded, cancel, defer
from service.queue.models import ACTIVE, Job, JobStatus
from service.rl.puck_world import PuckWorldParams
from service.rl.reinforce import Trainer, TrainingConfig

LIMITED_TASKS = (TRAINING_TASK, "evaluation")
"""The tasks behind the per-key limit of active jobs: /v1's training jobs and offline evaluations
(service/evaluation/task.py). Personalizer's evaluations are not counted, as they never were."""


class TrainingJobView(NamedTuple):
    """A training job as the API shows it: the queue's row and the training's own."""

    job: Job
    training: TrainingJob

    @property
    def id(self) -> str:
        return self.job.id

    @property
    def policy_id(self) -> str:
        return self.training.policy_id


def _invalid(field: str, message: str) -> InvalidInput:
    return InvalidInput(
        f"{field}: {message}",
        errors=[{"loc": ["body", field], "pointer": f"/{field}", "message": message, "type": "value_error"}],
    )


def _config(body: JobCreate, settings: Settings) -> TrainingConfig:
    for field, value, cap in [
        ("epochs", body.epochs, settings.max_epochs),
        ("trajectories_per_update", body.trajectories_per_update, settings.max_trajectories_per_update),
        ("max_steps", body.max_steps or 0, settings.max_episode_steps),
        ("max_attempts", body.max_attempts, settings.max_job_attempts),
    ]:
        if value > cap:
            raise _invalid(field, f"at most {cap:,} (got {value:,})")
    options: dict[str, Any] = {
        "environment": body.environment,
        "epochs": body.epochs,
        "learning_rate": body.learning_rate,
        "objective": body.objective,
        "derivative": body.derivative,
        "trajectories_per_update": body.trajectories_per_update,
        "reward_to_go": body.reward_to_go,
        "gamma": body.gamma,
        "baseline": body.baseline,
    }
    try:
        if body.max_steps is not None:
            options["puck_world"] = PuckWorldParams(max_steps=body.max_steps)
        return TrainingConfig(**options)
    except ValueError as exc:
        raise InvalidInput(f"invalid training options: {exc}") from exc


def _source_theta(session: Session, policy_id: str, config: TrainingConfig, caller: Caller) -> np.ndarray:
    source = policies.get_policy(session, policy_id, caller=caller)
    sizes = tuple(len(h["actions"]) for h in source.heads)
    fits = (
        source.feature_map == config.feature_map_name
        and source.bias == config.bias
        and source.state_size == config.state_dim
        and sizes == config.head_sizes
    )
    if not fits:
        raise _invalid(
            "from_policy",
            f"policy {policy_id} ({source.state_size} features, {source.feature_map}, heads {list(sizes)}) "
            f"does not fit {config.environment} ({config.state_dim} features, {config.feature_map_name}, "
            f"heads {list(config.head_sizes)})",
        )
    return policies.theta_of(source)


def check_active_limit(session: Session, caller: Caller, limit: int) -> None:
    """At most `limit` queued or running jobs per key (per service without keys), training and
    evaluations together (they share the queue and its workers); the API calls it before creating
    the job, in the same transaction.

    Two submissions of one key are serialised, so that both cannot see room for one more: SQLite
    transactions already are (BEGIN IMMEDIATE); on PostgreSQL a transaction-scoped advisory lock
    on the key does it."""
    if session.bind.dialect.name == "postgresql":  # type: ignore[union-attr]
        lock = text("SELECT pg_advisory_xact_lock(hashtext(:owner))")
        session.execute(lock, {"owner": caller.key_id or ""})
    owner = Job.owner_id.is_(None) if caller.key_id is None else Job.owner_id == caller.key_id
    active = session.execute(
        select(TrainingJob.progress_epoch, TrainingJob.elapsed_seconds, TrainingJob.epochs)
        .select_from(Job)
        .outerjoin(TrainingJob, TrainingJob.job_id == Job.id)
        .where(owner, Job.status.in_(ACTIVE), Job.task.in_(LIMITED_TASKS))
    ).all()
    if len(active) < limit:
        return
    # Retry-After: when the job nearest its end should be done, from its pace so far.
    estimates = [elapsed / done * (epochs - done) for done, elapsed, epochs in active if done]
    wait = min(estimates, default=None)
    retry_after = max(1, min(3600, round(wait))) if wait is not None else 10
    raise TooManyRequests(
        f"{len(active)} jobs of yours are queued or running; the limit is {limit} "
        f"(PGS_MAX_ACTIVE_JOBS_PER_KEY). Retry when one has ended, in about {retry_after} s.",
        headers={"Retry-After": str(retry_after)},
    )


def create_job(session: Session, body: JobCreate, settings: Settings, *, caller: Caller) -> TrainingJobView:
    """The job, its policy (holding the run's initial theta) and the queue entry, in one transaction."""
    config = _config(body, settings)
    seed = body.seed if body.seed is not None else random.SystemRandom().randrange(2**63)
    source = _source_theta(session, body.from_policy, config, caller) if body.from_policy else None
    # The trainer's own initial theta (the article's bad theta, or U[-0.5, 0.5) from the seed),
    # so the policy serves exactly what training starts from.
    theta = source if source is not None else Trainer(replace(config, epochs=0), seed=seed).theta
    policy = policies.create_policy(
        session,
        PolicyCreate(
            template=body.environment,
            name=body.name or f"{body.environment.replace('_', '-')}-training",
            theta=theta.tolist(),
            learning_rate=config.alpha,
            objective=config.objective,
            derivative=config.derivative,
        ),
        policies.Limits(max_parameters=settings.max_parameters),
        caller=caller,
    )
    job = defer(
        session,
        task=TRAINING_TASK,
        payload=config.to_dict(),
        owner_id=caller.key_id,
        priority=body.priority,
        max_attempts=body.max_attempts,
    )
    training = TrainingJob(
        job_id=job.id,
        policy_id=policy.id,
        from_policy_id=body.from_policy,
        environment=body.environment,
        seed=seed,
        epochs=config.epochs,
        progress_epoch=0,
        elapsed_seconds=0.0,
    )
    session.add(training)
    policy.training_job_id = job.id
    session.flush()
    return TrainingJobView(job, training)


def get_job(session: Session, job_id: str, *, caller: Caller) -> TrainingJobView:
    """The training job, if it exists and is the caller's; another key's job is not found either,
    nor is an evaluation (/v1/evaluations serves those)."""
    row = session.execute(
        select(Job, TrainingJob).join(TrainingJob, TrainingJob.job_id == Job.id).where(Job.id == job_id)
    ).first()
    if row is None or not caller.owns(row[0].owner_id):
        raise NotFound(f"There is no job {job_id}.")
    return TrainingJobView(row[0], row[1])


def list_jobs(
    session: Session, *, caller: Caller, status: JobStatus | None, limit: int, offset: int
) -> tuple[list[TrainingJobView], int]:
    where = [*caller.where(Job.owner_id), Job.task == TRAINING_TASK]
    where += [Job.status == status.value] if status else []
    page, total = newest_first_page(session, Job, where, limit=limit, offset=offset)
    training = repo.training_of(session, [j.id for j in page])
    return [TrainingJobView(j, training[j.id]) for j in page], total


def cancel_job(session: Session, job_id: str, *, caller: Caller) -> TrainingJobView:
    """Queued (or abandoned by a dead worker): cancelled now. Running: its worker stops within ~1 s."""
    view = get_job(session, job_id, caller=caller)
    try:
        cancel(session, view.job, on_end=repo.release_policy)
    except AlreadyEnded as exc:
        raise Conflict(
            f"Job {job_id} already {exc.status}; only a queued or running job can be cancelled."
        ) from None
    return view


def progress(view: TrainingJobView) -> Progress:
    return Progress(epoch=view.training.progress_epoch, epochs=view.training.epochs)


def elapsed_seconds(view: TrainingJobView, now: datetime | None = None) -> float:
    """Stored training time, plus the time since the last checkpoint while the job runs."""
    job, training = view
    if job.status != JobStatus.RUNNING.value:
        return training.elapsed_seconds
    since = training.checkpointed_at or job.started_at
    extra = ((now or utcnow()) - since).total_seconds() if since else 0.0
    return training.elapsed_seconds + max(0.0, extra)


def remaining_seconds(view: TrainingJobView) -> float | None:
    job, training = view
    if job.status not in ACTIVE:
        return 0.0 if job.status == JobStatus.SUCCEEDED.value else None
    if training.progress_epoch == 0:
        return None
    return training.elapsed_seconds / training.progress_epoch * (training.epochs - training.progress_epoch)


def history(
    session: Session, job_id: str, *, caller: Caller, since: int = 0
) -> tuple[TrainingJobView, list[JobEpoch]]:
    view = get_job(session, job_id, caller=caller)
    return view, repo.history_points(session, job_id, since=since)


def windows(points: list[JobEpoch], window: int) -> list[WindowPoint]:
    """The article's "Average Reward per 10 Epochs": the mean return of each block of `window` epochs."""
    out = []
    for i in range(0, len(points), window):
        block = points[i : i + window]
        out.append(
            WindowPoint(
                epoch=block[-1].epoch,
                mean_return=float(np.mean([p.return_ for p in block])),
                count=len(block),
            )
        )
    return out
