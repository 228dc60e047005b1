"""Policies: create from a template or a full specification, read, change, delete; theta
export and import; the reward history; rollouts. Decisions and rewards go through `writer.py`."""

from __future__ import annotations

import random
from dataclasses import dataclass
from datetime import datetime
from typing import Any

import numpy as np
from sqlalchemy.orm import Session

from service.auth.caller import Caller
from service.config import Settings
from service.db import newest_first_page, utcnow
from service.errors import Conflict, InvalidInput, NotFound, PreconditionFailed, PreconditionRequired
from service.learners import ARTICLE, ARTICLE_OPTIONS, RECOMMENDED, LearnerSpec, settings_to_json
from service.policies import repository as repo
from service.policies.domain import state_from_bytes, state_to_bytes, theta_from_bytes, theta_to_bytes
from service.policies.models import Policy
from service.policies.schemas import (
    LearnerStateBody,
    OnlineOptions,
    PolicyCreate,
    PolicyPatch,
    RewardHistoryOut,
    RewardWindow,
)
from service.rl.features import n_features_for
from service.rl.hello_world import HELLO_WORLD_ACTIONS
from service.rl.learner import LearnerState
from service.rl.policy import SoftmaxLinearPolicy
from service.rl.puck_world import (
    PUCK_WORLD_BAD_THETA,
    PUCK_WORLD_HEAD_SIZES,
    PUCK_WORLD_HEADS,
    PuckWorldParams,
)
from service.rl.reinforce import rollout


@dataclass(frozen=True)
class Limits:
    max_parameters: int


# What the article's online loop does: no baseline, no exploration floor, no reward model.
ONLINE_DEFAULTS: dict[str, Any] = {
    "baseline": {"kind": "none", "rate": 0.1},
    "min_probability": 0.0,
    "reward_model": {"kind": "none", "rate": 0.3, "step": "natural"},
    "reward_wait_seconds": None,
    "default_reward": None,
    # Episodes: returns to go, undiscounted, no baseline, one episode per update (docs/engine.md).
    "reward_to_go": True,
    "gamma": 1.0,
    "episode_baseline": "none",
    "trajectories_per_update": 1,
}
EPISODE_OPTIONS = ("reward_to_go", "gamma", "episode_baseline", "trajectories_per_update")

# The article's two examples as policy templates; a request may override any field.
TEMPLATES: dict[str, dict[str, Any]] = {
    "hello_world": {
        "name": "hello-world",
        "features": 1,
        "feature_map": "identity",
        "bias": False,
        "heads": [{"name": "action", "actions": list(HELLO_WORLD_ACTIONS)}],
        "init": {"distribution": "uniform", "low": -0.5, "high": 0.5, "seed": None},
        "learning_rate": 0.1,
        "objective": "probability",
        "derivative": "analytic",
        **ONLINE_DEFAULTS,
    },
    "puck_world": {
        "name": "puck-world",
        "features": 4,
        "feature_map": "puck_direction",
        "bias": False,
        "heads": [{"name": name, "actions": list(actions)} for name, actions in PUCK_WORLD_HEADS],
        "theta": np.asarray(PUCK_WORLD_BAD_THETA).tolist(),
        "learning_rate": 0.5,
        "objective": "probability",
        "derivative": "analytic",
        **ONLINE_DEFAULTS,
    },
}
DEFAULTS: dict[str, Any] = {
    "feature_map": "identity",
    "bias": False,
    "learning_rate": 0.1,
    "objective": "probability",
    "derivative": "analytic",
    "init": {"distribution": "uniform", "low": -0.5, "high": 0.5, "seed": None},
    **ONLINE_DEFAULTS,
}


def _field_error(field: str, message: str) -> InvalidInput:
    return InvalidInput(
        f"{field}: {message}",
        errors=[{"loc": ["body", field], "pointer": f"/{field}", "message": message, "type": "value_error"}],
    )


