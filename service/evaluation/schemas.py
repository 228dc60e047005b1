"""Request and response bodies of offline evaluations."""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, ClassVar, Literal

from pydantic import BaseModel, ConfigDict, Field

from service.queue.models import JobStatus
from service.schemas import Body, Finite, Id

MAX_CANDIDATES = 8
"""Most candidates of one evaluation: each costs a pass of its scoring over every decision."""

Mode = Literal["sample", "greedy"]
MODE_DESCRIPTION = (
    "`sample`: the candidate's softmax distribution; `greedy`: each head's most probable action "
    "(then mixed with the floor, if any: epsilon-greedy)."
)
FLOOR_DESCRIPTION = (
    "The candidate's exploration floor per action; default: the floor of the policy it comes from "
    "(this policy's for current and theta)."
)


class CurrentCandidate(Body):
    """This policy's theta as it is when the evaluation is created (copied into the request)."""

    kind: Literal["current"]
    mode: Mode = Field("sample", description=MODE_DESCRIPTION)
    min_probability: float | None = Field(None, ge=0, le=1, description=FLOOR_DESCRIPTION)


class ThetaCandidate(Body):
    """A theta of this policy's shape (n_features x the heads' actions), e.g. one trained offline."""

    kind: Literal["theta"]
    theta: list[list[Finite]] = Field(min_length=1)
    mode: Mode = Field("sample", description=MODE_DESCRIPTION)
    min_probability: float | None = Field(None, ge=0, le=1, description=FLOOR_DESCRIPTION)


class PolicyCandidate(Body):
    """Another policy of yours with the same feature map and heads (its theta copied at creation)."""

    kind: Literal["policy"]
    policy_id: Id
    mode: Mode = Field("sample", description=MODE_DESCRIPTION)
    min_probability: float | None = Field(None, ge=0, le=1, description=FLOOR_DESCRIPTION)


class UniformCandidate(Body):
    """Every allowed action of each head equally likely."""

    kind: Literal["uniform"]
    mode: Literal["sample"] = Field("sample", description="Only `sample`: a uniform head has no argmax.")


class LoggingCandidate(Body):
    """The policy that made each logged decision: every estimate is the observed mean (a check)."""

    kind: Literal["logging"]
    mode: Literal["sample"] = Field(
        "sample", description="Only `sample`: the log keeps the chosen action's probability, not the rest."
    )


CandidateIn = Annotated[
    CurrentCandidate | ThetaCandidate | PolicyCandidate | UniformCandidate | LoggingCandidate,
    Field(discriminator="kind"),
]


class EvaluationCreate(Body):
    """Which logged decisions of the policy to read, and the candidates to score on them."""

    since: datetime | None = Field(None, description="Decisions made at or after this time (UTC if naive).")
    until: datetime | None = Field(
        None, description="Decisions made before this time; default: when the evaluation is created."
    )
    min_version: int | None = Field(None, ge=0, description="Decisions made by this policy version or later.")
    max_version: int | None = Field(
        None, ge=0, description="Decisions made by this policy version or earlier."
    )
    candidates: list[CandidateIn] = Field(min_length=1, max_length=MAX_CANDIDATES)
    seed: int | None = Field(None, ge=0, le=2**63 - 1, description="The bootstrap's seed; random if omitted.")

    model_config: ClassVar[ConfigDict] = {
        "json_schema_extra": {
            "examples": [
                {
                    "candidates": [
                        {"kind": "current"},
                        {"kind": "current", "mode": "greedy"},
                        {"kind": "uniform"},
                        {"kind": "logging"},
                    ],
                    "seed": 1,
                }
            ]
        }
    }


class EvaluationProgress(BaseModel):
    done: int = Field(description="Decisions read so far, over every pass of the estimators.")
    total: int | None = Field(description="Decisions to read over every pass; null until counted.")


class EvaluationWindow(BaseModel):
    since: datetime | None
    until: datetime
    rewarded_before: datetime = Field(description="Only rewards applied by then count: the creation time.")
    min_version: int | None
    max_version: int | None


class IntervalOut(BaseModel):
    estimate: float
    low: float | None
    high: float | None


class Estimates(BaseModel):
    ips: IntervalOut | None
    snips: IntervalOut | None
    dr: IntervalOut | None


class CandidateOut(BaseModel):
    kind: str
    mode: str
    policy_id: str | None = Field(description="The candidate policy (kind policy), else null.")
    policy_version: int | None = Field(description="The version whose theta was copied (current, policy).")
    min_probability: float
    estimates: Estimates | None = Field(description="IPS, SNIPS and DR with 95% intervals, once succeeded.")
    effective_sample_size: float | None
    max_weight: float | None
    unsupported_share: float | None = Field(
        description="Share of decisions where the candidate puts mass on an action the log gave < 1e-6."
    )
    warnings: list[str]


class EvaluationOut(BaseModel):
    id: str
    policy_id: str
    status: JobStatus
    progress: EvaluationProgress
    window: EvaluationWindow
    seed: int
    attempts: int
    max_attempts: int
    error: str | None
    cancel_requested: bool
    observed_mean: float | None = Field(description="The mean logged reward of the window, once succeeded.")
    decisions: int | None = Field(description="Rewarded decisions in the window, once succeeded.")
    candidates: list[CandidateOut] = Field(description="In the order asked.")
    method: dict[str, object] | None = Field(description="The estimators' settings (bootstrap, folds, ...).")
    created_at: datetime
    started_at: datetime | None
    finished_at: datetime | None
