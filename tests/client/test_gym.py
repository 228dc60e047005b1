"""The Gymnasium bridge: spaces become heads and features, and an environment learned through the
service (a real `pgs serve`, SQLite and PostgreSQL), single and vectorised, by episodes."""

from __future__ import annotations

import io
import json

import gymnasium
import httpx
import numpy as np
import pytest
from gymnasium import spaces

from pgs_client import Client
from pgs_client.gym import RemotePolicy, action_of, features_of, heads_for, train
from tests.client.conftest import QUICK, Live
from tests.client.cue_env import CueEnv

EPISODES = 40
LEARNING = {"learning_rate": 0.5, "reward_to_go": False}  # a cue per step: each step's own reward


def test_spaces_become_heads_features_and_actions() -> None:
    assert features_of(spaces.Box(-1, 1, shape=(2, 3))) == 6
    (head,) = heads_for(spaces.Discrete(3, start=5))
    assert head.actions == ["5", "6", "7"] and action_of(spaces.Discrete(3, start=5), [2]) == 7
    grid = spaces.MultiDiscrete(np.array([[2, 3], [4, 2]]), start=np.array([[0, 1], [0, -1]]))
    assert [h.actions for h in heads_for(grid)] == [
        ["0", "1"],
        ["1", "2", "3"],
        ["0", "1", "2", "3"],
        ["-1", "0"],
    ]
    action = action_of(grid, [1, 2, 3, 0])
    assert action.shape == (2, 2) and action.tolist() == [[1, 3], [3, -1]] and grid.contains(action)
    with pytest.raises(TypeError, match="Box observations"):
        features_of(spaces.Discrete(4))
    with pytest.raises(TypeError, match="Discrete or MultiDiscrete"):
        heads_for(spaces.Box(-1, 1, shape=(2,)))


pytestmark_slow = pytest.mark.slow  # the tests below train against a real server


class Requests:
    """The paths a client asked for, and the bodies of the episode ends."""

    def __init__(self) -> None:
        self.paths: list[str] = []
        self.ends: list[list[float]] = []

    def __call__(self, request: httpx.Request) -> None:
        self.paths.append(request.url.path)
        if request.url.path.endswith("/end"):
            self.ends.append(json.loads(request.content)["rewards"])


def watched(live: Live) -> tuple[Client, Requests]:
    seen = Requests()
    http = httpx.Client(event_hooks={"request": [seen]}, timeout=30)
    return Client(live.url, api_key=live.api_key, retry=QUICK, http_client=http), seen


@pytestmark_slow
def test_a_discrete_env_is_learned_through_episodes(live: Live) -> None:
    client, seen = watched(live)
    env = CueEnv(heads=1, length=4)
    policy = RemotePolicy.for_spaces(client, env.observation_space, env.action_space, **LEARNING)
    bar = io.StringIO()
    returns = train(env, policy, episodes=EPISODES, seed=3, progress=bar)
    assert len(returns) == EPISODES and all(0 <= r <= 4 for r in returns)
    assert np.mean(returns[-10:]) >= 3.5  # a uniform policy returns 2 on average
    for cue in (-1.0, 1.0):  # it copies the cue
        assert policy.act(np.array([cue]), greedy=True, record=False) == (1 if cue > 0 else 0)
    assert seen.paths.count(f"/v1/policies/{policy.id}/episodes") == EPISODES
    assert [len(rewards) for rewards in seen.ends] == [4] * EPISODES
    assert f"episodes {EPISODES}/{EPISODES} [" in bar.getvalue() and "steps/s" in bar.getvalue()
    version = client.get_policy(policy.id).version
    assert version == EPISODES  # one update per episode (trajectories_per_update 1)


@pytestmark_slow
@pytest.mark.parametrize("autoreset", ["NEXT_STEP", "SAME_STEP"])
def test_a_vector_env_steps_all_its_sub_envs_in_one_batch_decision(live: Live, autoreset: str) -> None:
    client, seen = watched(live)
    mode = gymnasium.vector.AutoresetMode[autoreset]
    envs = gymnasium.vector.SyncVectorEnv(
        [lambda: CueEnv(heads=2, length=4) for _ in range(4)], autoreset_mode=mode
    )
    policy = RemotePolicy.for_spaces(
        client, envs.single_observation_space, envs.single_action_space, **LEARNING
    )
    returns = train(envs, policy, episodes=EPISODES, seed=5, progress=False)
    assert len(returns) == EPISODES and all(0 <= r <= 8 for r in returns)
    assert np.mean(returns[-10:]) >= 6.5  # uniform: 4
    assert [len(rewards) for rewards in seen.ends] == [4] * EPISODES  # no reset step counted in any
    decisions = [p for p in seen.paths if "/decisions" in p]
    assert decisions and all(p.endswith("/decisions/batch") for p in decisions)
    assert len(decisions) < EPISODES * 4 / 2  # several sub-envs per request
    cues = np.array([1.0, -1.0])
    assert policy.act(cues, greedy=True, record=False).tolist() == [1, 0]