def _resolve(body: PolicyCreate) -> dict[str, Any]:
    given = body.model_dump(exclude_none=True, exclude={"template"})
    spec = dict(TEMPLATES[body.template]) if body.template else dict(DEFAULTS)
    if "theta" in given or "init" in given:
        spec.pop("theta", None)
        spec.pop("init", None)
    spec.update(given)
    for required in ("features", "heads"):
        if required not in spec:
            raise _field_error(required, "is required without a template")
    spec.setdefault("name", "policy")
    return spec


def create_policy(session: Session, body: PolicyCreate, limits: Limits, *, caller: Caller) -> Policy:
    spec = _resolve(body)
    features, feature_map, bias = spec["features"], spec["feature_map"], spec["bias"]
    if feature_map == "puck_direction":
        if features != 4:
            raise _field_error(
                "features", "puck_direction takes the state [x_puck, y_puck, x_target, y_target]: 4"
            )
        if bias:
            raise _field_error("bias", "puck_direction has no bias column")
    n_features = n_features_for(feature_map, features, bias=bias)
    n_outputs = sum(len(h["actions"]) for h in spec["heads"])
    names = [h["name"] for h in spec["heads"]]
    if len(set(names)) != len(names):
        raise _field_error("heads", "head names must all be different")
    if n_features * n_outputs > limits.max_parameters:
        raise _field_error(
            "heads",
            f"theta would have {n_features * n_outputs:,} parameters "
            f"({n_features} x {n_outputs}); the limit is {limits.max_parameters:,}",
        )
    _check_floor(spec["min_probability"], [len(h["actions"]) for h in spec["heads"]])
    check_one_control_variate(spec["baseline"]["kind"], spec["reward_model"]["kind"])
    learner = _learner_of(body)
    check_learner(learner, spec["baseline"]["kind"], spec["reward_model"]["kind"])
    theta = (
        _checked_theta(spec["theta"], (n_features, n_outputs))
        if "theta" in spec
        else _initial_theta(_init_for(learner, body, spec["init"]), (n_features, n_outputs))
    )
    now = utcnow()
    policy = Policy(
        name=spec["name"],
        template=body.template,
        state_size=features,
        feature_map=feature_map,
        bias=bias,
        n_features=n_features,
        heads=spec["heads"],
        theta=theta_to_bytes(theta),
        learning_rate=spec["learning_rate"],
        objective=spec["objective"],
        derivative=spec["derivative"],
        baseline_kind=spec["baseline"]["kind"],
        baseline_rate=spec["baseline"]["rate"],
        baseline_value=0.0,
        min_probability=spec["min_probability"],
        reward_model_kind=spec["reward_model"]["kind"],
        reward_model_rate=spec["reward_model"]["rate"],
        reward_model_step=spec["reward_model"]["step"],
        reward_model_weights=None,
        reward_wait_seconds=spec["reward_wait_seconds"],
        default_reward=spec["default_reward"],
        **{option: spec[option] for option in EPISODE_OPTIONS},
        learner=settings_to_json(learner.settings()),
        learner_state=None,
        version=0,
        owner_id=caller.key_id,
        created_at=now,
        updated_at=now,
    )
    session.add(policy)
    session.flush()
    return policy


def _learner_of(body: PolicyCreate) -> LearnerSpec:
    """The learner asked for; else the article's for a template or a body that sets one of the
    article rule's own settings; else the recommended one (service/learners.py)."""
    if body.learner is not None:
        return body.learner
    asks_for_article = body.template is not None or any(getattr(body, o) is not None for o in ARTICLE_OPTIONS)
    return LearnerSpec.of(ARTICLE if asks_for_article else RECOMMENDED)


def _init_for(learner: LearnerSpec, body: PolicyCreate, init: dict[str, Any]) -> dict[str, Any]:
    """The article's U[-0.5, 0.5) for its rule; zeros for a normalised learner not told otherwise:
    its theta is scale-free only from a start that is (a random theta times a feature in the
    hundreds would decide before any reward, and differently at another scale), as VW's 0 is."""
    if learner.kind == "article" or body.init is not None:
        return init
    return {"distribution": "zeros"}


