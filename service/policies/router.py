"""HTTP routes of policies, decisions and rewards. Thin: parse, call the service, shape."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Header, Path, Query, Request, Response, status

from service.api.deps import PageDep, PolicyId, SessionDep, SettingsDep
from service.api.fast_routes import FastRoute
from service.auth.caller import Caller, CallerDep, caller_of
from service.config import Settings
from service.errors import InvalidInput
from service.observability.metrics import count_decision, count_update
from service.policies import service
from service.policies.batch_json import decisions_json
from service.policies.deps import WriterDep, get_writer
from service.policies.models import Policy
from service.policies.schemas import (
    ActivationOut,
    BaselineOut,
    BaselineSpec,
    BatchRewardIn,
    BatchRewardOut,
    DecisionBatchIn,
    DecisionBatchOut,
    DecisionCreate,
    DecisionOut,
    OnlineOptions,
    PolicyCreate,
    PolicyOut,
    PolicyPatch,
    RewardHistoryOut,
    RewardIn,
    RewardModelSpec,
    RewardOut,
    RolloutOut,
    ThetaIn,
    ThetaOut,
)
from service.policies.writes import Decide, DecideMany, DecisionMade, DecisionsMade, Reward, RewardsApplied
from service.schemas import ID_PATTERN, Page
from service.writes.writer import Writer

router = APIRouter(prefix="/v1", tags=["policies"])
DecisionId = Annotated[str, Path(pattern=ID_PATTERN, description="A decision id.")]

PROBLEMS: dict[int | str, dict[str, Any]] = {
    code: {
        "description": text,
        "content": {
            "application/problem+json": {
                "example": {"type": f"/problems/{slug}", "title": title, "status": code, "detail": detail}
            }
        },
    }
    for code, slug, title, text, detail in [
        (404, "not-found", "Not Found", "Unknown id", "There is no policy 8d3c...; check the id."),
        (409, "conflict", "Conflict", "Already done", "Decision 5a1e... was already rewarded."),
        (
            422,
            "validation-error",
            "Unprocessable Content",
            "Invalid input",
            "state: expected 4 numbers, got 3",
        ),
    ]
}


def _policy_out(policy: Policy) -> PolicyOut:
    return PolicyOut(
        id=policy.id,
        name=policy.name,
        template=policy.template,
        features=policy.state_size,
        feature_map=policy.feature_map,
        bias=policy.bias,
        n_features=policy.n_features,
        n_outputs=sum(len(h["actions"]) for h in policy.heads),
        heads=policy.heads,
        learning_rate=policy.learning_rate,
        objective=policy.objective,
        derivative=policy.derivative,
        baseline=BaselineOut.of(policy),
        min_probability=policy.min_probability,
        reward_model=RewardModelSpec.of(policy),
        reward_wait_seconds=policy.reward_wait_seconds,
        default_reward=policy.default_reward,
        reward_to_go=policy.reward_to_go,
        gamma=policy.gamma,
        episode_baseline=policy.episode_baseline,
        trajectories_per_update=policy.trajectories_per_update,
        learner=service.learner_of(policy),
        abandoned_episodes=policy.abandoned_episodes,
        version=policy.version,
        created_at=policy.created_at,
        updated_at=policy.updated_at,
    )


def _theta_out(policy: Policy) -> ThetaOut:
    theta = service.theta_of(policy)
    weights = service.reward_model_weights_of(policy)
    return ThetaOut(
        policy_id=policy.id,
        version=policy.version,
        shape=theta.shape,
        theta=theta.tolist(),
        baseline=policy.baseline_value,
        reward_model_weights=None if weights is None else weights.tolist(),
        options=OnlineOptions(
            baseline=BaselineSpec(kind=policy.baseline_kind, rate=policy.baseline_rate),
            min_probability=policy.min_probability,
            reward_model=RewardModelSpec.of(policy),
            reward_wait_seconds=policy.reward_wait_seconds,
            default_reward=policy.default_reward,
            reward_to_go=policy.reward_to_go,
            gamma=policy.gamma,
            episode_baseline=policy.episode_baseline,
            trajectories_per_update=policy.trajectories_per_update,
        ),
        learner=service.learner_of(policy),
        learner_state=service.learner_state_of(policy),
    )


# The hot routes: decisions and rewards. Each has two doors, the FastAPI route below and the
# fast path (FAST_ROUTES, served by service.api.fast_routes), which call the same handler.


def decision_body(made: DecisionMade) -> dict[str, Any]:
    """A decision as DecisionOut shapes it on the wire."""
    return {
        "id": made.id, "policy_id": made.policy_id, "policy_version": made.policy_version,
        "recorded": made.recorded,
        "heads": [{"name": h.name, "index": h.index, "label": h.label, "probabilities": h.probabilities}
                  for h in made.heads],
        "probability": made.probability, "episode_id": made.episode_id, "step": made.step,
    }  # fmt: skip


async def decide(writer: Writer, caller: Caller, policy_id: str, body: DecisionCreate) -> dict[str, Any]:
    greedy = body.mode == "greedy"
    op = Decide(
        policy_id, body.state, greedy=greedy, record=body.record, caller=caller, allowed=body.allowed,
        activate=body.activate, episode_id=body.episode_id,
    )  # fmt: skip
    made = await writer.commit(op, DecisionMade)  # returns once committed; a refusal raises
    count_decision(body.record)
    return decision_body(made)


async def decide_batch(
    writer: Writer, caller: Caller, settings: Settings, policy_id: str, body: DecisionBatchIn
) -> bytes:
    """The batch's answer, as JSON text already (service/policies/batch_json.py)."""
    if len(body.states) > settings.max_batch:
        message = f"at most {settings.max_batch} states per request (PGS_MAX_BATCH), got {len(body.states)}"
        raise InvalidInput(
            f"states: {message}; nothing was recorded. Split the batch.",
            errors=[
                {"loc": ["body", "states"], "pointer": "/states", "message": message, "type": "too_long"}
            ],
        )
    op = DecideMany(
        policy_id, body.states, greedy=body.mode == "greedy", record=body.record, caller=caller,
        allowed=body.allowed, activate=body.activate, episode_ids=body.episode_ids,
    )  # fmt: skip
    made = await writer.commit(op, DecisionsMade)  # returns once committed; a refusal raises
    count_decision(body.record, len(body.states))
    return decisions_json(made)


