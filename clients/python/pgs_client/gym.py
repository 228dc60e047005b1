"""Gymnasium environments trained by the service: `RemotePolicy` and `train` (`pgs_client[gym]`).

    import gymnasium as gym
    from pgs_client import Client
    from pgs_client.gym import RemotePolicy, train

    env = gym.make("CartPole-v1")
    with Client() as pgs:
        policy = RemotePolicy.for_spaces(pgs, env.observation_space, env.action_space)
        returns = train(env, policy, episodes=300)

The policy is the service's softmax-linear one. A `Box` observation is its state, flattened (the
identity feature map, plus a bias feature); a `Discrete(n)` action space is one head of n actions,
a `MultiDiscrete` one a head per element. Each episode is an episode of the service: `POST
/v1/policies/{id}/episodes`, one decision per step with its `episode_id`, and `POST
/v1/episodes/{id}/end` with the step rewards, which makes the update (returns to go, discounted by
`gamma`, less the policy's `episode_baseline`, averaged over `trajectories_per_update` episodes).

A `gymnasium.vector` environment steps its sub-environments together: each step is one batch
decision whose states belong to as many episodes as sub-environments (`episode_ids`, one per state).

Decisions not made here (where `train` could not know them): the policy starts from theta = 0
(uniform actions), with `objective: log_probability` (REINFORCE; the article's `probability`
learns far slower on returns in the hundreds) and `episode_baseline: normalize`; every option can
be given to `for_spaces`.
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping, Sequence
from typing import Any, TextIO

import gymnasium
import numpy as np
from gymnasium import spaces

from pgs_client import models as m
from pgs_client.client import Client
from pgs_client.progress import Progress

DEFAULTS: Mapping[str, Any] = {
    "learning_rate": 0.3,
    "objective": "log_probability",
    "episode_baseline": "normalize",
    "gamma": 0.99,
    "init": {"distribution": "zeros"},
}
"""The policy options `for_spaces` uses unless given others (see the module's docstring)."""


class RemotePolicy:
    """A policy of the service that reads a Gymnasium observation and answers a Gymnasium action."""

    def __init__(
        self, client: Client, policy: m.PolicyOut, observation_space: Any, action_space: Any
    ) -> None:
        self.client = client
        self.policy = policy
        self.observation_space = observation_space
        self.action_space = action_space
        self.heads = heads_for(action_space)
        if len(self.heads) != len(policy.heads):
            raise ValueError(
                f"policy {policy.id} has {len(policy.heads)} heads; the action space needs {len(self.heads)}"
            )

    @property
    def id(self) -> str:
        return self.policy.id

    @classmethod
    def for_spaces(
        cls,
        client: Client,
        observation_space: Any,
        action_space: Any,
        *,
        name: str | None = None,
        **options: Any,
    ) -> RemotePolicy:
        """A new policy of the service for these spaces; `options` are PolicyCreate fields
        (learning_rate, objective, gamma, episode_baseline, trajectories_per_update, init, ...)."""
        body = m.PolicyCreate.model_validate(
            {
                **DEFAULTS,
                "name": name or f"gym-{type(action_space).__name__.lower()}",
                "features": features_of(observation_space),
                "feature_map": "identity",
                "bias": True,
                "heads": [h.model_dump() for h in heads_for(action_space)],
                **options,
            }
        )
        return cls(client, client.create_policy(body), observation_space, action_space)

    def state(self, observation: Any) -> list[float]:
        return [float(x) for x in np.asarray(observation, dtype=np.float64).ravel()]

    def action(self, decision: m.DecisionOut) -> Any:
        """The Gymnasium action of a decision (its heads' indices, offset by the space's `start`)."""
        return action_of(self.action_space, [h.index for h in decision.heads])

    def act(
        self, observation: Any, *, greedy: bool = False, record: bool = True, episode_id: str | None = None
    ) -> Any:
        """The action for one observation (`greedy`: the most probable; `record=False`: a dry run)."""
        body = m.DecisionCreate(
            state=self.state(observation),
            mode="greedy" if greedy else "sample",
            record=record,
            episode_id=episode_id,
        )
        return self.action(self.client.create_decision(self.policy.id, body))

    def act_batch(
        self,
        observations: Sequence[Any],
        *,
        greedy: bool = False,
        episode_ids: Sequence[str | None] | None = None,
    ) -> list[Any]:
        """Actions for many observations in one request (one per sub-environment of a vector env)."""
        body = m.DecisionBatchIn(
            states=[self.state(o) for o in observations],
            mode="greedy" if greedy else "sample",
            episode_ids=None if episode_ids is None else list(episode_ids),
        )
        return [self.action(d) for d in self.client.create_decisions(self.policy.id, body).decisions]


def features_of(observation_space: Any) -> int:
    if not isinstance(observation_space, spaces.Box):
        raise TypeError(
            "RemotePolicy reads Box observations (the state is the observation, flattened), "
            f"not {observation_space}"
        )
    return int(np.prod(observation_space.shape))


def heads_for(action_space: Any) -> list[m.HeadSpec]:
    """One head for Discrete, one per element (row-major) for MultiDiscrete; labels are the actions."""
    if isinstance(action_space, spaces.Discrete):
        start = int(action_space.start)
        return [m.HeadSpec(name="action", actions=[str(start + i) for i in range(int(action_space.n))])]
    if isinstance(action_space, spaces.MultiDiscrete):
        nvec, starts = action_space.nvec.ravel().tolist(), action_space.start.ravel().tolist()
        return [
            m.HeadSpec(name=f"a{i}", actions=[str(int(s) + j) for j in range(int(n))])
            for i, (n, s) in enumerate(zip(nvec, starts, strict=True))
        ]
    raise TypeError(f"RemotePolicy answers Discrete or MultiDiscrete actions, not {action_space}")


def action_of(action_space: Any, indices: Sequence[int]) -> Any:
    if isinstance(action_space, spaces.Discrete):
        return np.int64(int(action_space.start) + indices[0])
    start = action_space.start.ravel()
    values = [int(s) + i for s, i in zip(start, indices, strict=True)]
    return np.asarray(values, dtype=action_space.dtype).reshape(action_space.shape)


def train(
    env: Any,
    policy: RemotePolicy,
    episodes: int,
    *,
    seed: int | None = None,
    progress: bool | TextIO = True,
) -> list[float]:
    """Run `episodes` episodes of `env` (a `gymnasium.Env` or a `gymnasium.vector.VectorEnv`) with
    the policy, each one an episode of the service whose end makes the update; the returns, in the
    order the episodes ended. `seed` seeds the first reset; `progress`: a bar on stderr (or on
    this stream; False: none)."""
    if episodes < 1:
        raise ValueError("episodes must be at least 1")
    bar = None if progress is False else Progress(episodes, None if progress is True else progress)
    try:
        if isinstance(env, gymnasium.vector.VectorEnv):
            return _train_vector(env, policy, episodes, seed, bar)
        return _train_single(env, policy, episodes, seed, bar)
    finally:
        if bar is not None:
            bar.close()


def _train_single(
    env: Any, policy: RemotePolicy, episodes: int, seed: int | None, bar: Progress | None
) -> list[float]:
    client, returns, steps = policy.client, [], 0
    for k in range(episodes):
        observation, _ = env.reset(seed=seed if k == 0 else None)
        episode = client.create_episode(policy.id)
        rewards: list[float] = []
        done = False
        while not done:
            action = policy.act(observation, episode_id=episode.id)
            observation, reward, terminated, truncated, _ = env.step(action)
            rewards.append(float(reward))
            done = bool(terminated or truncated)
        client.end_episode(episode.id, m.EpisodeEnd(rewards=rewards))
        returns.append(sum(rewards))
        steps += len(rewards)
        if bar is not None:
            bar.update(returns, steps)
    return returns


def _train_vector(
    env: Any, policy: RemotePolicy, episodes: int, seed: int | None, bar: Progress | None
) -> list[float]:
    """Every sub-env runs episodes of its own; one batch decision a step for those in one.

    Gymnasium's default autoreset (NEXT_STEP): the step after a sub-env's episode ended resets it,
    ignoring its action, so that sub-env sits out one decision; with SAME_STEP the observation
    returned with the end is already the next episode's first."""
    mode = env.metadata.get("autoreset_mode", gymnasium.vector.AutoresetMode.NEXT_STEP)
    if mode not in (gymnasium.vector.AutoresetMode.NEXT_STEP, gymnasium.vector.AutoresetMode.SAME_STEP):
        raise ValueError(f"train needs a vector env that resets itself (NEXT_STEP or SAME_STEP), not {mode}")
    same_step = mode == gymnasium.vector.AutoresetMode.SAME_STEP
    client, n = policy.client, int(env.num_envs)
    idle = action_of(policy.action_space, [0] * len(policy.heads))  # for sub-envs not in an episode
    started = itertools.count(1)
    returns: list[float] = []
    rewards: list[list[float]] = [[] for _ in range(n)]
    steps = 0

    def start() -> str | None:
        return client.create_episode(policy.id).id if next(started) <= episodes else None

    observations, _ = env.reset(seed=seed)
    episode_of: list[str | None] = [start() for _ in range(n)]
    resetting = [False] * n
    while len(returns) < episodes:  # each one started ends, and adds its return
        acting = [i for i in range(n) if episode_of[i] is not None and not resetting[i]]
        actions = [idle] * n
        if acting:
            chosen = policy.act_batch(
                [observations[i] for i in acting], episode_ids=[episode_of[i] for i in acting]
            )
            for i, action in zip(acting, chosen, strict=True):
                actions[i] = action
        observations, reward, terminated, truncated, _ = env.step(np.stack(actions))
        for i in range(n):
            if resetting[i]:  # this step was its reset: the observation is a new episode's first
                resetting[i] = False
                episode_of[i] = start()
                continue
            episode = episode_of[i]
            if episode is None or i not in acting:
                continue
            rewards[i].append(float(reward[i]))
            if terminated[i] or truncated[i]:
                client.end_episode(episode, m.EpisodeEnd(rewards=rewards[i]))
                returns.append(sum(rewards[i]))
                steps += len(rewards[i])
                rewards[i] = []
                episode_of[i] = start() if same_step else None
                resetting[i] = not same_step
                if bar is not None:
                    bar.update(returns, steps)
    return returns
