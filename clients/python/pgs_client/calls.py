"""Each operation of the API as a `Call`: what to send and how to read the answer, no I/O.

`Client` and `AsyncClient` both run these, so the two cannot differ in what they send or how they
read it; they differ only in how they wait. A `Call` is built once per logical call, so its
`Idempotency-Key` is one per call and the same for all of the call's tries.
"""

from __future__ import annotations

import uuid
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Generic, TypeVar
from urllib.parse import quote

import httpx
from pydantic import BaseModel

from pgs_client import models as m

T = TypeVar("T")
M = TypeVar("M", bound=BaseModel)
IDEMPOTENCY_KEY = "Idempotency-Key"


@dataclass(frozen=True)
class Call(Generic[T]):
    method: str
    path: str
    read: Callable[[httpx.Response], T]
    json: Any = None
    params: Mapping[str, Any] = field(default_factory=dict)
    headers: Mapping[str, str] = field(default_factory=dict)
    retry: bool = True
    """False for a question whose answer is wanted now (readiness), not eventually."""

    def request(self, http: httpx.Client | httpx.AsyncClient, base_url: str) -> httpx.Request:
        params = {k: v for k, v in self.params.items() if v is not None}
        return http.build_request(
            self.method, base_url + self.path, json=self.json, params=params, headers=dict(self.headers)
        )


def new_idempotency_key() -> str:
    return str(uuid.uuid4())


def segment(value: str) -> str:
    """An id as one path segment: the service's ids need no escaping, anything else gets it."""
    return quote(str(value), safe="")


def body_of(model: type[M], body: M | Mapping[str, Any]) -> Any:
    """The JSON of a request body given as its model or as a mapping (validated by the model, so a
    mistyped field fails here). Only the fields set are sent: the service applies its own defaults."""
    value = body if isinstance(body, model) else model.model_validate(body)
    return value.model_dump(exclude_unset=True, by_alias=True)


def reader(model: type[M]) -> Callable[[httpx.Response], M]:
    def read(response: httpx.Response) -> M:
        return model.model_validate_json(response.content)

    return read


def no_content(_response: httpx.Response) -> None:
    return None


def text(response: httpx.Response) -> str:
    return response.text


def post(path: str, read: Callable[[httpx.Response], T], json: Any, key: str | None) -> Call[T]:
    return Call("POST", path, read, json=json, headers={IDEMPOTENCY_KEY: key or new_idempotency_key()})


# Policies, decisions, rewards ----------------------------------------------------------------


def create_policy(body: m.PolicyCreate | Mapping[str, Any], key: str | None) -> Call[m.PolicyOut]:
    return post("/v1/policies", reader(m.PolicyOut), body_of(m.PolicyCreate, body), key)


def list_policies(limit: int | None, offset: int | None) -> Call[m.Page[m.PolicyOut]]:
    params = {"limit": limit, "offset": offset}
    return Call("GET", "/v1/policies", reader(m.Page[m.PolicyOut]), params=params)


def get_policy(policy_id: str) -> Call[m.PolicyOut]:
    return Call("GET", f"/v1/policies/{segment(policy_id)}", reader(m.PolicyOut))


def patch_policy(policy_id: str, body: m.PolicyPatch | Mapping[str, Any]) -> Call[m.PolicyOut]:
    path = f"/v1/policies/{segment(policy_id)}"
    return Call("PATCH", path, reader(m.PolicyOut), json=body_of(m.PolicyPatch, body))


def delete_policy(policy_id: str) -> Call[None]:
    return Call("DELETE", f"/v1/policies/{segment(policy_id)}", no_content)


def get_theta(policy_id: str) -> Call[m.ThetaOut]:
    return Call("GET", f"/v1/policies/{segment(policy_id)}/theta", reader(m.ThetaOut))


def put_theta(policy_id: str, body: m.ThetaIn | Mapping[str, Any], if_match: int) -> Call[m.ThetaOut]:
    path = f"/v1/policies/{segment(policy_id)}/theta"
    headers = {"If-Match": f'"{int(if_match)}"'}
    return Call("PUT", path, reader(m.ThetaOut), json=body_of(m.ThetaIn, body), headers=headers)


def create_decision(
    policy_id: str, body: m.DecisionCreate | Mapping[str, Any], key: str | None
) -> Call[m.DecisionOut]:
    path = f"/v1/policies/{segment(policy_id)}/decisions"
    return post(path, reader(m.DecisionOut), body_of(m.DecisionCreate, body), key)