def check_learner(learner: LearnerSpec, baseline_kind: str, reward_model_kind: str) -> None:
    """A normalised learner has its own baseline or model: the article rule's would be ignored."""
    if learner.kind == "article":
        return
    for field, kind in (("baseline", baseline_kind), ("reward_model", reward_model_kind)):
        if kind != "none":
            raise _field_error(
                field,
                f"the {learner.kind} learner has its own (service/rl/learner.py); this {field} is the "
                f"article rule's: set its kind to none or the learner's kind to article",
            )


def _check_floor(min_probability: float, head_sizes: list[int]) -> None:
    """eps = K * min_probability is a mixing weight: at most 1 for the largest head."""
    if min_probability * max(head_sizes) > 1.0:
        raise _field_error(
            "min_probability",
            f"{min_probability} is more than 1 / {max(head_sizes)} (the largest head's size): no "
            "distribution can give every action that much",
        )


def check_one_control_variate(baseline_kind: str, reward_model_kind: str) -> None:
    """A reward model is the baseline of its step (an action's predicted reward, in place of b):
    with both, which one weighs the reward would be a guess, so a policy has one or the other."""
    if baseline_kind != "none" and reward_model_kind != "none":
        raise _field_error(
            "reward_model",
            f"a {reward_model_kind} reward model replaces the baseline; set the baseline's kind to "
            f"none (it is {baseline_kind}) or the reward model's kind to none",
        )


def _initial_theta(init: dict[str, Any], shape: tuple[int, int]) -> np.ndarray:
    if init.get("distribution") == "zeros":
        return np.zeros(shape)
    low, high = init.get("low", -0.5), init.get("high", 0.5)
    if not low < high:
        raise _field_error("init", f"low ({low}) must be below high ({high})")
    return np.random.default_rng(init.get("seed")).uniform(low, high, size=shape)


def _checked_theta(theta: list[list[float]], shape: tuple[int, int], field: str = "theta") -> np.ndarray:
    rows = len(theta)
    if rows != shape[0] or any(len(r) != shape[1] for r in theta):
        got = f"{rows} rows" + (f" of {sorted({len(r) for r in theta})} numbers" if theta else "")
        raise _field_error(
            field, f"must be {shape[0]} rows of {shape[1]} numbers (n_features x n_outputs); got {got}"
        )
    return np.asarray(theta, dtype=np.float64)


def list_policies(session: Session, *, caller: Caller, limit: int, offset: int) -> tuple[list[Policy], int]:
    """The caller's policies, newest first."""
    return newest_first_page(session, Policy, caller.where(Policy.owner_id), limit=limit, offset=offset)


def get_policy(session: Session, policy_id: str, *, caller: Caller) -> Policy:
    """The policy, if it exists and is the caller's; another key's policy is not found either."""
    policy = repo.get_policy(session, policy_id)
    if policy is None or not caller.owns(policy.owner_id):
        raise NotFound(f"There is no policy {policy_id}.")
    return policy


def patch_policy(session: Session, policy_id: str, body: PolicyPatch, *, caller: Caller) -> Policy:
    policy = get_policy(session, policy_id, caller=caller)
    if body.min_probability is not None:
        _check_floor(body.min_probability, [len(h["actions"]) for h in policy.heads])
        policy.min_probability = body.min_probability
    baseline_kind = policy.baseline_kind if body.baseline is None else body.baseline.kind
    model_kind = policy.reward_model_kind if body.reward_model is None else body.reward_model.kind
    check_one_control_variate(baseline_kind, model_kind)
    learner = LearnerSpec.model_validate(policy.learner) if body.learner is None else body.learner
    check_learner(learner, baseline_kind, model_kind)
    if body.learner is not None:  # the state goes on learning, unless the learner's kind changes
        if policy.learner is None or body.learner.kind != policy.learner.get("kind"):
            policy.learner_state = None
        policy.learner = settings_to_json(body.learner.settings())
    if body.baseline is not None:  # b keeps its value: the running mean goes on from where it is
        policy.baseline_kind, policy.baseline_rate = body.baseline.kind, body.baseline.rate
    if body.reward_model is not None:  # W goes on learning, unless the model's kind changes
        if body.reward_model.kind != policy.reward_model_kind:
            policy.reward_model_weights = None
        model = body.reward_model
        policy.reward_model_kind, policy.reward_model_rate, policy.reward_model_step = (
            model.kind,
            model.rate,
            model.step,
        )
    options = {"name", "learning_rate", "reward_wait_seconds", "default_reward", *EPISODE_OPTIONS}
    for field, value in body.model_dump(exclude_none=True, include=options).items():
        setattr(policy, field, value)
    policy.updated_at = utcnow()
    return policy


