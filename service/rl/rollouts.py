"""Running a softmax-linear policy in Puck World: one episode, a batch of episodes, an evaluation.

``run_episode`` is the single-trajectory path. It steps :class:`PuckWorld` and the policy on plain
floats (the plain path of ``service.rl.policy`` and ``service.rl.features``: numpy calls on
2-element arrays cost more than the arithmetic) and draws its uniforms exactly as
``SoftmaxLinearPolicy.sample`` does: one ``rng.random()`` per head per step, heads in order.
``run_episodes`` steps ``N`` episodes with :class:`VectorPuckWorld` and ``SoftmaxLinearPolicy.sample``.
The moves, distances and rewards are computed with the same operations in both, so they are
bit-identical; the probabilities may differ in the last bit (``math.exp`` and a left-to-right sum
against numpy's ``exp`` and matmul), which can change a sample only if a uniform falls within about
1e-16 of a CDF boundary.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from service.rl.features import FeatureMap, FeatureMapName, make_feature_map, make_plain_feature_map
from service.rl.policy import (
    SoftmaxLinearPolicy,
    plain_argmax,
    plain_inverse_cdf,
    plain_logits,
    plain_probabilities,
)
from service.rl.puck_world import PuckWorld, PuckWorldParams, VectorPuckWorld

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]


@dataclass(frozen=True)
class Trajectory:
    """One Puck World episode: ``actions[t]`` was chosen at ``states[t]`` and led to ``states[t + 1]``."""

    states: FloatArray
    """``(T + 1, 4)``: ``[x_puck, y_puck, x_target, y_target]``."""
    actions: IntArray
    """``(T, n_heads)``."""
    rewards: FloatArray
    """``(T,)``: decrease in distance at each step."""
    reached: bool
    """True when the episode ended on the target (terminated), False when truncated."""

    @property
    def steps(self) -> int:
        return int(self.rewards.shape[0])

    @property
    def return_(self) -> float:
        return float(np.sum(self.rewards))

    def as_batch(self) -> TrajectoryBatch:
        return TrajectoryBatch(
            states=self.states[:, None, :],
            actions=self.actions.reshape(self.steps, 1, -1),
            rewards=self.rewards[:, None],
            lengths=np.array([self.steps], dtype=np.int64),
            reached=np.array([self.reached]),
        )

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable form (floats round-trip exactly)."""
        return {
            "states": self.states.tolist(),
            "actions": self.actions.tolist(),
            "rewards": self.rewards.tolist(),
            "reached": self.reached,
            "steps": self.steps,
            "return": self.return_,
        }


@dataclass(frozen=True)
class TrajectoryBatch:
    """``N`` episodes padded to the longest, time first; entries at ``t >= lengths[i]`` are padding."""

    states: FloatArray
    """``(T_max + 1, N, 4)``; a finished episode's state stays at its last value."""
    actions: IntArray
    """``(T_max, N, n_heads)``."""
    rewards: FloatArray
    """``(T_max, N)``, 0 in the padding."""
    lengths: IntArray
    """``(N,)``: steps taken by each episode."""
    reached: BoolArray
    """``(N,)``: whether each episode reached the target."""

    @property
    def num_episodes(self) -> int:
        return int(self.lengths.shape[0])

    def episode(self, i: int) -> Trajectory:
        n = int(self.lengths[i])
        return Trajectory(
            states=self.states[: n + 1, i].copy(),
            actions=self.actions[:n, i].copy(),
            rewards=self.rewards[:n, i].copy(),
            reached=bool(self.reached[i]),
        )


