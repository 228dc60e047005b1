"""REINFORCE as the article does it, the trainer that runs it, and its checkpoints.

The article's rule (the defaults): one trajectory per update,
``G = (1/T) sum_t R_t grad pr_{a_t}`` and ``theta <- theta + alpha G``, with ``alpha = 0.5`` for
Puck World and ``0.1`` for Hello World, starting Puck World from the article's bad theta. With
``trajectories_per_update = N`` the update is the mean of the ``N`` per-trajectory ``G``.
``reward_to_go`` weights step ``t`` by ``sum_{k >= t} gamma^(k - t) R_k`` instead of ``R_t``;
``baseline`` subtracts the mean of those weights over all steps of the update.

What "the article's rule" means here. The default follows the article's stated mathematics: the
gradient of step ``t`` is taken at the state where ``a_t`` was chosen, and the transition that
reaches the target is kept with its reward. ``article_quirks=True`` reproduces the published pg.js
(and the literal port kept beside the repository, ``shared/reference/article_port.py``) instead:
the gradient of step ``t`` is taken at the state *after* the action, and the reaching transition is
dropped (so are its reward and its step in the reported return and steps). With
``derivative="finite_difference"`` as well, training is the article's code step for step (a test
checks it against the port's own random stream).

Reproducibility: all randomness (initial theta for Hello World, spawns, samples) comes from one
``numpy.random.Generator`` seeded by the trainer; ``state_dict`` captures it with theta, the epoch
and the running-mean window, so a run resumed from a checkpoint is bit-identical to one that never
stopped.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field, fields
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from service.rl.baseline import UpdateBaseline, update_baseline
from service.rl.features import FeatureMapName, make_feature_map, n_features_for
from service.rl.hello_world import HELLO_WORLD_HEAD_SIZES, HELLO_WORLD_STATE, HelloWorld, HelloWorldParams
from service.rl.policy import (
    DERIVATIVES,
    OBJECTIVES,
    Derivative,
    Objective,
    PlainTheta,
    SoftmaxLinearPolicy,
    plain_finite,
)
from service.rl.puck_world import PUCK_WORLD_BAD_THETA, PUCK_WORLD_HEAD_SIZES, STATE_DIM, PuckWorldParams
from service.rl.rollouts import Trajectory, TrajectoryBatch, run_episode, run_episodes

FloatArray = NDArray[np.float64]
EnvironmentName = Literal["puck_world", "hello_world"]
ENVIRONMENTS: tuple[EnvironmentName, ...] = ("puck_world", "hello_world")
DEFAULT_LEARNING_RATES: dict[str, float] = {"puck_world": 0.5, "hello_world": 0.1}
"""The article's alpha for each environment."""
STATE_DICT_FORMAT = "service.rl.Trainer/1"


class DivergenceError(Exception):
    """An update would have made theta non-finite; theta was left at its last finite value."""

    def __init__(self, epoch: int | None, learning_rate: float):
        self.epoch = epoch
        self.learning_rate = learning_rate
        where = f"epoch {epoch}" if epoch is not None else "update"
        super().__init__(
            f"training diverged at {where}: the update with learning rate {learning_rate!r} would make "
            "theta non-finite (inf or NaN); theta keeps its last finite value. Lower the learning rate."
        )


def checked_step(
    theta: FloatArray, step: FloatArray, learning_rate: float, epoch: int | None = None
) -> FloatArray:
    """``theta + learning_rate * step`` as a new array, or DivergenceError if any entry is not finite."""
    with np.errstate(over="ignore", invalid="ignore"):
        new_theta: FloatArray = theta + learning_rate * step
    if not np.all(np.isfinite(new_theta)):
        raise DivergenceError(epoch, learning_rate)
    return new_theta