def delete_policy(session: Session, policy_id: str, *, caller: Caller) -> None:
    policy = get_policy(session, policy_id, caller=caller)
    if policy.training_job_id is not None:
        raise Conflict(
            f"Policy {policy_id} is being trained by job {policy.training_job_id}; "
            "cancel the job (POST /v1/jobs/{id}/cancel) or wait for it to end, then delete."
        )
    session.delete(policy)


def theta_of(policy: Policy) -> np.ndarray:
    return theta_from_bytes(policy.theta, (policy.n_features, sum(len(h["actions"]) for h in policy.heads)))


def reward_model_weights_of(policy: Policy) -> np.ndarray | None:
    """The reward model's W (theta's shape), None while it has learned nothing."""
    if policy.reward_model_weights is None:
        return None
    return theta_from_bytes(
        policy.reward_model_weights, (policy.n_features, sum(len(h["actions"]) for h in policy.heads))
    )


def learner_of(policy: Policy) -> LearnerSpec:
    """The policy's learner; a row without one (none is, after migration 0018) has the article's."""
    return LearnerSpec.of(ARTICLE) if policy.learner is None else LearnerSpec.model_validate(policy.learner)


def learner_state_of(policy: Policy) -> LearnerStateBody | None:
    if policy.learner_state is None:
        return None
    shape = (policy.n_features, sum(len(h["actions"]) for h in policy.heads))
    return LearnerStateBody.model_validate(state_from_bytes(policy.learner_state, shape).to_dict())


def parse_if_match(header: str | None) -> int:
    if header is None:
        raise PreconditionRequired("Send If-Match: <version> (the version you read) to replace theta.")
    tag = header.strip().removeprefix("W/").strip('"')
    try:
        return int(tag)
    except ValueError:
        raise InvalidInput(f"If-Match must be a policy version (an integer); got {header!r}") from None


def replace_theta(
    session: Session,
    policy_id: str,
    theta: list[list[float]],
    baseline: float | None,
    if_match: str | None,
    *,
    caller: Caller,
    options: OnlineOptions | None = None,
    reward_model_weights: list[list[float]] | None = None,
    learner: LearnerSpec | None = None,
    learner_state: LearnerStateBody | None = None,
) -> Policy:
    """theta (and b: the one given, else 0, since the old b was a mean of the old theta's rewards;
    the reward model's W likewise: the one given, else it starts afresh), and the online options
    when given (an export imported elsewhere)."""
    expected = parse_if_match(if_match)
    policy = get_policy(session, policy_id, caller=caller)
    session.refresh(policy, with_for_update=session.bind.dialect.name == "postgresql")  # type: ignore[union-attr]
    if policy.version != expected:
        raise PreconditionFailed(
            f"Policy {policy_id} is at version {policy.version}, not {expected}; read theta again and retry.",
            headers={"ETag": f'"{policy.version}"'},
        )
    shape = (policy.n_features, sum(len(h["actions"]) for h in policy.heads))
    new = _checked_theta(theta, shape)
    weights = None if reward_model_weights is None else _checked_theta(
        reward_model_weights, shape, "reward_model_weights"
    )  # fmt: skip
    state = None
    if learner_state is not None:
        try:
            state = LearnerState.from_dict(learner_state.model_dump(), shape[0] * shape[1])
        except ValueError as exc:
            raise _field_error("learner_state", str(exc)) from None
    if options is not None:
        _check_floor(options.min_probability, [len(h["actions"]) for h in policy.heads])
        check_one_control_variate(options.baseline.kind, options.reward_model.kind)
        policy.baseline_kind, policy.baseline_rate = options.baseline.kind, options.baseline.rate
        policy.min_probability = options.min_probability
        model = options.reward_model
        policy.reward_model_kind, policy.reward_model_rate, policy.reward_model_step = (
            model.kind,
            model.rate,
            model.step,
        )
        policy.reward_wait_seconds, policy.default_reward = (
            options.reward_wait_seconds,
            options.default_reward,
        )
        for option in EPISODE_OPTIONS:
            setattr(policy, option, getattr(options, option))
    chosen = learner_of(policy) if learner is None else learner
    check_learner(chosen, policy.baseline_kind, policy.reward_model_kind)
    policy.learner = settings_to_json(chosen.settings())
    policy.theta = theta_to_bytes(new)
    policy.baseline_value = 0.0 if baseline is None else baseline
    policy.reward_model_weights = None if weights is None else theta_to_bytes(weights)
    policy.learner_state = None if state is None else state_to_bytes(state, shape)
    policy.version += 1
    policy.updated_at = utcnow()
    return policy


