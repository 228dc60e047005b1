"""Request and response bodies of safe rollout (docs/rollout.md)."""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Any, Literal

from pydantic import BaseModel, Field, model_validator

from service.learners import LearnerSpec
from service.policies.schemas import (
    BaselineOut,
    BaselineSpec,
    LearnerStateBody,
    LearningRate,
    RewardModelSpec,
)
from service.schemas import Body, Finite, Name

Rule = Literal["lower_vs_upper", "lower_vs_lower"]
Confidence = Annotated[float, Field(ge=0.5, lt=1.0, allow_inf_nan=False)]


class ChallengerCreate(Body):
    """A learner setting to try beside the champion, never served."""

    name: Name | None = None
    learner: LearnerSpec = Field(default_factory=LearnerSpec, description="Default: the recommended learner.")
    min_probability: float = Field(
        0.0, ge=0, le=1, allow_inf_nan=False,
        description="The challenger's own exploration floor (the larger of it and its learner's applies).",
    )  # fmt: skip
    start: Literal["champion", "zeros"] = Field(
        "champion",
        description="champion: the champion's theta (and its learner state, for a learner of the same "
        "kind); zeros: theta = 0 and a fresh state.",
    )
    auto_promote: bool = Field(
        False, description="Promote it by itself as soon as the rule allows (the chore)."
    )
    baseline: BaselineSpec | None = Field(
        None,
        description="The article rule's running-mean baseline, as a policy's (for the article's "
        "learner only). With neither this nor reward_model, an article-rule challenger takes the "
        "champion's baseline and reward model (their b and W too, with start champion); a challenger "
        "of another learner, or one given the other of the two, has none.",
    )
    reward_model: RewardModelSpec | None = Field(
        None,
        description="The article rule's reward model, as a policy's (not with a baseline). Omitted: "
        "as baseline says.",
    )
    learning_rate: LearningRate | None = Field(
        None,
        description="The article rule's alpha, as a policy's learning_rate (for the article's learner "
        "only: a normalised learner's rate is learner.learning_rate). Omitted: the champion's alpha "
        "now; kept with the challenger, installed by its promotion.",
    )


class Estimate(BaseModel):
    """A value on the live log (mean reward per decision) with its anytime-valid interval."""

    estimate: float | None = Field(description="The (clipped) IPS mean; null before any event.")
    lower: float
    upper: float
    effective_sample_size: float = Field(description="(sum w)^2 / sum w^2 of the clipped weights.")
    events: int = Field(description="Sampled, rewarded decisions scored.")


class ChallengerOut(BaseModel):
    id: str
    policy_id: str
    name: str | None
    learner: LearnerSpec
    min_probability: float
    baseline: BaselineOut = Field(description="Its baseline; b learned off the log with theta.")
    reward_model: RewardModelSpec = Field(description="W is exported with theta (GET .../theta).")
    learning_rate: float | None = Field(
        description="The article rule's alpha it learns with; null: a normalised learner (its rate is "
        "learner.learning_rate), or an article challenger made before it was kept, which learns with "
        "the champion's."
    )
    auto_promote: bool
    status: str
    version: int = Field(description="Counts its theta's updates.")
    learned: int = Field(description="Decisions it has learned from (greedy ones included).")
    estimate: Estimate
    champion: Estimate = Field(description="The champion's own value over the same decisions.")
    eligible: bool = Field(description="Whether the policy's rule would promote it now.")
    out_of_range: int = Field(description="Rewards outside the reward range, cut into it.")
    created_at: datetime
    updated_at: datetime


class ChallengerTheta(BaseModel):
    id: str
    version: int
    theta: list[list[float]]
    learner: LearnerSpec
    learner_state: LearnerStateBody | None
    min_probability: float = Field(description="Its exploration floor (imported with theta, too).")
    baseline: float = Field(description="b, exported with theta (send it back with an import to keep it).")
    reward_model_weights: list[list[float]] | None = Field(
        description="The reward model's W, exported with theta; null while it has learned nothing."
    )


class ChallengerList(BaseModel):
    policy_id: str
    champion_version: int
    rule: Rule
    confidence: float
    reward_range: tuple[float, float]
    items: list[ChallengerOut]


class RollbackGuard(Body):
    window: int = Field(ge=10, le=1_000_000, description="Sampled rewarded decisions per look.")
    confidence: Confidence = 0.95


class RolloutSettings(Body):
    """How challengers are compared and promoted, and the rollback guard. Omitted fields keep their value."""

    rule: Rule | None = Field(
        None, description="lower_vs_upper (default): the challenger's lower bound above the champion's upper "
        "bound; lower_vs_lower: above its lower bound (Personalizer's; not error-controlled)."
    )  # fmt: skip
    confidence: Confidence | None = Field(None, description="Of each confidence sequence; default 0.95.")
    reward_range: tuple[Finite, Finite] | None = Field(
        None,
        description="[low, high]: the rewards' range the bounds assume (rewards outside are cut into it).",
    )
    rollback_guard: RollbackGuard | None = None
    remove_rollback_guard: bool = False

    @model_validator(mode="after")
    def _range(self) -> RolloutSettings:
        if self.reward_range is not None and not self.reward_range[1] > self.reward_range[0]:
            raise ValueError("reward_range: high must be above low")
        if self.remove_rollback_guard and self.rollback_guard is not None:
            raise ValueError("give rollback_guard or remove_rollback_guard, not both")
        return self


class SafeRolloutOut(BaseModel):
    policy_id: str
    rule: Rule
    confidence: float
    reward_range: tuple[float, float]
    rollback_guard: dict[str, Any] | None
    guard_armed: bool = Field(description="A promotion armed it, and it has not rolled back since.")


class PromoteIn(Body):
    force: bool = Field(
        False, description="Promote although the rule does not allow it (recorded as forced)."
    )


class RolloutEventOut(BaseModel):
    id: str
    kind: Literal["promotion", "rollback"]
    trigger: Literal["manual", "auto", "guard"]
    actor: str
    challenger_id: str | None
    from_version: int
    to_version: int
    details: dict[str, Any]
    previous_learner: LearnerSpec | None
    previous_min_probability: float
    previous_lower: float | None
    created_at: datetime


class RolloutHistoryOut(BaseModel):
    policy_id: str
    items: list[RolloutEventOut]
