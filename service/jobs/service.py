"""Training jobs: create (with their policy, in one transaction), read, list, cancel; history; rollouts."""

from __future__ import annotations

import random
from dataclasses import replace
from datetime import datetime
from typing import Any

import numpy as np
from sqlalchemy.orm import Session

from service.config import Settings
from service.db import utcnow
from service.errors import Conflict, InvalidInput, NotFound
from service.jobs import repository as repo
from service.jobs.models import ACTIVE, Job, JobEpoch, JobStatus
from service.jobs.schemas import JobCreate, Progress, WindowPoint
from service.policies import service as policies
from service.policies.models import Policy
from service.policies.schemas import PolicyCreate
from service.queue.wake import notify
from service.rl.policy import SoftmaxLinearPolicy
from service.rl.puck_world import PUCK_WORLD_HEAD_SIZES, PuckWorldParams
from service.rl.reinforce import Trainer, TrainingConfig, rollout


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
    if body.max_steps is not None:
        options["max_steps"] = body.max_steps
    try:
        return TrainingConfig(**options)
    except ValueError as exc:
        raise InvalidInput(f"invalid training options: {exc}") from exc


def _source_theta(session: Session, policy_id: str, config: TrainingConfig) -> np.ndarray:
    source = policies.get_policy(session, policy_id)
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


def create_job(session: Session, body: JobCreate, settings: Settings) -> Job:
    """The job, its policy (holding the run's initial theta) and the queue entry, in one transaction."""
    config = _config(body, settings)
    seed = body.seed if body.seed is not None else random.SystemRandom().randrange(2**63)
    source = _source_theta(session, body.from_policy, config) if body.from_policy else None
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
    )
    now = utcnow()
    job = Job(
        policy_id=policy.id,
        from_policy_id=body.from_policy,
        environment=body.environment,
        status=JobStatus.QUEUED.value,
        priority=body.priority,
        config=config.to_dict(),
        seed=seed,
        epochs=config.epochs,
        attempts=0,
        max_attempts=body.max_attempts,
        run_after=now,
        cancel_requested=False,
        progress_epoch=0,
        elapsed_seconds=0.0,
        created_at=now,
    )
    session.add(job)
    session.flush()
    policy.training_job_id = job.id
    notify(session.connection())  # PostgreSQL: an idle worker claims it when this commits
    return job


def get_job(session: Session, job_id: str) -> Job:
    job = repo.get_job(session, job_id)
    if job is None:
        raise NotFound(f"There is no job {job_id}.")
    return job


def list_jobs(
    session: Session, *, status: JobStatus | None, limit: int, offset: int
) -> tuple[list[Job], int]:
    return repo.list_jobs(session, status=status.value if status else None, limit=limit, offset=offset)


def cancel_job(session: Session, job_id: str) -> Job:
    """Queued (or abandoned by a dead worker): cancelled now. Running: its worker stops within ~1 s."""
    job = get_job(session, job_id)
    session.refresh(job, with_for_update=session.bind.dialect.name == "postgresql")  # type: ignore[union-attr]
    if job.status == JobStatus.CANCELLED.value:
        return job
    if job.status not in ACTIVE:
        raise Conflict(f"Job {job_id} already {job.status}; only a queued or running job can be cancelled.")
    now = utcnow()
    abandoned = job.status == JobStatus.RUNNING.value and (job.lease_expires_at or now) < now
    if job.status == JobStatus.QUEUED.value or abandoned:
        job.status = JobStatus.CANCELLED.value
        job.lease_owner = None
        job.lease_expires_at = None
        job.finished_at = now
        policy = session.get(Policy, job.policy_id)
        if policy is not None and policy.training_job_id == job.id:
            policy.training_job_id = None
    job.cancel_requested = True
    return job


def progress(job: Job) -> Progress:
    return Progress(epoch=job.progress_epoch, epochs=job.epochs)


def elapsed_seconds(job: Job, now: datetime | None = None) -> float:
    """Stored training time, plus the time since the last checkpoint while the job runs."""
    if job.status != JobStatus.RUNNING.value:
        return job.elapsed_seconds
    since = job.checkpointed_at or job.started_at
    extra = ((now or utcnow()) - since).total_seconds() if since else 0.0
    return job.elapsed_seconds + max(0.0, extra)


def remaining_seconds(job: Job) -> float | None:
    if job.status not in ACTIVE:
        return 0.0 if job.status == JobStatus.SUCCEEDED.value else None
    if job.progress_epoch == 0:
        return None
    return job.elapsed_seconds / job.progress_epoch * (job.epochs - job.progress_epoch)


def history(session: Session, job_id: str, *, since: int = 0) -> tuple[Job, list[JobEpoch]]:
    job = get_job(session, job_id)
    return job, repo.history_points(session, job_id, since=since)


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


def policy_rollout(
    session: Session, policy_id: str, *, seed: int | None, greedy: bool, max_steps: int, settings: Settings
) -> dict[str, Any]:
    """One Puck World episode with the policy's current theta."""
    policy = policies.get_policy(session, policy_id)
    sizes = tuple(len(h["actions"]) for h in policy.heads)
    if policy.feature_map != "puck_direction" or policy.state_size != 4 or sizes != PUCK_WORLD_HEAD_SIZES:
        raise InvalidInput(
            f"Policy {policy_id} is not a Puck World policy (it needs 4 features, the puck_direction "
            f"feature map and heads of {list(PUCK_WORLD_HEAD_SIZES)} actions)."
        )
    if max_steps > settings.max_episode_steps:
        raise InvalidInput(f"max_steps: at most {settings.max_episode_steps:,} (got {max_steps:,})")
    seed = seed if seed is not None else random.SystemRandom().randrange(2**63)
    theta = policies.theta_of(policy)
    trajectory = rollout(
        SoftmaxLinearPolicy(head_sizes=sizes, n_features=policy.n_features),
        theta,
        seed=seed,
        params=PuckWorldParams(max_steps=max_steps),
        features="puck_direction",
        bias=policy.bias,
        greedy=greedy,
    )
    return {
        "policy_id": policy.id,
        "policy_version": policy.version,
        "seed": seed,
        "greedy": greedy,
        **trajectory.to_dict(),
    }