def apply_update(
    theta: FloatArray,
    grads: FloatArray,
    rewards: FloatArray,
    learning_rate: float,
    *,
    epoch: int | None = None,
) -> FloatArray:
    """The article's update ``theta + alpha * mean_t(R_t * grad_t)``, grads (T, F, O), rewards (T,)."""
    grads = np.asarray(grads, dtype=np.float64)
    rewards = np.asarray(rewards, dtype=np.float64).reshape(-1)
    if grads.ndim != 3 or grads.shape[0] != rewards.shape[0] or grads.shape[1:] != np.shape(theta):
        raise ValueError(
            f"grads {grads.shape} must be (T, *theta.shape) with T = len(rewards) = {len(rewards)}"
        )
    if rewards.shape[0] == 0:
        return np.array(theta, dtype=np.float64)
    with np.errstate(over="ignore", invalid="ignore"):
        step = np.einsum("t,tfo->fo", rewards, grads) / rewards.shape[0]
    return checked_step(np.asarray(theta, dtype=np.float64), step, learning_rate, epoch)


def plain_apply_update(
    theta: PlainTheta, gradient_sum: PlainTheta, steps: int, learning_rate: float, *, epoch: int | None = None
) -> PlainTheta:
    """``apply_update`` on plain floats, from ``sum_t R_t grad_t`` over ``steps`` steps
    (``plain_weighted_gradient_sum`` with the rewards as weights); DivergenceError if not finite."""
    if steps == 0:
        return [list(row) for row in theta]
    new = [
        [t + learning_rate * (g / steps) for t, g in zip(t_row, g_row, strict=True)]
        for t_row, g_row in zip(theta, gradient_sum, strict=True)
    ]
    if not all(plain_finite(row) for row in new):
        raise DivergenceError(epoch, learning_rate)
    return new