def reward_history(session: Session, policy_id: str, window: int, *, caller: Caller) -> RewardHistoryOut:
    get_policy(session, policy_id, caller=caller)
    log = repo.rewards_in_order(session, policy_id)
    rewards = [r for r, _ in log]
    windows = [
        RewardWindow(index=i // window, count=len(chunk), mean_reward=sum(chunk) / len(chunk))
        for i in range(0, len(rewards), window)
        for chunk in [rewards[i : i + window]]
    ]
    return RewardHistoryOut(
        policy_id=policy_id,
        window=window,
        count=len(rewards),
        decisions=repo.count_decisions(session, policy_id),
        by_source={source: sum(s == source for _, s in log) for source in ("client", "default", "episode")},
        mean_reward=sum(rewards) / len(rewards) if rewards else None,
        windows=windows,
    )


def policy_rollout(
    session: Session,
    policy_id: str,
    *,
    caller: Caller,
    seed: int | None,
    greedy: bool,
    max_steps: int,
    settings: Settings,
) -> dict[str, Any]:
    """One Puck World episode with the policy's current theta."""
    policy = get_policy(session, policy_id, caller=caller)
    sizes = tuple(len(h["actions"]) for h in policy.heads)
    if policy.feature_map != "puck_direction" or policy.state_size != 4 or sizes != PUCK_WORLD_HEAD_SIZES:
        raise InvalidInput(
            f"Policy {policy_id} is not a Puck World policy (it needs 4 features, the puck_direction "
            f"feature map and heads of {list(PUCK_WORLD_HEAD_SIZES)} actions)."
        )
    if max_steps > settings.max_episode_steps:
        raise InvalidInput(f"max_steps: at most {settings.max_episode_steps:,} (got {max_steps:,})")
    seed = seed if seed is not None else random.SystemRandom().randrange(2**63)
    theta = theta_of(policy)
    trajectory = rollout(
        SoftmaxLinearPolicy(head_sizes=sizes, n_features=policy.n_features),
        theta,
        seed=seed,
        params=PuckWorldParams(max_steps=max_steps),
        features="puck_direction",
        bias=policy.bias,
        greedy=greedy,
    )
    return {
        "policy_id": policy.id,
        "policy_version": policy.version,
        "seed": seed,
        "greedy": greedy,
        **trajectory.to_dict(),
    }


def activate_decision(session: Session, decision_id: str, *, caller: Caller) -> datetime:
    """Start the decision's reward window now, unless it has started already (another key's
    decision is not found either)."""
    decision = repo.get_decision(session, decision_id, for_update=True)
    owner = repo.get_policy(session, decision.policy_id) if decision is not None else None
    if decision is None or owner is None or not caller.owns(owner.owner_id):
        raise NotFound(f"There is no decision {decision_id}.")
    if decision.episode_id is not None:
        raise Conflict(
            f"Decision {decision_id} is step {decision.step} of episode {decision.episode_id}: an episode's "
            "decisions have no reward window; their rewards come with the episode's end."
        )
    if decision.activated_at is None:
        decision.activated_at = utcnow()
    return decision.activated_at
