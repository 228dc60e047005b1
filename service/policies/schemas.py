"""Request and response bodies of policies, decisions, rewards and rollouts."""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Any, ClassVar, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from service.learners import LearnerSpec
from service.schemas import Body, Finite, Id, Label, Name

MAX_REWARD = 1e6
MAX_STATE = 1_000_000
MAX_BATCH_STATES = 100_000
"""The schema's bound on a batch's states; the service's own is PGS_MAX_BATCH (at most this)."""
Template = Literal["hello_world", "puck_world"]
FeatureMapName = Literal["identity", "puck_direction"]
Objective = Literal["probability", "log_probability"]
Derivative = Literal["analytic", "finite_difference"]
EpisodeBaseline = Literal["none", "mean", "normalize"]
EpisodeStatus = Literal["open", "ended", "applied", "abandoned"]
MAX_EPISODE_STEPS = 100_000
"""Most decisions one episode takes (its end is one transaction over all of them)."""
MAX_TRAJECTORIES_PER_UPDATE = 4096


class HeadSpec(Body):
    name: Label = Field(examples=["horizontal"])
    actions: list[Label] = Field(
        min_length=2,
        max_length=10_000,
        examples=[["left", "none", "right"]],
        description="Action labels; at least 2, all different.",
    )

    @field_validator("actions")
    @classmethod
    def _distinct(cls, actions: list[str]) -> list[str]:
        if len(set(actions)) != len(actions):
            raise ValueError("action labels must all be different")
        return actions


class InitSpec(Body):
    """How to draw theta when none is given: U[low, high) from `seed` (random when omitted)."""

    distribution: Literal["uniform", "zeros"] = "uniform"
    low: Finite = -0.5
    high: Finite = 0.5
    seed: int | None = Field(None, ge=0, le=2**63 - 1)


class BaselineSpec(Body):
    """The reward baseline: `running_mean` makes every update use R - b, then b <- b + rate (R - b)."""

    kind: Literal["none", "running_mean"] = Field("none", description="none: the article's rule (b = 0).")
    rate: float = Field(0.1, gt=0, le=1, allow_inf_nan=False, description="beta, the running mean's step.")


class RewardModelSpec(Body):
    """A model of every action's reward, fitted to each reward, that the policy's step uses
    (service/rl/reward_model.py). Not with a baseline: the model takes its place."""

    kind: Literal["none", "linear"] = Field(
        "none", description="none: no model (the article's rule); linear: qhat(x, a) = phi . W[:, a]."
    )
    rate: float = Field(
        0.3, gt=0, le=1, allow_inf_nan=False,
        description="NLMS step: each reward moves its action's prediction this fraction of the way.",
    )  # fmt: skip
    step: Literal["natural", "doubly_robust"] = Field(
        "natural",
        description="natural: dz = q - pr . q (the natural gradient of the model's expected reward); "
        "doubly_robust: that expectation's gradient plus (R - qhat(a)) times the objective's.",
    )

    @classmethod
    def of(cls, row: Any) -> RewardModelSpec:
        """The model of a row with a policy's reward-model columns: a policy's, or its challenger's."""
        return cls(kind=row.reward_model_kind, rate=row.reward_model_rate, step=row.reward_model_step)


LearningRate = Annotated[
    float,
    Field(
        gt=0,
        le=1e6,
        allow_inf_nan=False,
        description="alpha, the article rule's step size: theta += alpha mean_t((R_t - b) grad pr_{a_t}).",
    ),
]
"""The article rule's learning rate: a policy's (create, patch) and a challenger's
(service/rollout/schemas.py)."""


MinProbability = Annotated[
    float,
    Field(
        ge=0,
        le=0.5,
        allow_inf_nan=False,
        description="Exploration floor: each head mixes pr' = (1 - K m) pr + m over its K allowed actions; "
        "at most 1 / (the largest head's size).",
    ),
]


WaitSeconds = Annotated[
    float,
    Field(
        gt=0,
        le=365 * 86_400,
        allow_inf_nan=False,
        description="The reward window: seconds after a decision's activation; then the default "
        "reward applies (null: wait forever). PATCH with null is not possible: send a new value.",
    ),
]
DefaultReward = Annotated[
    float,
    Field(
        ge=-MAX_REWARD,
        le=MAX_REWARD,
        allow_inf_nan=False,
        description="Applied by the workers, exactly once, to a decision whose window closed (null: none).",
    ),
]