@dataclass(frozen=True)
class TrainingConfig:
    """Every hyperparameter of a training run; the defaults reproduce the article's Puck World."""

    environment: EnvironmentName = "puck_world"
    """Which built-in environment to train on."""
    epochs: int = 200
    """Number of updates (epochs) in the run."""
    learning_rate: float | None = None
    """alpha; ``None`` takes the article's value for the environment (0.5 Puck World, 0.1 Hello World)."""
    objective: Objective = "probability"
    """``probability`` (the article's ``grad pr_a``) or ``log_probability`` (``grad log pr_a``)."""
    derivative: Derivative = "analytic"
    """``analytic``, or the article's central ``finite_difference`` with h = 0.001."""
    trajectories_per_update: int = 1
    """Trajectories sampled (vectorised) per update; the update averages their ``G``."""
    reward_to_go: bool = False
    """Weight step t by the discounted return from t on instead of by R_t."""
    gamma: float = 1.0
    """Discount for ``reward_to_go``."""
    baseline: bool = False
    """Subtract the mean weight over the update's steps (a mean baseline)."""
    article_quirks: bool = False
    """Reproduce pg.js exactly: gradient at the state after the action, reaching transition dropped."""
    features: FeatureMapName | None = None
    """Feature map; ``None`` is the environment's (``puck_direction`` / ``identity``)."""
    bias: bool = False
    """Append a constant 1 feature."""
    mean_window: int = 10
    """Epochs in the running mean of the return (the article plots 10-epoch averages)."""
    puck_world: PuckWorldParams = field(default_factory=PuckWorldParams)
    """Puck World's constants (world size, target, spawn distance, step size, max steps, reach distance)."""
    hello_world: HelloWorldParams = field(default_factory=HelloWorldParams)
    """Hello World's constants (the rewarded action and the two rewards)."""

    def __post_init__(self) -> None:
        if self.environment not in ENVIRONMENTS:
            raise ValueError(f"environment must be one of {ENVIRONMENTS}, got {self.environment!r}")
        if self.epochs < 0:
            raise ValueError(f"epochs must be >= 0, got {self.epochs}")
        lr = self.learning_rate
        if lr is not None and not (math.isfinite(lr) and lr > 0):
            raise ValueError(f"learning_rate must be positive and finite, got {lr}")
        if self.objective not in OBJECTIVES or self.derivative not in DERIVATIVES:
            raise ValueError(f"objective must be in {OBJECTIVES} and derivative in {DERIVATIVES}")
        if self.trajectories_per_update < 1:
            raise ValueError(f"trajectories_per_update must be >= 1, got {self.trajectories_per_update}")
        if not 0.0 <= self.gamma <= 1.0:
            raise ValueError(f"gamma must be in [0, 1], got {self.gamma}")
        if self.mean_window < 1:
            raise ValueError(f"mean_window must be >= 1, got {self.mean_window}")
        if self.environment == "hello_world" and self.feature_map_name != "identity":
            raise ValueError("Hello World's state is the constant [1]; use the identity feature map")
        HelloWorld(self.hello_world)  # validates the target

    @property
    def alpha(self) -> float:
        """The learning rate in effect."""
        return (
            self.learning_rate if self.learning_rate is not None else DEFAULT_LEARNING_RATES[self.environment]
        )

    @property
    def feature_map_name(self) -> FeatureMapName:
        if self.features is not None:
            return self.features
        return "puck_direction" if self.environment == "puck_world" else "identity"

    @property
    def head_sizes(self) -> tuple[int, ...]:
        return PUCK_WORLD_HEAD_SIZES if self.environment == "puck_world" else HELLO_WORLD_HEAD_SIZES

    @property
    def state_dim(self) -> int:
        return STATE_DIM if self.environment == "puck_world" else len(HELLO_WORLD_STATE)

    def make_policy(self) -> SoftmaxLinearPolicy:
        n_features = n_features_for(self.feature_map_name, self.state_dim, bias=self.bias)
        return SoftmaxLinearPolicy(head_sizes=self.head_sizes, n_features=n_features)

    def to_dict(self) -> dict[str, Any]:
        """The flat JSON form, as jobs store it (``jobs.config``, checkpoints) and serve it (``JobOut``).

        It is flat, as it was before the worlds' constants were nested: ``PuckWorldParams``' fields
        under their own names (``max_steps``, ``target``, ...) and ``HelloWorldParams``' prefixed with
        ``hello_world_``. Keeping that form means the jobs API answers exactly as before and a job
        or checkpoint stored by older code loads unchanged. The Hello World rewards, which no job can
        set, are written only when they are not the article's, so every job's stored form is the old one.
        """
        d = {f.name: getattr(self, f.name) for f in fields(self) if f.name not in NESTED}
        d.update(asdict(self.puck_world))
        d["target"] = list(self.puck_world.target) if self.puck_world.target is not None else None
        article = HelloWorldParams()
        for f in fields(HelloWorldParams):
            value = getattr(self.hello_world, f.name)
            if f.name == "target" or value != getattr(article, f.name):
                d[HELLO_WORLD_PREFIX + f.name] = value
        return d

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainingConfig:
        """Invert ``to_dict`` (the flat form); unknown keys are refused."""
        own = {f.name for f in fields(cls)} - set(NESTED)
        puck = {f.name for f in fields(PuckWorldParams)}
        hello = {HELLO_WORLD_PREFIX + f.name for f in fields(HelloWorldParams)}
        unknown = sorted(set(data) - own - puck - hello)
        if unknown:
            raise ValueError(f"unknown training options: {', '.join(unknown)}")
        puck_options = {k: v for k, v in data.items() if k in puck}
        if puck_options.get("target") is not None:
            puck_options["target"] = (float(puck_options["target"][0]), float(puck_options["target"][1]))
        hello_options = {k.removeprefix(HELLO_WORLD_PREFIX): v for k, v in data.items() if k in hello}
        return cls(
            **{k: v for k, v in data.items() if k in own},
            puck_world=PuckWorldParams(**puck_options),
            hello_world=HelloWorldParams(**hello_options),
        )