async def reward_one(writer: Writer, caller: Caller, decision_id: str, body: RewardIn) -> dict[str, Any]:
    applied = await writer.commit(Reward(items=[(decision_id, body.reward)], caller=caller), RewardsApplied)
    if not applied.attached:  # attached to an episode's step: its end makes the update
        count_update(1, applied.delays)
    return {"decision_id": decision_id, "policy_id": applied.policy_id, "reward": body.reward,
            "policy_version": applied.policy_version}  # fmt: skip


async def reward_many(writer: Writer, caller: Caller, policy_id: str, body: BatchRewardIn) -> dict[str, Any]:
    items = [(r.decision_id, r.reward) for r in body.rewards]
    applied = await writer.commit(Reward(items=items, policy_id=policy_id, caller=caller), RewardsApplied)
    if not applied.attached:
        count_update(len(items), applied.delays)
    return {"policy_id": applied.policy_id, "policy_version": applied.policy_version,
            "count": applied.count, "mean_reward": applied.mean_reward}  # fmt: skip


@router.post(
    "/policies/{policy_id}/decisions",
    status_code=status.HTTP_201_CREATED,
    response_model=DecisionOut,
    summary="Ask the policy for an action",
    responses={404: PROBLEMS[404], 422: PROBLEMS[422]},
)
async def create_decision(
    policy_id: PolicyId, body: DecisionCreate, writer: WriterDep, caller: CallerDep
) -> dict[str, Any]:
    """Samples every head (or takes its argmax with `mode: greedy`). A recorded decision is
    committed before the response and can be rewarded once; `record: false` is a dry run."""
    return await decide(writer, caller, policy_id, body)


@router.post(
    "/policies/{policy_id}/decisions/batch",
    status_code=status.HTTP_201_CREATED,
    response_model=DecisionBatchOut,
    summary="Ask the policy for many actions at once",
    responses={404: PROBLEMS[404], 422: PROBLEMS[422]},
)
async def create_decisions(
    policy_id: PolicyId, body: DecisionBatchIn, writer: WriterDep, caller: CallerDep, settings: SettingsDep
) -> Response:
    """Up to PGS_MAX_BATCH states (1,024 by default): each answered exactly as a single decision of
    the same state would be, in order, all committed in one transaction before the response. A
    state at fault (wrong length, bad mask) refuses the whole batch (422 naming its index); nothing
    is recorded then."""
    content = await decide_batch(writer, caller, settings, policy_id, body)  # DecisionBatchOut's JSON
    return Response(content, status_code=status.HTTP_201_CREATED, media_type="application/json")


