"""Personalizer's JSON bodies, with its field names (camelCase on the wire)."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

from service.learners import LearnerSpec, settings_from_json, settings_to_json
from service.personalizer.durations import format_duration, parse_duration
from service.personalizer.models import PersonalizerLoop
from service.rl.hashing import MAX_BITS, MIN_BITS

MODEL_EXPORT_FREQUENCY = "PT5M"  # reported for Personalizer's clients; this service exports on request

JsonObjects = list[dict[str, Any]] | dict[str, Any]
"""Features: a JSON object or a list of them (the SDKs send lists); anything else is a 400."""


class _Body(BaseModel):
    model_config = ConfigDict(populate_by_name=True, extra="ignore")


class RankableAction(_Body):
    id: str
    features: JsonObjects = Field(default_factory=list)


class RankRequestBody(_Body):
    context_features: JsonObjects | None = Field(None, alias="contextFeatures")
    actions: list[RankableAction]
    excluded_actions: list[str] | None = Field(None, alias="excludedActions")
    event_id: str | None = Field(None, alias="eventId")
    defer_activation: bool | None = Field(None, alias="deferActivation")


class RankedAction(_Body):
    id: str
    probability: float


class RankResponseBody(_Body):
    ranking: list[RankedAction]
    event_id: str = Field(alias="eventId")
    reward_action_id: str = Field(alias="rewardActionId")


class RewardRequestBody(_Body):
    value: float


class ServiceConfiguration(_Body):
    """Personalizer's service configuration, and this service's learner settings (optional)."""

    reward_wait_time: str = Field(alias="rewardWaitTime", description="ISO 8601 duration, e.g. PT10M")
    default_reward: float = Field(alias="defaultReward", allow_inf_nan=False)
    reward_aggregation: Literal["earliest", "sum"] = Field(alias="rewardAggregation")
    exploration_percentage: float = Field(alias="explorationPercentage", ge=0, le=100)
    log_retention_days: int = Field(alias="logRetentionDays", ge=-1)
    learning_mode: Literal["Online", "Apprentice", "LoggingOnly"] | None = Field(None, alias="learningMode")
    model_export_frequency: str | None = Field(None, alias="modelExportFrequency")
    last_configuration_edit_date: str | None = Field(None, alias="lastConfigurationEditDate")
    # This service's own: the learner (absent: unchanged). A new bits or interactions resets theta.
    learning_rate: float | None = Field(None, alias="learningRate", gt=0, allow_inf_nan=False)
    bits: int | None = Field(None, ge=MIN_BITS, le=MAX_BITS)
    interactions: list[tuple[str, str]] | None = None
    objective: Literal["probability", "log_probability"] | None = None
    baseline: Literal["none", "running_mean"] | None = None
    learner: LearnerSpec | None = Field(
        None,
        description="How rewards move theta (service/learners.py; a new loop's: softmax_regression). "
        "learningRate, objective and baseline are the article rule's (kind article). Another kind "
        "starts the learner's state afresh. The exploration is explorationPercentage, whatever the learner.",
    )

    @field_validator("reward_wait_time")
    @classmethod
    def _duration(cls, value: str) -> str:
        if parse_duration(value) <= 0:
            raise ValueError("rewardWaitTime must be longer than zero")
        return value

    @field_validator("log_retention_days")
    @classmethod
    def _retention(cls, value: int) -> int:
        if value == 0:
            raise ValueError("logRetentionDays is -1 (keep forever) or at least 1")
        return value


def configuration_body(loop: PersonalizerLoop) -> dict[str, Any]:
    """A loop's service configuration as /v1.0 answers it (preview.py adapts it to its shape)."""
    return {
        "rewardWaitTime": format_duration(loop.reward_wait_seconds),
        "defaultReward": loop.default_reward,
        "rewardAggregation": loop.reward_aggregation,
        "explorationPercentage": loop.exploration_percentage,
        "modelExportFrequency": MODEL_EXPORT_FREQUENCY,
        "logRetentionDays": loop.log_retention_days,
        "lastConfigurationEditDate": loop.configured_at.isoformat().replace("+00:00", "Z"),
        "learningMode": loop.learning_mode,
        "learningRate": loop.learning_rate,
        "bits": loop.bits,
        "interactions": loop.interactions,
        "objective": loop.objective,
        "baseline": loop.baseline_kind,
        "learner": learner_json(loop.learner),
    }


def configuration_changes(body: ServiceConfiguration, exploration_percentage: float) -> dict[str, Any]:
    """A PUT of the service configuration as the loop's changes, for both API shapes (they differ
    only in how they write the exploration: a percentage under /v1.0, a fraction in the preview)."""
    changes: dict[str, Any] = {
        "reward_wait_seconds": parse_duration(body.reward_wait_time),
        "default_reward": body.default_reward,
        "reward_aggregation": body.reward_aggregation,
        "exploration_percentage": exploration_percentage,
        "log_retention_days": body.log_retention_days,
    }
    optional: dict[str, Any] = {
        "learning_mode": body.learning_mode,
        "learning_rate": body.learning_rate,
        "bits": body.bits,
        "interactions": None if body.interactions is None else [list(p) for p in body.interactions],
        "objective": body.objective,
        "baseline_kind": body.baseline,
        "learner": None if body.learner is None else settings_to_json(body.learner.settings()),
    }
    changes.update({k: v for k, v in optional.items() if v is not None})
    return changes


def learner_json(stored: dict[str, Any] | None) -> dict[str, Any]:
    """A loop's learner as the configuration answers it (a loop from before learners: the article's)."""
    return settings_to_json(settings_from_json(stored))