NESTED = ("puck_world", "hello_world")
"""The fields of ``TrainingConfig`` that hold a world's constants; ``to_dict`` flattens them."""
HELLO_WORLD_PREFIX = "hello_world_"


@dataclass(frozen=True)
class EpochRecord:
    """What one epoch (one update) did.

    With ``trajectories_per_update > 1``: ``return_`` is the mean return per trajectory, ``steps``
    the total environment steps of the epoch, ``reached`` whether every trajectory reached the target
    and ``reached_fraction`` the fraction that did. For Hello World "reached" means "chose the target".
    """

    epoch: int
    return_: float
    steps: int
    reached: bool
    mean_return_10: float
    """Mean of ``return_`` over the last ``mean_window`` (10) epochs, this one included."""
    reached_fraction: float
    trajectories: int = 1

    def to_dict(self) -> dict[str, Any]:
        """JSON form: ``return_`` is called ``return``."""
        d = asdict(self)
        d["return"] = d.pop("return_")
        return d


@dataclass(frozen=True)
class LearningTerms:
    """What an update needs from a batch of trajectories, flattened over the kept steps."""

    states: FloatArray
    """``(M, state_dim)``: where each kept step's gradient is evaluated."""
    actions: NDArray[np.int64]
    weights: FloatArray
    """``(M,)``: ``w`` in ``G = sum w grad``; already divided by each trajectory's T and by N."""
    returns: FloatArray
    """``(N,)``: the reported return of each trajectory."""
    steps: NDArray[np.int64]
    """``(N,)``: the reported steps of each trajectory."""
    reached: NDArray[np.bool_]
    """``(N,)``: whether each trajectory reached the target (Hello World: chose it)."""


def learning_terms(batch: TrajectoryBatch, config: TrainingConfig) -> LearningTerms:
    """Turn trajectories into per-step gradient states and weights, following the config's options.

    Steps are flattened time-major (all episodes' step 0, then step 1, ...); one episode is in order.
    """
    quirks = config.article_quirks
    lengths = batch.lengths - (batch.reached.astype(np.int64) if quirks else 0)
    t_max = batch.rewards.shape[0]
    valid = np.arange(t_max)[:, None] < lengths[None, :]  # (T_max, N)
    rewards = np.where(valid, batch.rewards, 0.0)
    weights = step_weights(
        rewards, lengths, reward_to_go=config.reward_to_go, gamma=config.gamma,
        baseline="mean" if config.baseline else "none",
    )  # fmt: skip
    first = 1 if quirks else 0
    return LearningTerms(
        states=batch.states[first : first + t_max][valid],
        actions=batch.actions[valid],
        weights=weights[valid],
        returns=rewards.sum(axis=0),
        steps=lengths,
        reached=batch.reached,
    )


def step_weights(
    rewards: FloatArray,
    lengths: NDArray[np.int64],
    *,
    reward_to_go: bool | NDArray[np.bool_],
    gamma: float | FloatArray,
    baseline: UpdateBaseline,
) -> FloatArray:
    """``w`` in ``G = sum w grad`` for N trajectories of one update, time-major ``(T_max, N)``.

    Trajectory n's first ``lengths[n]`` rows are its rewards (the rest is padding). Each step's
    return is ``R_t`` or, with ``reward_to_go``, ``sum_{k >= t} gamma^(k - t) R_k`` (either may be
    given per trajectory, ``(N,)``); the update's baseline runs over all its steps; each weight is
    divided by its trajectory's T and by N, so ``G = (1/N) sum_n (1/T_n) sum_t w_{n,t} grad_{n,t}``.
    The trainer (``learning_terms``) and the service's episodes (service/policies/episodes.py) both
    weigh their steps here."""
    t_max, n = rewards.shape
    valid = np.arange(t_max)[:, None] < lengths[None, :]
    rewards = np.where(valid, rewards, 0.0)
    to_go = np.broadcast_to(np.asarray(reward_to_go, dtype=np.bool_), (n,))
    returns = rewards
    if to_go.any():
        returns = np.where(to_go[None, :], _discounted_to_go(rewards, np.asarray(gamma, np.float64)), rewards)
    weights = update_baseline(returns, valid, baseline)
    out: FloatArray = weights / (np.maximum(lengths, 1) * n)
    return out


