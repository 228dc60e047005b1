"""The client against a real `pgs serve` (tests/client/conftest.py), on SQLite and PostgreSQL: every
operation of the API through its method, and every problem type the server answers turned into its
exception, with `detail`, the field errors and `retry_after` kept."""

from __future__ import annotations

import asyncio

import httpx
import pytest

import pgs_client as pc
from pgs_client import models as m
from pgs_client.errors import error_for
from tests.client.conftest import MAX_ACTIVE_JOBS, MAX_BODY_BYTES, Live

pytestmark = pytest.mark.slow  # a real server


def test_every_operation_through_the_client(live: Live) -> None:
    with live.client() as pgs:
        assert pgs.healthz().status == "ok"
        assert pgs.readyz().status == "ready"
        assert "pgs_http_requests" in pgs.metrics() or "# HELP" in pgs.metrics()

        policy = pgs.create_policy(m.PolicyCreate(template="hello_world", init=m.InitSpec(seed=1)))
        assert (
            isinstance(policy, m.PolicyOut) and policy.version == 0 and policy.heads[0].actions[1] == "middle"
        )
        assert policy.id in [p.id for p in pgs.list_policies(limit=100).items]
        assert pgs.get_policy(policy.id) == policy
        renamed = pgs.patch_policy(policy.id, {"name": "renamed", "learning_rate": 0.2})
        assert (renamed.name, renamed.learning_rate) == ("renamed", 0.2)

        decision = pgs.create_decision(policy.id, {"state": [1.0]})
        assert decision.recorded and decision.id is not None
        assert decision.probability == decision.heads[0].probabilities[decision.heads[0].index]
        reward = pgs.reward_decision(decision.id, m.RewardIn(reward=1.0))
        assert reward.policy_version == 1

        deferred = pgs.create_decision(policy.id, m.DecisionCreate(state=[1.0], activate=False))
        assert deferred.id is not None
        activated = pgs.activate_decision(deferred.id)
        assert activated.decision_id == deferred.id
        batch = pgs.create_decisions(policy.id, m.DecisionBatchIn(states=[[1.0], [1.0], [1.0]]))
        assert [d.recorded for d in batch.decisions] == [True] * 3
        ids = [str(d.id) for d in batch.decisions]
        rewarded = pgs.reward_batch(policy.id, {"rewards": [{"decision_id": i, "reward": 0.5} for i in ids]})
        assert (rewarded.count, rewarded.mean_reward, rewarded.policy_version) == (3, 0.5, 2)
        history = pgs.reward_history(policy.id, window=2)
        assert (history.count, history.by_source["client"], [w.count for w in history.windows]) == (
            4,
            4,
            [2, 2],
        )

        theta = pgs.get_theta(policy.id)
        assert theta.version == 2 and theta.shape == (1, 3)
        imported = pgs.put_theta(policy.id, {"theta": [[0.0, 0.0, 0.0]]}, if_match=theta.version)
        assert imported.theta == [[0.0, 0.0, 0.0]] and imported.version == 3

        puck = pgs.create_policy({"template": "puck_world"})
        rollout = pgs.policy_rollout(puck.id, seed=3, max_steps=20)
        assert rollout.steps == len(rollout.actions) <= 20 and rollout.return_ == pytest.approx(
            sum(rollout.rewards)
        )
        assert rollout.model_dump(by_alias=True)["return"] == rollout.return_

        job = pgs.create_job(m.JobCreate(environment="hello_world", epochs=5, seed=1))
        assert job.status == m.JobStatus.QUEUED  # --workers 0: it waits
        assert pgs.get_job(job.id).id == job.id
        assert job.id in [j.id for j in pgs.list_jobs(status="queued", limit=100).items]
        assert pgs.job_history(job.id).points == []
        assert pgs.job_history(job.id, window=10).window == 10
        cancelled = pgs.cancel_job(job.id)
        assert cancelled.status == m.JobStatus.CANCELLED
        events = list(pgs.job_events(job.id))
        assert [e.event for e in events] == ["end"] and events[0].job.status == m.JobStatus.CANCELLED

        pgs.delete_policy(puck.id)
        with pytest.raises(pc.NotFound):
            pgs.get_policy(puck.id)

        # Safe rollout (--workers 0: no chore has scored anything, so no bound allows a promotion)
        champion = pgs.create_policy({"features": 1, "heads": [{"name": "a", "actions": ["x", "y"]}]})
        challenger = pgs.create_challenger(champion.id, {"learner": {"kind": "policy_gradient"}})
        assert pgs.get_challenger(champion.id, challenger.id) == challenger
        assert [c.id for c in pgs.list_challengers(champion.id).items] == [challenger.id]
        exported = pgs.get_challenger_theta(champion.id, challenger.id)
        assert exported.theta == [[0.0, 0.0]]
        imported = pgs.put_challenger_theta(
            champion.id, challenger.id, {"theta": [[0.5, -0.5]]}, if_match=exported.version
        )
        assert imported.theta == [[0.5, -0.5]] and imported.version == exported.version + 1
        with pytest.raises(pc.PreconditionFailed):
            pgs.put_challenger_theta(champion.id, challenger.id, {"theta": [[0.0, 0.0]]}, if_match=0)
        scored = pgs.score_history(champion.id, challenger_id=challenger.id)
        assert [(c.challenger_id, c.points) for c in scored.items] == [(challenger.id, [])]
        with pytest.raises(pc.Conflict):
            pgs.promote_challenger(champion.id, challenger.id)
        promoted = pgs.promote_challenger(champion.id, challenger.id, {"force": True})
        assert (promoted.kind, promoted.trigger) == ("promotion", "manual")
        assert pgs.get_policy(champion.id).learner.kind == "policy_gradient"
        rolled_back = pgs.rollback_policy(champion.id)
        assert rolled_back.kind == "rollback"
        assert pgs.get_policy(champion.id).learner.kind == "softmax_regression"
        assert {e.id for e in pgs.rollout_history(champion.id).items} == {promoted.id, rolled_back.id}
        guarded = pgs.set_rollout(champion.id, {"rollback_guard": {"window": 50}})
        assert pgs.get_rollout(champion.id) == guarded
        faster = {"learner": {"kind": "softmax_regression", "learning_rate": 2}}
        other = pgs.create_challenger(champion.id, faster)
        pgs.delete_challenger(champion.id, other.id)
        with pytest.raises(pc.NotFound):
            pgs.get_challenger(champion.id, other.id)


