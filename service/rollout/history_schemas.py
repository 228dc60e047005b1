"""Bodies of the challengers' score history and of a challenger's theta import (docs/rollout.md)."""

from __future__ import annotations

from datetime import datetime
from typing import ClassVar

from pydantic import BaseModel, ConfigDict, Field

from service.learners import LearnerSpec
from service.policies.schemas import MAX_REWARD, LearnerStateBody
from service.rollout.schemas import Estimate
from service.schemas import Body, Finite


class ScorePoint(BaseModel):
    log_version: int = Field(
        description="The policy's version after the last reward this point scored: the reward log's "
        "position, the axis shared with the history's from_version."
    )
    segment: int = Field(
        description="0, then + 1 each time the scores started afresh (a promotion or rollback, a new "
        "reward range or confidence, an imported theta)."
    )
    recorded_at: datetime
    estimate: Estimate
    champion: Estimate = Field(description="The champion's own value over the same decisions.")


class ChallengerScores(BaseModel):
    challenger_id: str
    name: str | None
    learner: LearnerSpec
    status: str = Field(description="active, or promoted (its points end at its promotion).")
    created_at: datetime
    points: list[ScorePoint]


class ScoreHistoryOut(BaseModel):
    policy_id: str
    champion_version: int
    reward_range: tuple[float, float]
    items: list[ChallengerScores] = Field(description="Every challenger the policy has, oldest first.")


class ChallengerThetaIn(Body):
    """A challenger's theta to import, as a policy's (PUT /v1/policies/{id}/theta): send the version
    read (GET .../theta's ETag) as If-Match. Its scores start afresh; its cursor stays where it is."""

    theta: list[list[Finite]]
    learner: LearnerSpec | None = Field(None, description="Omitted: the challenger keeps its learner.")
    learner_state: LearnerStateBody | None = Field(
        None, description="The learner's state to restore with theta; omitted: it starts afresh."
    )
    min_probability: float | None = Field(
        None, ge=0, le=1, allow_inf_nan=False, description="Omitted: the challenger keeps its floor."
    )
    baseline: Finite | None = Field(
        None, ge=-MAX_REWARD, le=MAX_REWARD, description="b to restore with theta; omitted: b starts at 0."
    )
    reward_model_weights: list[list[Finite]] | None = Field(
        None, description="The reward model's W to restore with theta (its shape); omitted: W starts at 0."
    )

    model_config: ClassVar[ConfigDict] = {"json_schema_extra": {"examples": [{"theta": [[0.1, 0.2, -0.3]]}]}}