RewardToGo = Annotated[
    bool,
    Field(
        description="An episode's step t is weighted by its return to go sum_{k>=t} gamma^(k-t) r_k "
        "(true), or by r_t alone (false, the article's rule)."
    ),
]
Gamma = Annotated[
    float, Field(ge=0, le=1, allow_inf_nan=False, description="The discount of the returns to go.")
]
EpisodeBaselineField = Annotated[
    EpisodeBaseline,
    Field(
        description="What an episode update subtracts from its steps' returns: none; mean (their mean "
        "over the update's steps); normalize (standardised: (G - mean) / (std + 1e-8))."
    ),
]
TrajectoriesPerUpdate = Annotated[
    int,
    Field(ge=1, le=MAX_TRAJECTORIES_PER_UPDATE,
          description="Ended episodes averaged into one update (the update waits for this many)."),
]  # fmt: skip


class PolicyCreate(Body):
    """A policy from a template (any field overridable) or fully specified."""

    template: Template | None = Field(None, description="Start from the article's Hello World or Puck World.")
    name: Name | None = None
    features: int | None = Field(None, ge=1, le=MAX_STATE, description="Length of the state a client sends.")
    heads: list[HeadSpec] | None = Field(None, min_length=1, max_length=64)
    feature_map: FeatureMapName | None = Field(
        None, description="identity: phi = state; puck_direction: phi = d / (|d| + 0.1), d = target - puck."
    )
    bias: bool | None = Field(None, description="identity only: append a constant 1 feature.")
    theta: list[list[Finite]] | None = Field(None, description="Initial theta, n_features rows of n_outputs.")
    init: InitSpec | None = None
    learning_rate: LearningRate | None = None
    objective: Objective | None = None
    derivative: Derivative | None = None
    baseline: BaselineSpec | None = Field(None, description="Default: none (the article's rule).")
    min_probability: MinProbability | None = Field(None, description="Default 0: no floor.")
    reward_model: RewardModelSpec | None = Field(None, description="Default: none (the article's rule).")
    reward_wait_seconds: WaitSeconds | None = None
    default_reward: DefaultReward | None = None
    reward_to_go: RewardToGo | None = Field(None, description="Default true.")
    gamma: Gamma | None = Field(None, description="Default 1.")
    episode_baseline: EpisodeBaselineField | None = Field(None, description="Default none.")
    trajectories_per_update: TrajectoriesPerUpdate | None = Field(None, description="Default 1.")
    learner: LearnerSpec | None = Field(
        None,
        description="How rewards move theta. Default: the recommended learner (softmax_regression), "
        "except for the templates and for a policy that sets learning_rate, objective, derivative, "
        'baseline or reward_model (the article\'s rule\'s own settings), which get {"kind": "article"}.',
    )

    model_config: ClassVar[ConfigDict] = {
        "json_schema_extra": {
            "examples": [
                {"template": "hello_world"},
                {"template": "puck_world", "learning_rate": 0.5},
                {
                    "name": "two-button",
                    "features": 2,
                    "heads": [{"name": "button", "actions": ["a", "b"]}],
                    "feature_map": "identity",
                    "init": {"seed": 7},
                    "learning_rate": 0.1,
                },
            ]
        }
    }


class PolicyPatch(Body):
    name: Name | None = None
    learning_rate: LearningRate | None = None
    baseline: BaselineSpec | None = Field(None, description="Changing the kind or rate keeps b's value.")
    min_probability: MinProbability | None = None
    reward_model: RewardModelSpec | None = Field(
        None, description="Changing the rate or step keeps W; changing the kind starts W afresh."
    )
    reward_wait_seconds: WaitSeconds | None = None
    default_reward: DefaultReward | None = None
    reward_to_go: RewardToGo | None = None
    gamma: Gamma | None = None
    episode_baseline: EpisodeBaselineField | None = None
    trajectories_per_update: TrajectoriesPerUpdate | None = Field(
        None, description="Takes effect at the next episode's end (which applies every episode waiting)."
    )
    learner: LearnerSpec | None = Field(
        None, description="Another kind starts the learner's state afresh; the same kind keeps it."
    )

    model_config: ClassVar[ConfigDict] = {
        "json_schema_extra": {"examples": [{"name": "renamed", "learning_rate": 0.05}]}
    }


class HeadOut(BaseModel):
    name: str
    actions: list[str]