def create_decisions(
    policy_id: str, body: m.DecisionBatchIn | Mapping[str, Any], key: str | None
) -> Call[m.DecisionBatchOut]:
    path = f"/v1/policies/{segment(policy_id)}/decisions/batch"
    return post(path, reader(m.DecisionBatchOut), body_of(m.DecisionBatchIn, body), key)


def reward_decision(
    decision_id: str, body: m.RewardIn | Mapping[str, Any], key: str | None
) -> Call[m.RewardOut]:
    path = f"/v1/decisions/{segment(decision_id)}/reward"
    return post(path, reader(m.RewardOut), body_of(m.RewardIn, body), key)


def activate_decision(decision_id: str, key: str | None) -> Call[m.ActivationOut]:
    return post(f"/v1/decisions/{segment(decision_id)}/activate", reader(m.ActivationOut), None, key)


def reward_batch(
    policy_id: str, body: m.BatchRewardIn | Mapping[str, Any], key: str | None
) -> Call[m.BatchRewardOut]:
    path = f"/v1/policies/{segment(policy_id)}/rewards"
    return post(path, reader(m.BatchRewardOut), body_of(m.BatchRewardIn, body), key)


def reward_history(policy_id: str, window: int | None) -> Call[m.RewardHistoryOut]:
    path = f"/v1/policies/{segment(policy_id)}/rewards"
    return Call("GET", path, reader(m.RewardHistoryOut), params={"window": window})


def policy_rollout(
    policy_id: str, seed: int | None, greedy: bool | None, max_steps: int | None
) -> Call[m.RolloutOut]:
    params = {"seed": seed, "greedy": None if greedy is None else str(greedy).lower(), "max_steps": max_steps}
    return Call("GET", f"/v1/policies/{segment(policy_id)}/rollout", reader(m.RolloutOut), params=params)


# Episodes ----------------------------------------------------------------------------------------


def create_episode(
    policy_id: str, body: m.EpisodeCreate | Mapping[str, Any] | None, key: str | None
) -> Call[m.EpisodeOut]:
    path = f"/v1/policies/{segment(policy_id)}/episodes"
    return post(path, reader(m.EpisodeOut), body_of(m.EpisodeCreate, body or {}), key)


def get_episode(episode_id: str) -> Call[m.EpisodeOut]:
    return Call("GET", f"/v1/episodes/{segment(episode_id)}", reader(m.EpisodeOut))


def end_episode(
    episode_id: str, body: m.EpisodeEnd | Mapping[str, Any], key: str | None
) -> Call[m.EpisodeOut]:
    path = f"/v1/episodes/{segment(episode_id)}/end"
    return post(path, reader(m.EpisodeOut), body_of(m.EpisodeEnd, body), key)


# Training jobs ---------------------------------------------------------------------------------


def create_job(body: m.JobCreate | Mapping[str, Any], key: str | None) -> Call[m.JobOut]:
    return post("/v1/jobs", reader(m.JobOut), body_of(m.JobCreate, body), key)


def list_jobs(
    status: m.JobStatus | str | None, limit: int | None, offset: int | None
) -> Call[m.Page[m.JobOut]]:
    params = {"status": None if status is None else str(status), "limit": limit, "offset": offset}
    return Call("GET", "/v1/jobs", reader(m.Page[m.JobOut]), params=params)


def get_job(job_id: str) -> Call[m.JobOut]:
    return Call("GET", f"/v1/jobs/{segment(job_id)}", reader(m.JobOut))


def cancel_job(job_id: str, key: str | None) -> Call[m.JobOut]:
    return post(f"/v1/jobs/{segment(job_id)}/cancel", reader(m.JobOut), None, key)


def create_evaluation(
    policy_id: str, body: m.EvaluationCreate | Mapping[str, Any], key: str | None
) -> Call[m.EvaluationOut]:
    path = f"/v1/policies/{segment(policy_id)}/evaluations"
    return post(path, reader(m.EvaluationOut), body_of(m.EvaluationCreate, body), key)


def list_evaluations(policy_id: str, limit: int | None, offset: int | None) -> Call[m.Page[m.EvaluationOut]]:
    path = f"/v1/policies/{segment(policy_id)}/evaluations"
    return Call("GET", path, reader(m.Page[m.EvaluationOut]), params={"limit": limit, "offset": offset})


def get_evaluation(evaluation_id: str) -> Call[m.EvaluationOut]:
    return Call("GET", f"/v1/evaluations/{segment(evaluation_id)}", reader(m.EvaluationOut))


def cancel_evaluation(evaluation_id: str, key: str | None) -> Call[m.EvaluationOut]:
    return post(f"/v1/evaluations/{segment(evaluation_id)}/cancel", reader(m.EvaluationOut), None, key)