@router.post(
    "/decisions/{decision_id}/reward",
    response_model=RewardOut,
    summary="Reward a decision: one online update",
    responses={404: PROBLEMS[404], 409: PROBLEMS[409], 422: PROBLEMS[422]},
)
async def reward_decision(
    decision_id: DecisionId, body: RewardIn, writer: WriterDep, caller: CallerDep
) -> dict[str, Any]:
    """theta <- theta + alpha * R * grad pr_a (the article's Hello World step), atomically."""
    return await reward_one(writer, caller, decision_id, body)


@router.post(
    "/policies/{policy_id}/rewards",
    response_model=BatchRewardOut,
    summary="Reward a trajectory: one update averaged over its decisions",
    responses={404: PROBLEMS[404], 409: PROBLEMS[409], 422: PROBLEMS[422]},
)
async def reward_batch(
    policy_id: PolicyId, body: BatchRewardIn, writer: WriterDep, caller: CallerDep
) -> dict[str, Any]:
    """theta <- theta + alpha * (1/T) sum_t R_t grad pr_{a_t}; all or nothing."""
    return await reward_many(writer, caller, policy_id, body)


# The fast door: the same handlers, given the dependencies FastAPI's door resolves for them.


async def _fast_decide(request: Request, params: dict[str, str], body: DecisionCreate) -> dict[str, Any]:
    return await decide(await get_writer(request), caller_of(request), params["policy_id"], body)


async def _fast_decide_batch(request: Request, params: dict[str, str], body: DecisionBatchIn) -> bytes:
    writer, settings = await get_writer(request), request.app.state.settings
    return await decide_batch(writer, caller_of(request), settings, params["policy_id"], body)


async def _fast_reward(request: Request, params: dict[str, str], body: RewardIn) -> dict[str, Any]:
    return await reward_one(await get_writer(request), caller_of(request), params["decision_id"], body)


async def _fast_rewards(request: Request, params: dict[str, str], body: BatchRewardIn) -> dict[str, Any]:
    return await reward_many(await get_writer(request), caller_of(request), params["policy_id"], body)


FAST_ROUTES = [
    FastRoute("/v1/policies/{policy_id}/decisions", DecisionCreate, _fast_decide, status_code=201),
    FastRoute(
        "/v1/policies/{policy_id}/decisions/batch", DecisionBatchIn, _fast_decide_batch, status_code=201
    ),
    FastRoute("/v1/decisions/{decision_id}/reward", RewardIn, _fast_reward),
    FastRoute("/v1/policies/{policy_id}/rewards", BatchRewardIn, _fast_rewards),
]


@router.post(
    "/decisions/{decision_id}/activate",
    response_model=ActivationOut,
    summary="Start a deferred decision's reward window",
    responses={404: PROBLEMS[404]},
)
def activate_decision(decision_id: DecisionId, session: SessionDep, caller: CallerDep) -> ActivationOut:
    """For a decision made with `"activate": false`: its reward window (and so its default reward)
    starts now. Activating again changes nothing and answers the first activation's time."""
    activated_at = service.activate_decision(session, decision_id, caller=caller)
    return ActivationOut(decision_id=decision_id, activated_at=activated_at)


@router.post(
    "/policies",
    status_code=status.HTTP_201_CREATED,
    response_model=PolicyOut,
    summary="Create a policy",
    responses={422: PROBLEMS[422]},
)
def create_policy(
    body: PolicyCreate, session: SessionDep, settings: SettingsDep, caller: CallerDep, response: Response
) -> PolicyOut:
    """From a template (`hello_world`, `puck_world`; any field overridable) or fully specified."""
    limits = service.Limits(max_parameters=settings.max_parameters)
    policy = service.create_policy(session, body, limits, caller=caller)
    response.headers["Location"] = f"/v1/policies/{policy.id}"
    return _policy_out(policy)


@router.get("/policies", response_model=Page[PolicyOut], summary="List policies, newest first")
def list_policies(session: SessionDep, page: PageDep, caller: CallerDep) -> Page[PolicyOut]:
    items, total = service.list_policies(session, caller=caller, limit=page.limit, offset=page.offset)
    return Page(items=[_policy_out(p) for p in items], total=total, limit=page.limit, offset=page.offset)