class PolicyOut(BaseModel):
    id: str
    name: str
    template: Template | None
    features: int = Field(description="Length of the state to send for a decision.")
    feature_map: FeatureMapName
    bias: bool
    n_features: int = Field(description="Rows of theta (features after the feature map).")
    n_outputs: int = Field(description="Columns of theta (all heads' actions).")
    heads: list[HeadOut]
    learning_rate: float
    objective: Objective
    derivative: Derivative
    baseline: BaselineOut
    min_probability: float
    reward_model: RewardModelSpec = Field(description="W is exported with theta (GET .../theta).")
    reward_wait_seconds: float | None = Field(description="null: a decision waits for its reward forever.")
    default_reward: float | None = Field(description="null: no default reward.")
    reward_to_go: bool
    gamma: float
    episode_baseline: EpisodeBaseline
    trajectories_per_update: int
    learner: LearnerSpec = Field(description="Its state is exported with theta (GET .../theta).")
    abandoned_episodes: int = Field(
        description="Episodes left idle past the timeout: no update came of them."
    )
    version: int = Field(description="How many times theta has changed.")
    created_at: datetime
    updated_at: datetime


class BaselineOut(BaseModel):
    kind: Literal["none", "running_mean"]
    rate: float
    value: float = Field(description="b: part of the policy's state, changed by every reward.")

    @classmethod
    def of(cls, row: Any) -> BaselineOut:
        """The baseline of a row with a policy's baseline columns: a policy's, or its challenger's."""
        return cls(kind=row.baseline_kind, rate=row.baseline_rate, value=row.baseline_value)


class OnlineOptions(Body):
    """How a policy learns online, exported with theta so that an import reproduces it."""

    baseline: BaselineSpec = Field(default_factory=BaselineSpec)
    min_probability: MinProbability = 0.0
    reward_model: RewardModelSpec = Field(default_factory=RewardModelSpec)
    reward_wait_seconds: WaitSeconds | None = None
    default_reward: DefaultReward | None = None
    reward_to_go: RewardToGo = True
    gamma: Gamma = 1.0
    episode_baseline: EpisodeBaselineField = "none"
    trajectories_per_update: TrajectoriesPerUpdate = 1


class LearnerStateBody(Body):
    """A normalised learner's state (service/rl/learner.py): one scale and one accumulator per
    element of theta (row by row), the examples' normaliser N and count t, the baseline b."""

    format: Literal["service.rl.learner/1"] = "service.rl.learner/1"
    scale: list[Annotated[float, Field(ge=0, allow_inf_nan=False)]]
    g2: list[Annotated[float, Field(ge=0, allow_inf_nan=False)]]
    norm_sum: float = Field(ge=0, allow_inf_nan=False)
    count: float = Field(ge=0, allow_inf_nan=False)
    baseline: Finite = 0.0


class ThetaIn(Body):
    theta: list[list[Finite]]
    baseline: Finite | None = Field(
        None, ge=-MAX_REWARD, le=MAX_REWARD, description="b to restore with theta; omitted: b starts at 0."
    )
    reward_model_weights: list[list[Finite]] | None = Field(
        None, description="The reward model's W to restore with theta (its shape); omitted: W starts at 0."
    )
    options: OnlineOptions | None = Field(None, description="Omitted: the policy keeps its options.")
    learner: LearnerSpec | None = Field(None, description="Omitted: the policy keeps its learner.")
    learner_state: LearnerStateBody | None = Field(
        None, description="The learner's state to restore with theta; omitted: it starts afresh."
    )

    model_config: ClassVar[ConfigDict] = {"json_schema_extra": {"examples": [{"theta": [[0.1, 0.2, -0.3]]}]}}


class ThetaOut(BaseModel):
    policy_id: str
    version: int
    shape: tuple[int, int]
    theta: list[list[float]]
    baseline: float = Field(description="b, exported with theta (send it back with an import to keep it).")
    reward_model_weights: list[list[float]] | None = Field(
        description="The reward model's W, exported with theta; null while it has learned nothing."
    )
    options: OnlineOptions
    learner: LearnerSpec
    learner_state: LearnerStateBody | None = Field(
        description="The learner's state, exported with theta; null while it has learned nothing."
    )