def raw(
    live: Live, method: str, path: str, *, content: bytes | None = None, json: object = None
) -> httpx.Response:
    """A request the client's methods would not send, with the server's key."""
    headers = {"Authorization": f"Bearer {live.api_key}"}
    if content is not None:
        headers["Content-Type"] = "application/json"
    return httpx.request(method, live.url + path, headers=headers, content=content, json=json, timeout=10)


def test_every_problem_type_becomes_its_exception(live: Live) -> None:
    with live.client(retry=pc.Retry(attempts=1)) as pgs:
        policy = pgs.create_policy({"template": "hello_world"})
        decision = pgs.create_decision(policy.id, {"state": [1.0]})
        assert decision.id is not None
        pgs.reward_decision(decision.id, {"reward": 1.0})

        with pytest.raises(pc.Conflict, match="already rewarded") as conflict:
            pgs.reward_decision(decision.id, {"reward": 1.0})
        assert conflict.value.status == 409 and conflict.value.type == "/problems/conflict"

        with pytest.raises(pc.NotFound) as missing:
            pgs.get_policy("no-such-policy")
        assert "no-such-policy" in missing.value.detail and missing.value.request_id

        with pytest.raises(pc.ValidationProblem) as invalid:
            pgs.reward_decision(decision.id, {"reward": 2e6})
        assert [e.pointer for e in invalid.value.errors] == ["/reward"]
        assert isinstance(invalid.value, pc.UnprocessableContent) and invalid.value.detail.startswith(
            "reward"
        )

        with pytest.raises(pc.InvalidInput) as refused:
            pgs.create_decision(policy.id, {"state": [1.0, 2.0]})
        assert [e.type for e in refused.value.errors] == ["state_length"]
        assert "/state: expected 1 numbers, got 2 (state_length)" in str(refused.value)

        theta = pgs.get_theta(policy.id)
        with pytest.raises(pc.PreconditionFailed):
            pgs.put_theta(policy.id, {"theta": [[0.0, 0.0, 0.0]]}, if_match=theta.version - 1)

        with pytest.raises(pc.PayloadTooLarge):
            pgs.create_policy(
                {
                    "features": 1,
                    "heads": [{"name": "h", "actions": [str(i) for i in range(MAX_BODY_BYTES // 4)]}],
                }
            )

        jobs = [pgs.create_job({"environment": "hello_world", "epochs": 1}) for _ in range(MAX_ACTIVE_JOBS)]
        with pytest.raises(pc.TooManyRequests) as limited:
            pgs.create_job({"environment": "hello_world", "epochs": 1})
        assert limited.value.retry_after is not None and limited.value.retry_after > 0
        for job in jobs:
            pgs.cancel_job(job.id)

    with live.client(api_key="") as anonymous, pytest.raises(pc.Unauthorized) as unauthorized:
        anonymous.list_policies()
    assert unauthorized.value.response.headers["www-authenticate"] == "Bearer"
    with live.client(api_key="pgs_0000_wrong") as wrong, pytest.raises(pc.Unauthorized):
        wrong.get_policy(policy.id)

    # What the client's methods cannot send, sent raw: the answers still map.
    assert isinstance(error_for(raw(live, "POST", "/v1/policies", content=b"{")), pc.MalformedJson)
    assert isinstance(error_for(raw(live, "DELETE", "/v1/jobs")), pc.MethodNotAllowed)
    assert isinstance(
        error_for(raw(live, "PUT", f"/v1/policies/{policy.id}/theta", json={"theta": [[0, 0, 0]]})),
        pc.PreconditionRequired,
    )
    assert isinstance(error_for(raw(live, "GET", "/v1/nowhere")), pc.NotFound)


def test_the_async_client_runs_the_loop_concurrently(live: Live) -> None:
    async def run() -> tuple[int, int, list[str]]:
        async with pc.AsyncClient(live.url, api_key=live.api_key) as pgs:
            policy = await pgs.create_policy({"template": "hello_world"})
            decisions = await asyncio.gather(
                *(pgs.create_decision(policy.id, {"state": [1.0]}) for _ in range(8))
            )
            ids = [str(d.id) for d in decisions]
            await asyncio.gather(*(pgs.reward_decision(i, {"reward": 1.0}) for i in ids))
            episode = await pgs.create_episode(policy.id)
            steps = await pgs.create_decisions(
                policy.id, {"states": [[1.0]] * 3, "episode_ids": [episode.id] * 3}
            )
            ended = await pgs.end_episode(episode.id, {"rewards": [1.0, 0.0, 1.0]})
            assert (ended.status, ended.steps, ended.return_) == ("applied", 3, 2.0)
            with pytest.raises(pc.Conflict):
                await pgs.end_episode(episode.id, {"rewards": [1.0, 0.0, 1.0]})
            assert (await pgs.get_episode(episode.id)).status == "applied"
            version = (await pgs.get_policy(policy.id)).version
            return len(set(ids)), version, [str(d.step) for d in steps.decisions]

    assert asyncio.run(run()) == (8, 9, ["0", "1", "2"])  # 8 rewards and 1 episode: 9 updates
