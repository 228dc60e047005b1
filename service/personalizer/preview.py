"""Personalizer's newer API shape: `/personalizer/{operation}?api-version=2022-09-01-preview`.

The operations of the `azure-ai-personalizer` SDK's `PersonalizerClient` and
`PersonalizerAdministrationClient`, on the same loops as /v1.0 (a key's loop is shared by both
shapes): rank, reward, activate, `configurations/service`, `configurations/policy`, `model`,
`model/properties`, `logs/properties`, `DELETE logs` and `evaluations`. Where the two references
agree, the route is the /v1.0 function registered here too (routes/: events.py, policy.py,
admin.py, evaluations.py); where they differ, this one speaks the 2022-09-01-preview:
`explorationPercentage` is a fraction (0.2, where /v1.0 here reports 20), `modelRetrainDays` is
reported (0: this service learns online and never retrains from logs), `isAutoOptimizationEnabled`
turns on the automatic promotion of the loop's challengers when their bound allows it
(service/personalizer/challengers.py: the same rule and install as a promotion by hand), and an evaluation is
created by `PUT evaluations/{evaluationId}`, listed in pages and read as a time series
(routes/evaluations.py) and multi-slot (service/personalizer/multislot/). Not served:
`featureImportances` (404).

A request without `api-version`, or with another, is answered as Azure's gateway answers a path it
does not serve: 404 `{"error": {"code": "404", "message": "Resource not found..."}}`, before the key
is checked.
"""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Depends, Query
from pydantic import Field

from service.personalizer.deps import Loops, Owner
from service.personalizer.errors import PersonalizerError
from service.personalizer.models import PersonalizerLoop
from service.personalizer.multislot.routes import add_multi_slot_routes
from service.personalizer.policy import fraction_of, percentage_of
from service.personalizer.routes.admin import add_admin_routes
from service.personalizer.routes.evaluations import add_preview_evaluation_routes
from service.personalizer.routes.events import add_event_routes
from service.personalizer.routes.policy import add_policy_routes
from service.personalizer.routes.rollout import add_rollout_routes
from service.personalizer.schemas import (
    ServiceConfiguration,
    configuration_body,
    configuration_changes,
)

API_VERSION = "2022-09-01-preview"
GATEWAY_NOT_FOUND = "404"  # the code of Azure's gateway, as its 401 is "401"
INVALID_CONFIGURATION = "InvalidServiceConfiguration"
INVALID_LEARNING_MODE_CONFIGURATION = "InvalidLearningModeServiceConfiguration"


def _api_version(api_version: Annotated[str | None, Query(alias="api-version")] = None) -> None:
    if api_version != API_VERSION:
        given = "no api-version" if api_version is None else f"api-version={api_version}"
        raise PersonalizerError(
            404,
            GATEWAY_NOT_FOUND,
            f"Resource not found: this path is served with api-version={API_VERSION} ({given} was sent); "
            "the v1.0 shape is under /personalizer/v1.0/.",
        )


class PreviewServiceConfiguration(ServiceConfiguration):
    """The 2022-09-01-preview configuration: `explorationPercentage` is a fraction of 1."""

    exploration_percentage: float = Field(alias="explorationPercentage", ge=0, le=1)
    model_retrain_days: int | None = Field(None, alias="modelRetrainDays", ge=0)
    is_auto_optimization_enabled: bool | None = Field(None, alias="isAutoOptimizationEnabled")
    log_mirror_enabled: bool | None = Field(None, alias="logMirrorEnabled")


router = APIRouter(dependencies=[Depends(_api_version)])


# The /v1.0 functions, registered under this shape's paths.
add_event_routes(router)  # rank, reward, activate
add_policy_routes(router)  # configurations/policy
add_admin_routes(router)  # model, model/properties, logs/properties, DELETE logs
add_preview_evaluation_routes(router)  # evaluations: this shape's create, list, get; v1.0's delete
add_multi_slot_routes(router)  # multislot/rank, multislot/events/{eventId}/reward and .../activate
add_rollout_routes(router)  # this service's own: history and rollback of the loop's champions


@router.get("/configurations/service")
def get_configuration(owner: Owner, loops: Loops) -> dict[str, Any]:
    return preview_configuration_body(loops.loop(owner))


@router.put("/configurations/service")
def put_configuration(body: PreviewServiceConfiguration, owner: Owner, loops: Loops) -> dict[str, Any]:
    if body.log_mirror_enabled:
        raise PersonalizerError(
            400,
            INVALID_CONFIGURATION,
            "logMirrorEnabled (copying logs to Azure storage) is not served: send false.",
        )
    changes = configuration_changes(body, percentage_of(body.exploration_percentage))
    if body.is_auto_optimization_enabled is not None:  # absent: unchanged
        changes["auto_optimization"] = body.is_auto_optimization_enabled
    _check_mode_change(loops.loop(owner), changes)
    return preview_configuration_body(loops.configure(owner, changes))


def preview_configuration_body(loop: PersonalizerLoop) -> dict[str, Any]:
    body = configuration_body(loop)
    body["explorationPercentage"] = fraction_of(loop.exploration_percentage)
    body["modelRetrainDays"] = 0
    body["isAutoOptimizationEnabled"] = loop.auto_optimization
    body["logMirrorEnabled"] = False
    return body


def _check_mode_change(loop: PersonalizerLoop, changes: dict[str, Any]) -> None:
    """Personalizer refuses a learning mode change that also changes the reward settings."""
    mode = changes.get("learning_mode", loop.learning_mode)
    rewards = ("default_reward", "reward_wait_seconds", "reward_aggregation")
    if mode != loop.learning_mode and any(changes[k] != getattr(loop, k) for k in rewards):
        raise PersonalizerError(
            400,
            INVALID_LEARNING_MODE_CONFIGURATION,
            "Updating defaultReward, rewardWaitTime and rewardAggregation when changing learning mode "
            "is not allowed. Make the mode change and then change the additional settings with an "
            "additional API call.",
        )
