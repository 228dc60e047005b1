"""`AsyncClient`: the same methods as `Client` (pgs_client/client.py), awaited.

Both run the same `Call`s (pgs_client/calls.py), so they send the same requests and read the same
answers; a test checks that their methods and signatures are the same.
"""

from __future__ import annotations

import asyncio
import itertools
from collections.abc import AsyncIterator, Mapping
from types import TracebackType
from typing import Any, TypeVar, overload

import httpx

from pgs_client import calls
from pgs_client import models as m
from pgs_client.calls import Call
from pgs_client.events import EventParser, JobEvent
from pgs_client.retry import Retry
from pgs_client.session import DEFAULT_TIMEOUT, Outcome, base_url_of, final, headers_of, wait_before_next

T = TypeVar("T")
Body = Mapping[str, Any]


class AsyncClient:
    """A connection to the service for asyncio code; see `Client` for the arguments.

    async with AsyncClient() as pgs:
        decision = await pgs.create_decision(policy_id, {"state": [1.0]})
    """

    def __init__(
        self,
        base_url: str | None = None,
        *,
        api_key: str | None = None,
        retry: Retry | None = None,
        timeout: float | httpx.Timeout = DEFAULT_TIMEOUT,
        headers: Mapping[str, str] | None = None,
        http_client: httpx.AsyncClient | None = None,
        transport: httpx.AsyncBaseTransport | None = None,
    ) -> None:
        self.base_url = base_url_of(base_url)
        self.retry = retry or Retry()
        self.headers = headers_of(api_key, headers)
        self._owns_http = http_client is None
        self.http = http_client or httpx.AsyncClient(timeout=timeout, transport=transport)

    async def close(self) -> None:
        if self._owns_http:
            await self.http.aclose()

    async def __aenter__(self) -> AsyncClient:
        return self

    async def __aexit__(self, *exc: type[BaseException] | BaseException | TracebackType | None) -> None:
        await self.close()

    async def _send(self, call: Call[Any], *, stream: bool = False) -> httpx.Response:
        """The final answer to `call` (tried again as `self.retry` says); an error answer raises."""
        for attempt in itertools.count(1):
            request = call.request(self.http, self.base_url)
            request.headers.update(self.headers)
            outcome: Outcome
            try:
                outcome = await self.http.send(request, stream=stream)
                if stream and outcome.status_code >= 400:
                    await outcome.aread()
            except httpx.TransportError as exc:
                outcome = exc
            wait = wait_before_next(self.retry, call, attempt, outcome)
            if wait is None:
                return final(request, outcome)
            if isinstance(outcome, httpx.Response):
                await outcome.aclose()
            await asyncio.sleep(wait)
        raise AssertionError("unreachable")  # itertools.count never ends

    async def _run(self, call: Call[T]) -> T:
        return call.read(await self._send(call))

    # Policies, decisions, rewards ------------------------------------------------------------

    async def create_policy(
        self, body: m.PolicyCreate | Body, *, idempotency_key: str | None = None
    ) -> m.PolicyOut:
        """POST /v1/policies: a policy from a template or fully specified."""
        return await self._run(calls.create_policy(body, idempotency_key))

    async def list_policies(
        self, *, limit: int | None = None, offset: int | None = None
    ) -> m.Page[m.PolicyOut]:
        """GET /v1/policies: one page, newest first."""
        return await self._run(calls.list_policies(limit, offset))

    async def get_policy(self, policy_id: str) -> m.PolicyOut:
        """GET /v1/policies/{id}."""
        return await self._run(calls.get_policy(policy_id))

    async def patch_policy(self, policy_id: str, body: m.PolicyPatch | Body) -> m.PolicyOut:
        """PATCH /v1/policies/{id}: the name, the learning rate, the online options."""
        return await self._run(calls.patch_policy(policy_id, body))

    async def delete_policy(self, policy_id: str) -> None:
        """DELETE /v1/policies/{id}, with its decisions."""
        return await self._run(calls.delete_policy(policy_id))

    async def get_theta(self, policy_id: str) -> m.ThetaOut:
        """GET /v1/policies/{id}/theta: the parameters; `version` is what `put_theta` needs."""
        return await self._run(calls.get_theta(policy_id))

    async def put_theta(self, policy_id: str, body: m.ThetaIn | Body, *, if_match: int) -> m.ThetaOut:
        """PUT /v1/policies/{id}/theta, if theta is still at version `if_match` (else PreconditionFailed)."""
        return await self._run(calls.put_theta(policy_id, body, if_match))

    async def create_decision(
        self, policy_id: str, body: m.DecisionCreate | Body, *, idempotency_key: str | None = None
    ) -> m.DecisionOut:
        """POST /v1/policies/{id}/decisions: an action for `body.state`."""
        return await self._run(calls.create_decision(policy_id, body, idempotency_key))

    async def create_decisions(
        self, policy_id: str, body: m.DecisionBatchIn | Body, *, idempotency_key: str | None = None
    ) -> m.DecisionBatchOut:
        """POST /v1/policies/{id}/decisions/batch: one action per state of `body.states`, all recorded
        together (or, one state at fault, none), in order."""
        return await self._run(calls.create_decisions(policy_id, body, idempotency_key))

    async def reward_decision(
        self, decision_id: str, body: m.RewardIn | Body, *, idempotency_key: str | None = None
    ) -> m.RewardOut:
        """POST /v1/decisions/{id}/reward: one online update."""
        return await self._run(calls.reward_decision(decision_id, body, idempotency_key))

    async def activate_decision(
        self, decision_id: str, *, idempotency_key: str | None = None
    ) -> m.ActivationOut:
        """POST /v1/decisions/{id}/activate: start a deferred decision's reward window."""
        return await self._run(calls.activate_decision(decision_id, idempotency_key))

    async def reward_batch(
        self, policy_id: str, body: m.BatchRewardIn | Body, *, idempotency_key: str | None = None
    ) -> m.BatchRewardOut:
        """POST /v1/policies/{id}/rewards: a trajectory's rewards, one averaged update."""
        return await self._run(calls.reward_batch(policy_id, body, idempotency_key))

    async def reward_history(self, policy_id: str, *, window: int | None = None) -> m.RewardHistoryOut:
        """GET /v1/policies/{id}/rewards: counts, and the mean reward per `window` rewards."""
        return await self._run(calls.reward_history(policy_id, window))

    async def policy_rollout(
        self,
        policy_id: str,
        *,
        seed: int | None = None,
        greedy: bool | None = None,
        max_steps: int | None = None,
    ) -> m.RolloutOut:
        """GET /v1/policies/{id}/rollout: one Puck World episode with the current theta."""
        return await self._run(calls.policy_rollout(policy_id, seed, greedy, max_steps))

    # Episodes --------------------------------------------------------------------------------

    async def create_episode(
        self,
        policy_id: str,
        body: m.EpisodeCreate | Body | None = None,
        *,
        idempotency_key: str | None = None,
    ) -> m.EpisodeOut:
        """POST /v1/policies/{id}/episodes: an open episode; decisions join it with `episode_id`."""
        return await self._run(calls.create_episode(policy_id, body, idempotency_key))

    async def get_episode(self, episode_id: str) -> m.EpisodeOut:
        """GET /v1/episodes/{id}."""
        return await self._run(calls.get_episode(episode_id))

    async def end_episode(
        self, episode_id: str, body: m.EpisodeEnd | Body, *, idempotency_key: str | None = None
    ) -> m.EpisodeOut:
        """POST /v1/episodes/{id}/end: its rewards (one per step), one update once the policy's
        `trajectories_per_update` episodes have ended."""
        return await self._run(calls.end_episode(episode_id, body, idempotency_key))

    # Training jobs -----------------------------------------------------------------------------

    async def create_job(self, body: m.JobCreate | Body, *, idempotency_key: str | None = None) -> m.JobOut:
        """POST /v1/jobs: queue a training job (it trains a policy of its own)."""
        return await self._run(calls.create_job(body, idempotency_key))

    async def list_jobs(
        self, *, status: m.JobStatus | str | None = None, limit: int | None = None, offset: int | None = None
    ) -> m.Page[m.JobOut]:
        """GET /v1/jobs: one page, newest first, optionally of one status."""
        return await self._run(calls.list_jobs(status, limit, offset))

    async def get_job(self, job_id: str) -> m.JobOut:
        """GET /v1/jobs/{id}: status, attempts, progress."""
        return await self._run(calls.get_job(job_id))

    async def cancel_job(self, job_id: str, *, idempotency_key: str | None = None) -> m.JobOut:
        """POST /v1/jobs/{id}/cancel."""
        return await self._run(calls.cancel_job(job_id, idempotency_key))

    async def create_evaluation(
        self, policy_id: str, body: m.EvaluationCreate | Body, *, idempotency_key: str | None = None
    ) -> m.EvaluationOut:
        """POST /v1/policies/{id}/evaluations: queue an offline evaluation of candidates on its log."""
        return await self._run(calls.create_evaluation(policy_id, body, idempotency_key))

    async def list_evaluations(
        self, policy_id: str, *, limit: int | None = None, offset: int | None = None
    ) -> m.Page[m.EvaluationOut]:
        """GET /v1/policies/{id}/evaluations: one page, newest first."""
        return await self._run(calls.list_evaluations(policy_id, limit, offset))

    async def get_evaluation(self, evaluation_id: str) -> m.EvaluationOut:
        """GET /v1/evaluations/{id}: status, progress, and the estimates once it succeeded."""
        return await self._run(calls.get_evaluation(evaluation_id))

    async def cancel_evaluation(
        self, evaluation_id: str, *, idempotency_key: str | None = None
    ) -> m.EvaluationOut:
        """POST /v1/evaluations/{id}/cancel."""
        return await self._run(calls.cancel_evaluation(evaluation_id, idempotency_key))

    async def create_challenger(
        self, policy_id: str, body: m.ChallengerCreate | Body, *, idempotency_key: str | None = None
    ) -> m.ChallengerOut:
        """POST /v1/policies/{id}/challengers: a learner setting that learns off-policy, never served."""
        return await self._run(calls.create_challenger(policy_id, body, idempotency_key))

    async def list_challengers(self, policy_id: str) -> m.ChallengerList:
        """GET /v1/policies/{id}/challengers: each one's estimate and interval beside the champion's."""
        return await self._run(calls.list_challengers(policy_id))

    async def get_challenger(self, policy_id: str, challenger_id: str) -> m.ChallengerOut:
        """GET /v1/policies/{id}/challengers/{cid}."""
        return await self._run(calls.get_challenger(policy_id, challenger_id))

    async def get_challenger_theta(self, policy_id: str, challenger_id: str) -> m.ChallengerTheta:
        """GET /v1/policies/{id}/challengers/{cid}/theta: its own theta and learner state."""
        return await self._run(calls.get_challenger_theta(policy_id, challenger_id))

    async def put_challenger_theta(
        self, policy_id: str, challenger_id: str, body: m.ChallengerThetaIn | Body, *, if_match: int
    ) -> m.ChallengerTheta:
        """PUT /v1/policies/{id}/challengers/{cid}/theta, if it is still at version `if_match` (else
        PreconditionFailed): its next version, its scores started afresh."""
        return await self._run(calls.put_challenger_theta(policy_id, challenger_id, body, if_match))

    async def score_history(self, policy_id: str, *, challenger_id: str | None = None) -> m.ScoreHistoryOut:
        """GET /v1/policies/{id}/score-history: each challenger's and its champion's scores over the log."""
        return await self._run(calls.score_history(policy_id, challenger_id))

    async def delete_challenger(self, policy_id: str, challenger_id: str) -> None:
        """DELETE /v1/policies/{id}/challengers/{cid}."""
        return await self._run(calls.delete_challenger(policy_id, challenger_id))

    async def promote_challenger(
        self, policy_id: str, challenger_id: str, body: m.PromoteIn | Body | None = None, *,
        idempotency_key: str | None = None,
    ) -> m.RolloutEventOut:  # fmt: skip
        """POST /v1/policies/{id}/challengers/{cid}/promote: only when the rule's bound allows it."""
        return await self._run(calls.promote_challenger(policy_id, challenger_id, body, idempotency_key))

    async def rollback_policy(
        self, policy_id: str, *, idempotency_key: str | None = None
    ) -> m.RolloutEventOut:
        """POST /v1/policies/{id}/rollback: the previous champion again, as a new version."""
        return await self._run(calls.rollback_policy(policy_id, idempotency_key))

    async def rollout_history(self, policy_id: str) -> m.RolloutHistoryOut:
        """GET /v1/policies/{id}/history: every promotion and rollback."""
        return await self._run(calls.rollout_history(policy_id))

    async def get_rollout(self, policy_id: str) -> m.SafeRolloutOut:
        """GET /v1/policies/{id}/safe-rollout: the promotion rule and the rollback guard."""
        return await self._run(calls.get_rollout(policy_id))

    async def set_rollout(self, policy_id: str, body: m.RolloutSettings | Body) -> m.SafeRolloutOut:
        """PATCH /v1/policies/{id}/safe-rollout."""
        return await self._run(calls.set_rollout(policy_id, body))

    @overload
    async def job_history(
        self, job_id: str, *, window: None = None, since: int | None = None
    ) -> m.HistoryOut: ...
    @overload
    async def job_history(self, job_id: str, *, window: int, since: None = None) -> m.WindowedHistoryOut: ...
    async def job_history(
        self, job_id: str, *, window: int | None = None, since: int | None = None
    ) -> m.HistoryOut | m.WindowedHistoryOut:
        """GET /v1/jobs/{id}/history: every epoch (after `since`), or the mean per `window` epochs."""
        if window is not None:
            return await self._run(calls.job_history_windows(job_id, window))
        return await self._run(calls.job_history(job_id, since))

    async def job_events(self, job_id: str) -> AsyncIterator[JobEvent]:
        """GET /v1/jobs/{id}/events: the job at each change, until (and with) its `end` event."""
        response = await self._send(calls.job_events(job_id), stream=True)
        try:
            parser = EventParser(response)
            async for line in response.aiter_lines():
                event = parser.feed(line)
                if event is not None:
                    yield event
                    if event.event == "end":
                        return
        finally:
            await response.aclose()

    # Health ------------------------------------------------------------------------------------

    async def healthz(self) -> m.Health:
        """GET /healthz: the process answers."""
        return await self._run(calls.healthz())

    async def readyz(self) -> m.Ready:
        """GET /readyz: database reachable, schema at head (Unavailable otherwise; not retried)."""
        return await self._run(calls.readyz())

    async def metrics(self) -> str:
        """GET /metrics: the Prometheus text."""
        return await self._run(calls.metrics())