State = Annotated[list[Finite], Field(min_length=1, max_length=MAX_STATE)]
Allowed = Annotated[
    dict[Label, list[Label | Annotated[int, Field(ge=0)]]],
    Field(
        max_length=64,
        description="The actions each named head may take (labels or indices); heads not named allow all. "
        "The softmax runs over the allowed ones; the others get probability 0 and are never sampled.",
        examples=[{"horizontal": ["left", "none"]}],
    ),
]
Mode = Literal["sample", "greedy"]
MODE_HELP = "sample: draw each head; greedy: argmax."
RECORD_HELP = "false: a dry run, not stored and not rewardable."
ACTIVATE_HELP = "false: no default reward until POST /v1/decisions/{id}/activate starts its window."


class DecisionCreate(Body):
    state: State = Field(examples=[[1.0]])
    mode: Mode = Field("sample", description=MODE_HELP)
    record: bool = Field(True, description=RECORD_HELP)
    activate: bool = Field(True, description=ACTIVATE_HELP)
    allowed: Allowed | None = None
    episode_id: Id | None = Field(
        None,
        description="The open episode (POST /v1/policies/{id}/episodes) this decision is the next step of. "
        "An episode's decisions have no reward window and no default reward; their rewards come with "
        "the episode's end (or are attached with POST /v1/decisions/{id}/reward, which makes no update).",
    )

    model_config: ClassVar[ConfigDict] = {
        "json_schema_extra": {"examples": [{"state": [1.0]}, {"state": [40, 60, 250, 250], "mode": "greedy"}]}
    }


class DecisionBatchIn(Body):
    """Many states of one policy, decided as the same number of single decisions would be, and
    committed together: all recorded, or (one state at fault) none."""

    states: list[State] = Field(
        min_length=1,
        max_length=MAX_BATCH_STATES,
        description="The states, at most PGS_MAX_BATCH (1,024 by default); the answer keeps their order.",
        examples=[[[1.0], [1.0]]],
    )
    mode: Mode = Field("sample", description=MODE_HELP)
    record: bool = Field(True, description=RECORD_HELP)
    activate: bool = Field(True, description=ACTIVATE_HELP)
    allowed: list[Allowed | None] | None = Field(
        None, description="One entry per state (a single decision's `allowed`, or null: every action)."
    )
    episode_ids: list[Id | None] | None = Field(
        None,
        description="One entry per state: the open episode that state's decision is the next step of "
        "(a single decision's `episode_id`), or null. One batch may step several episodes (the sub-envs "
        "of a vectorised environment); steps of one episode are taken in the order of `states`.",
    )

    @model_validator(mode="after")
    def _one_mask_per_state(self) -> DecisionBatchIn:
        if self.allowed is not None and len(self.allowed) != len(self.states):
            raise ValueError(
                f"allowed has {len(self.allowed)} entries for {len(self.states)} states: give one per state "
                "(null where every action is allowed), or omit it"
            )
        if self.episode_ids is not None and len(self.episode_ids) != len(self.states):
            raise ValueError(
                f"episode_ids has {len(self.episode_ids)} entries for {len(self.states)} states: give one "
                "per state (null for a decision of no episode), or omit it"
            )
        return self

    model_config: ClassVar[ConfigDict] = {
        "json_schema_extra": {"examples": [{"states": [[1.0], [1.0], [1.0]]}]}
    }


class HeadDecision(BaseModel):
    name: str
    index: int
    label: str
    probabilities: list[float]


class DecisionOut(BaseModel):
    id: str | None = Field(description="The decision id to reward; null for a dry run.")
    policy_id: str
    policy_version: int
    recorded: bool
    heads: list[HeadDecision]
    probability: float = Field(description="Joint probability of the chosen actions, prod_i pr_i[a_i].")
    episode_id: str | None = Field(None, description="The episode it is a step of (null: none).")
    step: int | None = Field(None, description="Its step in that episode: 0, 1, ...")


class DecisionBatchOut(BaseModel):
    decisions: list[DecisionOut] = Field(description="One per state, in the order of `states`.")


class RewardIn(Body):
    reward: Finite = Field(ge=-MAX_REWARD, le=MAX_REWARD, description="A finite reward within +-1e6.")

    model_config: ClassVar[ConfigDict] = {"json_schema_extra": {"examples": [{"reward": 1.0}]}}


class RewardOut(BaseModel):
    decision_id: str
    policy_id: str
    reward: float
    policy_version: int


class BatchRewardItem(Body):
    decision_id: Id
    reward: Finite = Field(ge=-MAX_REWARD, le=MAX_REWARD)