def run_episode(
    policy: SoftmaxLinearPolicy,
    theta: FloatArray,
    rng: np.random.Generator,
    *,
    params: PuckWorldParams | None = None,
    features: FeatureMapName = "puck_direction",
    bias: bool = False,
    greedy: bool = False,
) -> Trajectory:
    """One Puck World episode; the spawn and then every sample draw from ``rng``, in the article's order."""
    env = PuckWorld(params, rng=rng)
    obs, _ = env.reset()
    tx, ty = float(obs[2]), float(obs[3])
    phi_of = make_plain_feature_map(features, bias=bias)
    rows = np.asarray(theta, dtype=np.float64).tolist()
    sizes = policy.head_sizes
    px, py = float(obs[0]), float(obs[1])
    xs, ys, acts, rewards = [px], [py], [], []
    random = rng.random
    logits, probabilities, inverse_cdf = plain_logits, plain_probabilities, plain_inverse_cdf  # hot loop
    terminated = truncated = False
    while not (terminated or truncated):
        prs = probabilities(logits(rows, phi_of((px, py, tx, ty))), sizes)
        # one draw per head, heads in order, as SoftmaxLinearPolicy.sample; greedy draws nothing
        action = [plain_argmax(pr) for pr in prs] if greedy else [inverse_cdf(pr, random()) for pr in prs]
        reward, terminated, truncated = env.move(action[0], action[1])
        px, py = env.puck
        xs.append(px)
        ys.append(py)
        acts.append(action)
        rewards.append(reward)
    states = np.column_stack([xs, ys, np.full(len(xs), tx), np.full(len(xs), ty)])
    return Trajectory(
        states=states,
        actions=np.array(acts, dtype=np.int64).reshape(-1, policy.n_heads),
        rewards=np.array(rewards, dtype=np.float64),
        reached=terminated,
    )


def run_episodes(
    policy: SoftmaxLinearPolicy,
    theta: FloatArray,
    rng: np.random.Generator,
    num_episodes: int,
    *,
    params: PuckWorldParams | None = None,
    feature_map: FeatureMap | None = None,
    greedy: bool = False,
) -> TrajectoryBatch:
    """``num_episodes`` Puck World episodes stepped together; finished ones are masked out."""
    env = VectorPuckWorld(num_episodes, params, rng=rng)
    env.reset()
    phi_of = feature_map if feature_map is not None else make_feature_map("puck_direction")
    t_max = env.params.max_steps
    puck = np.empty((t_max + 1, num_episodes, 2))
    puck[0] = env.puck
    actions = np.zeros((t_max, num_episodes, policy.n_heads), dtype=np.int64)
    rewards = np.zeros((t_max, num_episodes))
    lengths = np.zeros(num_episodes, dtype=np.int64)
    reached = np.zeros(num_episodes, dtype=bool)
    idx = np.arange(num_episodes)
    target = np.broadcast_to(env.target, (num_episodes, 2))
    t = 0
    while idx.size:
        states = np.concatenate([env.puck[idx], target[: idx.size]], axis=1)
        a = policy.sample(theta, phi_of(states), rng, greedy=greedy)
        r, terminated, truncated = env.move(idx, a)
        actions[t, idx] = a
        rewards[t, idx] = r
        t += 1
        puck[t] = env.puck
        done = terminated | truncated
        reached[idx[terminated]] = True
        lengths[idx[done]] = t
        idx = idx[~done]
    puck = puck[: t + 1]
    states = np.concatenate([puck, np.broadcast_to(env.target, puck.shape)], axis=2)
    return TrajectoryBatch(states, actions[:t], rewards[:t], lengths, reached)


@dataclass(frozen=True)
class Evaluation:
    """How well a policy solves Puck World over a batch of evaluation episodes."""

    episodes: int
    reached_fraction: float
    mean_steps: float
    mean_shortest_steps: float
    """Mean over starts of ``max(|dx|, |dy|) / step_size``, the fewest steps possible."""

    @property
    def length_ratio(self) -> float:
        return self.mean_steps / self.mean_shortest_steps

    def solved(self, *, min_reached: float = 0.95, max_length_ratio: float = 1.15) -> bool:
        """At least ``min_reached`` reach the target; mean length within ``max_length_ratio`` of shortest."""
        return self.reached_fraction >= min_reached and self.length_ratio <= max_length_ratio


def evaluate(
    policy: SoftmaxLinearPolicy,
    theta: FloatArray,
    rng: np.random.Generator,
    *,
    episodes: int = 1000,
    params: PuckWorldParams | None = None,
    feature_map: FeatureMap | None = None,
    greedy: bool = False,
) -> Evaluation:
    """Run ``episodes`` episodes (sampled unless ``greedy``) and compare them with the shortest paths."""
    params = params if params is not None else PuckWorldParams()
    batch = run_episodes(policy, theta, rng, episodes, params=params, feature_map=feature_map, greedy=greedy)
    shortest = params.shortest_steps(batch.states[0, :, :2])
    return Evaluation(
        episodes=episodes,
        reached_fraction=float(np.mean(batch.reached)),
        mean_steps=float(np.mean(batch.lengths)),
        mean_shortest_steps=float(np.mean(shortest)),
    )
