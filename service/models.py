"""Every table, imported in one place so that Alembic and the tests see the whole schema."""

from service.auth.models import ApiKey
from service.db import Base
from service.evaluation.models import Evaluation
from service.idempotency.models import IdempotencyKey
from service.jobs.models import JobEpoch, TrainingJob
from service.personalizer.evaluation_models import PersonalizerEvaluation
from service.personalizer.models import PersonalizerEvent, PersonalizerLoop
from service.policies.models import Decision, Episode, Policy, RewardLogEntry
from service.queue.models import Job, JobExecution, WorkerRecord
from service.rollout.models import Challenger, LoopRollout, PolicyRollout, RolloutEvent
from service.rollout.score_history import ChallengerScore

__all__ = [
    "ApiKey",
    "Base",
    "Challenger",
    "ChallengerScore",
    "Decision",
    "Episode",
    "Evaluation",
    "IdempotencyKey",
    "Job",
    "JobEpoch",
    "JobExecution",
    "LoopRollout",
    "PersonalizerEvaluation",
    "PersonalizerEvent",
    "PersonalizerLoop",
    "Policy",
    "PolicyRollout",
    "RewardLogEntry",
    "RolloutEvent",
    "TrainingJob",
    "WorkerRecord",
]