class BatchRewardIn(Body):
    rewards: list[BatchRewardItem] = Field(min_length=1, max_length=10_000)

    @field_validator("rewards")
    @classmethod
    def _distinct(cls, rewards: list[BatchRewardItem]) -> list[BatchRewardItem]:
        if len({r.decision_id for r in rewards}) != len(rewards):
            raise ValueError("each decision may appear only once in a batch")
        return rewards

    model_config: ClassVar[ConfigDict] = {
        "json_schema_extra": {
            "examples": [
                {
                    "rewards": [
                        {"decision_id": "3f1c0e62-2b1f-4a38-9a43-4c7c3f0c1a10", "reward": 1.0},
                        {"decision_id": "9b7d7a05-7e0e-4f0b-8a54-0e1c1b7c2d22", "reward": -1.0},
                    ]
                }
            ]
        }
    }


class BatchRewardOut(BaseModel):
    policy_id: str
    policy_version: int
    count: int
    mean_reward: float


class RewardWindow(BaseModel):
    index: int
    count: int
    mean_reward: float


class RewardHistoryOut(BaseModel):
    policy_id: str
    window: int
    count: int = Field(description="Rewarded decisions in all.")
    decisions: int = Field(description="Recorded decisions in all, rewarded or not (pruned ones included).")
    by_source: dict[Literal["client", "default", "episode"], int] = Field(
        description="Rewards sent by clients, default rewards applied when a reward window closed, and "
        "the steps' rewards of episode updates."
    )
    mean_reward: float | None
    windows: list[RewardWindow] = Field(
        description="Mean reward per `window` rewarded decisions, oldest first."
    )


class RolloutOut(BaseModel):
    policy_id: str
    policy_version: int
    seed: int
    greedy: bool
    states: list[list[float]] = Field(description="(steps + 1) states [x_puck, y_puck, x_target, y_target].")
    actions: list[list[int]] = Field(description="One [horizontal, vertical] action index pair per step.")
    rewards: list[float]
    reached: bool
    steps: int
    return_: float = Field(serialization_alias="return")


class ActivationOut(BaseModel):
    decision_id: str
    activated_at: datetime = Field(description="When its reward window started (the first activation).")


class EpisodeCreate(Body):
    metadata: dict[str, Any] | None = Field(
        None,
        description="Any JSON object, kept with the episode and shown by GET (a seed, an environment name).",
        examples=[{"env": "CartPole-v1", "seed": 7}],
    )


class EpisodeEnd(Body):
    """The episode's rewards, one per decision in order, and overrides of the policy's options."""

    rewards: list[Annotated[Finite, Field(ge=-MAX_REWARD, le=MAX_REWARD)]] | None = Field(
        None,
        max_length=MAX_EPISODE_STEPS,
        description="r_0 ... r_{T-1}, one per decision of the episode; omitted when every decision's "
        "reward was attached (POST /v1/decisions/{id}/reward).",
    )
    reward_to_go: RewardToGo | None = Field(None, description="Omitted: the policy's.")
    gamma: Gamma | None = Field(None, description="Omitted: the policy's.")
    episode_baseline: EpisodeBaselineField | None = Field(
        None,
        description="Omitted: the policy's. With several episodes per update, the one of the end "
        "that completes the update applies to all of them.",
    )

    model_config: ClassVar[ConfigDict] = {
        "json_schema_extra": {"examples": [{"rewards": [0.0, 0.0, 1.0]}, {"rewards": [1, -1], "gamma": 0.9}]}
    }


class EpisodeOut(BaseModel):
    id: str
    policy_id: str
    status: EpisodeStatus = Field(
        description="open: taking decisions; ended: its rewards are in and it waits for the policy's "
        "trajectories_per_update episodes; applied: its update was made; abandoned: idle past the timeout."
    )
    steps: int = Field(description="Decisions it has (T).")
    return_: float | None = Field(serialization_alias="return", description="sum_t r_t; null until it ends.")
    update_version: int | None = Field(description="The policy version its update made; null until then.")
    reward_to_go: bool | None = Field(description="The options its end used (null until it ends).")
    gamma: float | None
    episode_baseline: EpisodeBaseline | None
    metadata: dict[str, Any] | None
    created_at: datetime
    last_activity_at: datetime
    ended_at: datetime | None = Field(description="When it ended or was abandoned.")