@router.get(
    "/policies/{policy_id}", response_model=PolicyOut, summary="Read a policy", responses={404: PROBLEMS[404]}
)
def get_policy(policy_id: PolicyId, session: SessionDep, caller: CallerDep) -> PolicyOut:
    return _policy_out(service.get_policy(session, policy_id, caller=caller))


@router.patch(
    "/policies/{policy_id}",
    response_model=PolicyOut,
    summary="Rename, or change the learning rate, the baseline or the exploration floor",
    responses={404: PROBLEMS[404], 422: PROBLEMS[422]},
)
def patch_policy(policy_id: PolicyId, body: PolicyPatch, session: SessionDep, caller: CallerDep) -> PolicyOut:
    return _policy_out(service.patch_policy(session, policy_id, body, caller=caller))


@router.delete(
    "/policies/{policy_id}",
    status_code=status.HTTP_204_NO_CONTENT,
    summary="Delete a policy and its decisions",
    responses={404: PROBLEMS[404]},
)
def delete_policy(policy_id: PolicyId, session: SessionDep, caller: CallerDep) -> Response:
    service.delete_policy(session, policy_id, caller=caller)
    return Response(status_code=status.HTTP_204_NO_CONTENT)


@router.get(
    "/policies/{policy_id}/theta",
    response_model=ThetaOut,
    summary="Export theta",
    responses={404: PROBLEMS[404]},
)
def get_theta(policy_id: PolicyId, session: SessionDep, caller: CallerDep, response: Response) -> ThetaOut:
    """The parameters, with the version in `ETag`; send it back as `If-Match` to replace them."""
    policy = service.get_policy(session, policy_id, caller=caller)
    response.headers["ETag"] = f'"{policy.version}"'
    return _theta_out(policy)


@router.put(
    "/policies/{policy_id}/theta",
    response_model=ThetaOut,
    summary="Import theta",
    responses={
        404: PROBLEMS[404],
        412: {"description": "The version in If-Match is stale"},
        428: {"description": "If-Match is missing"},
        422: PROBLEMS[422],
    },
)
def put_theta(
    policy_id: PolicyId,
    body: ThetaIn,
    session: SessionDep,
    caller: CallerDep,
    response: Response,
    if_match: Annotated[str | None, Header(description="The version read, e.g. 3")] = None,
) -> ThetaOut:
    policy = service.replace_theta(
        session, policy_id, body.theta, body.baseline, if_match, caller=caller, options=body.options,
        reward_model_weights=body.reward_model_weights, learner=body.learner,
        learner_state=body.learner_state,
    )  # fmt: skip
    response.headers["ETag"] = f'"{policy.version}"'
    return _theta_out(policy)


@router.get(
    "/policies/{policy_id}/rewards",
    response_model=RewardHistoryOut,
    summary="Reward history",
    responses={404: PROBLEMS[404]},
)
def reward_history(
    policy_id: PolicyId,
    session: SessionDep,
    caller: CallerDep,
    window: Annotated[int, Query(ge=1, le=100_000)] = 10,
) -> RewardHistoryOut:
    """Count and mean of the rewards, and the mean per `window` rewarded decisions (oldest first)."""
    return service.reward_history(session, policy_id, window, caller=caller)


# Rollouts: appended after the routes above (their order is the OpenAPI document's).
ROLLOUT_PROBLEM: dict[str, Any] = {"content": {"application/problem+json": {}}}


@router.get(
    "/policies/{policy_id}/rollout",
    response_model=RolloutOut,
    summary="Run the policy once in Puck World",
    responses={404: ROLLOUT_PROBLEM, 422: ROLLOUT_PROBLEM},
)
def policy_rollout(
    policy_id: PolicyId,
    session: SessionDep,
    settings: SettingsDep,
    caller: CallerDep,
    seed: Annotated[int | None, Query(ge=0, le=2**63 - 1, description="Same seed, same episode")] = None,
    greedy: Annotated[bool, Query(description="argmax actions instead of sampling")] = False,
    max_steps: Annotated[int, Query(ge=1)] = 300,
) -> RolloutOut:
    """The trajectory (states, actions, rewards, reached) with the current theta, for plots and replays."""
    out = service.policy_rollout(
        session, policy_id, caller=caller, seed=seed, greedy=greedy, max_steps=max_steps, settings=settings
    )
    return RolloutOut(**{**out, "return_": out["return"]})