def _discounted_to_go(rewards: FloatArray, gamma: float | FloatArray) -> FloatArray:
    """``sum_{k >= t} gamma^(k - t) R_k`` down the time axis (axis 0)."""
    out = np.zeros_like(rewards)
    running = np.zeros(rewards.shape[1:])
    for t in range(rewards.shape[0] - 1, -1, -1):
        running = rewards[t] + gamma * running
        out[t] = running
    return out


def rollout(
    policy: SoftmaxLinearPolicy,
    theta: FloatArray,
    *,
    seed: int,
    params: PuckWorldParams | None = None,
    features: FeatureMapName = "puck_direction",
    bias: bool = False,
    greedy: bool = False,
) -> Trajectory:
    """One Puck World episode from a seed (for replays): states ``(T+1, 4)``, actions, rewards, reached."""
    return run_episode(
        policy, np.asarray(theta, dtype=np.float64), np.random.default_rng(seed),
        params=params, features=features, bias=bias, greedy=greedy,
    )  # fmt: skip


class Trainer:
    """Runs REINFORCE epoch by epoch; yields an :class:`EpochRecord` after each update.

    The records come out of ``run`` after theta has been updated, so a caller may stop, report or
    checkpoint (``state_dict``) between any two epochs and later continue (``from_state_dict``).
    """

    def __init__(
        self,
        config: TrainingConfig,
        *,
        seed: int,
        theta: FloatArray | None = None,
        rng: np.random.Generator | None = None,
    ):
        self.config = config
        self.seed = seed
        self.rng = rng if rng is not None else np.random.default_rng(seed)
        self.policy = config.make_policy()
        self.feature_map = make_feature_map(config.feature_map_name, bias=config.bias)
        self.theta = self._initial_theta() if theta is None else self._checked_theta(theta)
        self.epoch = 0
        self.total_steps = 0
        self.recent_returns: deque[float] = deque(maxlen=config.mean_window)
        self._hello_world = HelloWorld(config.hello_world)

    def _initial_theta(self) -> FloatArray:
        """The article's start: its bad theta for Puck World, ``U[-0.5, 0.5)`` for anything else."""
        bad = np.array(PUCK_WORLD_BAD_THETA)
        if self.config.environment == "puck_world" and bad.shape == self.policy.theta_shape:
            return bad
        return self.rng.random(self.policy.theta_shape) - 0.5

    def _checked_theta(self, theta: FloatArray | list[list[float]]) -> FloatArray:
        arr = np.array(theta, dtype=np.float64)
        if arr.shape != self.policy.theta_shape:
            raise ValueError(f"theta must have shape {self.policy.theta_shape}, got {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise ValueError("theta must be finite")
        return arr

    def run(self, epochs: int | None = None) -> Iterator[EpochRecord]:
        """Train until ``config.epochs`` epochs are done (or ``epochs`` more, if given), one record each."""
        stop = self.config.epochs if epochs is None else min(self.config.epochs, self.epoch + epochs)
        while self.epoch < stop:
            yield self.step()

    def step(self) -> EpochRecord:
        """One epoch: sample, update theta (or raise DivergenceError, leaving theta as it was), record."""
        if self.config.environment == "hello_world":
            terms = self._hello_world_terms()
        else:
            terms = learning_terms(self._puck_world_batch(), self.config)
        epoch = self.epoch + 1
        if terms.weights.size:
            phi = self.feature_map(terms.states)
            c = self.config
            g = self.policy.weighted_gradient_sum(
                self.theta, phi, terms.actions, terms.weights, objective=c.objective, derivative=c.derivative
            )
            self.theta = checked_step(self.theta, g, c.alpha, epoch)
        self.epoch = epoch
        return self._record(terms)

    def _puck_world_batch(self) -> TrajectoryBatch:
        c = self.config
        if c.trajectories_per_update == 1:
            return run_episode(
                self.policy,
                self.theta,
                self.rng,
                params=c.puck_world,
                features=c.feature_map_name,
                bias=c.bias,
            ).as_batch()
        return run_episodes(
            self.policy, self.theta, self.rng, c.trajectories_per_update,
            params=c.puck_world, feature_map=self.feature_map,
        )  # fmt: skip

    def _hello_world_terms(self) -> LearningTerms:
        n = self.config.trajectories_per_update
        states = np.tile(np.array(HELLO_WORLD_STATE), (n, 1))
        actions = self.policy.sample(self.theta, self.feature_map(states), self.rng)
        rewards = self._hello_world.rewards(actions)
        # n one-step trajectories: (1, n) rewards, each of length 1
        weights = step_weights(
            rewards[None, :], np.ones(n, dtype=np.int64), reward_to_go=False, gamma=1.0,
            baseline="mean" if self.config.baseline else "none",
        )[0]  # fmt: skip
        return LearningTerms(
            states=states,
            actions=actions,
            weights=weights,
            returns=rewards,
            steps=np.ones(n, dtype=np.int64),
            reached=actions[:, 0] == self._hello_world.target,
        )

    def _record(self, terms: LearningTerms) -> EpochRecord:
        reached = terms.reached
        mean_return = float(np.mean(terms.returns))
        self.recent_returns.append(mean_return)
        steps = int(np.sum(terms.steps))
        self.total_steps += steps
        return EpochRecord(
            epoch=self.epoch,
            return_=mean_return,
            steps=steps,
            reached=bool(np.all(reached)),
            mean_return_10=float(np.mean(self.recent_returns)),
            reached_fraction=float(np.mean(reached)),
            trajectories=int(terms.returns.shape[0]),
        )

    # -- checkpoints -----------------------------------------------------------------------------

    def state_dict(self) -> dict[str, Any]:
        """The whole training state as JSON-serialisable data (floats round-trip exactly via repr)."""
        return {
            "format": STATE_DICT_FORMAT,
            "config": self.config.to_dict(),
            "seed": self.seed,
            "epoch": self.epoch,
            "total_steps": self.total_steps,
            "theta": self.theta.tolist(),
            "rng": _jsonable(self.rng.bit_generator.state),
            "recent_returns": list(self.recent_returns),
            "optimizer": None,  # plain gradient ascent keeps no state
        }

    @classmethod
    def from_state_dict(cls, config: TrainingConfig, state: dict[str, Any]) -> Trainer:
        """Rebuild a trainer from ``state_dict()``; training on gives what the original would have."""
        if state.get("format") != STATE_DICT_FORMAT:
            raise ValueError(
                f"not a trainer checkpoint (format {state.get('format')!r}, want {STATE_DICT_FORMAT!r})"
            )
        if "config" in state and TrainingConfig.from_dict(state["config"]) != config:
            raise ValueError("the checkpoint was taken with a different training config")
        trainer = cls(config, seed=int(state["seed"]), theta=np.array(state["theta"], dtype=np.float64))
        rng_state = state["rng"]
        if rng_state.get("bit_generator") != type(trainer.rng.bit_generator).__name__:
            raise ValueError(f"checkpoint generator {rng_state.get('bit_generator')!r} is not supported")
        trainer.rng.bit_generator.state = rng_state
        trainer.epoch = int(state["epoch"])
        trainer.total_steps = int(state["total_steps"])
        trainer.recent_returns.extend(float(r) for r in state["recent_returns"])
        return trainer


def _jsonable(value: Any) -> Any:
    """Plain dicts, lists, ints and floats from a bit-generator state (which may hold numpy scalars)."""
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return value
