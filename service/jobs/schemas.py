"""Request and response bodies of training jobs and their history."""

from __future__ import annotations

from datetime import datetime
from typing import Any, ClassVar, Literal

from pydantic import BaseModel, ConfigDict, Field

from service.queue.models import JobStatus
from service.schemas import Body, Id, Name

Environment = Literal["puck_world", "hello_world"]
Objective = Literal["probability", "log_probability"]
Derivative = Literal["analytic", "finite_difference"]


class JobCreate(Body):
    """A training run on a built-in environment; it trains a new policy created with the job."""

    environment: Environment = Field(description="puck_world or hello_world.")
    epochs: int = Field(ge=1, description="Number of updates; at most PGS_MAX_EPOCHS.")
    seed: int | None = Field(None, ge=0, le=2**63 - 1, description="Same seed, same run; random if omitted.")
    learning_rate: float | None = Field(
        None, gt=0, le=1e6, allow_inf_nan=False, description="alpha; the article's 0.5 / 0.1 if omitted."
    )
    objective: Objective = "probability"
    derivative: Derivative = "analytic"
    trajectories_per_update: int = Field(1, ge=1, description="At most PGS_MAX_TRAJECTORIES_PER_UPDATE.")
    max_steps: int | None = Field(None, ge=1, description="Puck World: steps before an episode is cut (300).")
    reward_to_go: bool = False
    gamma: float = Field(1.0, ge=0, le=1, allow_inf_nan=False)
    baseline: bool = False
    from_policy: Id | None = Field(None, description="Start from a copy of this policy's theta.")
    name: Name | None = Field(None, description="Name of the job's policy.")
    priority: int = Field(0, ge=-1000, le=1000, description="Higher runs first.")
    max_attempts: int = Field(
        3, ge=1, description="Attempts before the job fails; at most PGS_MAX_JOB_ATTEMPTS."
    )

    model_config: ClassVar[ConfigDict] = {
        "json_schema_extra": {
            "examples": [
                {"environment": "puck_world", "epochs": 2000, "seed": 1},
                {"environment": "hello_world", "epochs": 200, "seed": 7, "learning_rate": 0.1},
            ]
        }
    }


class Progress(BaseModel):
    epoch: int = Field(description="Epochs done (as of the last checkpoint).")
    epochs: int


class JobOut(BaseModel):
    id: str
    status: JobStatus
    environment: Environment
    policy_id: str = Field(
        description="The policy this job trains; it serves decisions with the latest theta."
    )
    from_policy: str | None
    seed: int
    priority: int
    attempts: int
    max_attempts: int
    progress: Progress
    elapsed_seconds: float = Field(description="Training time so far, over every attempt.")
    remaining_seconds: float | None = Field(description="Estimate from the pace so far; null until known.")
    mean_return_10: float | None = Field(description="Mean return of the latest 10 epochs.")
    error: str | None
    cancel_requested: bool
    config: dict[str, Any] = Field(description="The full training configuration.")
    created_at: datetime
    started_at: datetime | None
    finished_at: datetime | None


class HistoryPoint(BaseModel):
    model_config = ConfigDict(populate_by_name=True)

    epoch: int
    return_: float = Field(alias="return")
    steps: int
    reached: bool


class WindowPoint(BaseModel):
    epoch: int = Field(description="Last epoch of the window.")
    mean_return: float
    count: int = Field(description="Epochs in the window (the last one may be partial while running).")


class HistoryOut(BaseModel):
    job_id: str
    status: JobStatus
    count: int
    points: list[HistoryPoint]


class WindowedHistoryOut(BaseModel):
    job_id: str
    status: JobStatus
    window: int
    points: list[WindowPoint]