# Safe rollout: challengers, promotion, rollback -------------------------------------------


def _challengers(policy_id: str) -> str:
    return f"/v1/policies/{segment(policy_id)}/challengers"


def create_challenger(
    policy_id: str, body: m.ChallengerCreate | Mapping[str, Any], key: str | None
) -> Call[m.ChallengerOut]:
    return post(_challengers(policy_id), reader(m.ChallengerOut), body_of(m.ChallengerCreate, body), key)


def list_challengers(policy_id: str) -> Call[m.ChallengerList]:
    return Call("GET", _challengers(policy_id), reader(m.ChallengerList))


def get_challenger(policy_id: str, challenger_id: str) -> Call[m.ChallengerOut]:
    return Call("GET", f"{_challengers(policy_id)}/{segment(challenger_id)}", reader(m.ChallengerOut))


def get_challenger_theta(policy_id: str, challenger_id: str) -> Call[m.ChallengerTheta]:
    path = f"{_challengers(policy_id)}/{segment(challenger_id)}/theta"
    return Call("GET", path, reader(m.ChallengerTheta))


def put_challenger_theta(
    policy_id: str, challenger_id: str, body: m.ChallengerThetaIn | Mapping[str, Any], if_match: int
) -> Call[m.ChallengerTheta]:
    path = f"{_challengers(policy_id)}/{segment(challenger_id)}/theta"
    headers = {"If-Match": f'"{int(if_match)}"'}
    json = body_of(m.ChallengerThetaIn, body)
    return Call("PUT", path, reader(m.ChallengerTheta), json=json, headers=headers)


def score_history(policy_id: str, challenger_id: str | None) -> Call[m.ScoreHistoryOut]:
    path = f"/v1/policies/{segment(policy_id)}/score-history"
    return Call("GET", path, reader(m.ScoreHistoryOut), params={"challenger_id": challenger_id})


def delete_challenger(policy_id: str, challenger_id: str) -> Call[None]:
    return Call("DELETE", f"{_challengers(policy_id)}/{segment(challenger_id)}", no_content)


def promote_challenger(
    policy_id: str, challenger_id: str, body: m.PromoteIn | Mapping[str, Any] | None, key: str | None
) -> Call[m.RolloutEventOut]:
    path = f"{_challengers(policy_id)}/{segment(challenger_id)}/promote"
    json = None if body is None else body_of(m.PromoteIn, body)
    return post(path, reader(m.RolloutEventOut), json, key)


def rollback_policy(policy_id: str, key: str | None) -> Call[m.RolloutEventOut]:
    return post(f"/v1/policies/{segment(policy_id)}/rollback", reader(m.RolloutEventOut), None, key)


def rollout_history(policy_id: str) -> Call[m.RolloutHistoryOut]:
    return Call("GET", f"/v1/policies/{segment(policy_id)}/history", reader(m.RolloutHistoryOut))


def get_rollout(policy_id: str) -> Call[m.SafeRolloutOut]:
    return Call("GET", f"/v1/policies/{segment(policy_id)}/safe-rollout", reader(m.SafeRolloutOut))


def set_rollout(policy_id: str, body: m.RolloutSettings | Mapping[str, Any]) -> Call[m.SafeRolloutOut]:
    path = f"/v1/policies/{segment(policy_id)}/safe-rollout"
    return Call("PATCH", path, reader(m.SafeRolloutOut), json=body_of(m.RolloutSettings, body))


def job_history(job_id: str, since: int | None) -> Call[m.HistoryOut]:
    return Call("GET", f"/v1/jobs/{segment(job_id)}/history", reader(m.HistoryOut), params={"since": since})


def job_history_windows(job_id: str, window: int) -> Call[m.WindowedHistoryOut]:
    path = f"/v1/jobs/{segment(job_id)}/history"
    return Call("GET", path, reader(m.WindowedHistoryOut), params={"window": window})


def job_events(job_id: str) -> Call[None]:
    """The stream's request; its body is read by `events.EventStream`, not by `read`."""
    return Call(
        "GET", f"/v1/jobs/{segment(job_id)}/events", no_content, headers={"Accept": "text/event-stream"}
    )


# Health ----------------------------------------------------------------------------------------


def healthz() -> Call[m.Health]:
    return Call("GET", "/healthz", reader(m.Health))


def readyz() -> Call[m.Ready]:
    return Call("GET", "/readyz", reader(m.Ready), retry=False)


def metrics() -> Call[str]:
    return Call("GET", "/metrics", text)
