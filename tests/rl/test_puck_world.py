"""Puck World: the single (Gymnasium-style) and the vectorised environment, and the rollouts."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from service.rl.features import make_feature_map
from service.rl.policy import SoftmaxLinearPolicy
from service.rl.puck_world import (
    PUCK_WORLD_BAD_THETA,
    PUCK_WORLD_HEAD_SIZES,
    PuckWorld,
    PuckWorldParams,
    VectorPuckWorld,
)
from service.rl.rollouts import evaluate, run_episode, run_episodes

POLICY = SoftmaxLinearPolicy(head_sizes=PUCK_WORLD_HEAD_SIZES, n_features=2)
BAD_THETA = np.array(PUCK_WORLD_BAD_THETA)
GOOD_THETA = np.array([[-3.0, 0.0, 3.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, -3.0, 0.0, 3.0]])
PHI = make_feature_map("puck_direction")


def play_single(seed: int, theta: np.ndarray, params: PuckWorldParams | None = None) -> dict[str, list[Any]]:
    """Drive PuckWorld with the numpy policy, one shared generator, as the article does."""
    rng = np.random.default_rng(seed)
    env = PuckWorld(params, rng=rng)
    obs, _ = env.reset()
    out: dict[str, list[Any]] = {"states": [obs], "actions": [], "rewards": [], "end": []}
    while True:
        a = POLICY.sample(theta, PHI(obs), rng)
        obs, r, terminated, truncated, _ = env.step(a)
        out["states"].append(obs)
        out["actions"].append(a)
        out["rewards"].append(r)
        if terminated or truncated:
            out["end"] = [terminated, truncated]
            return out


def test_defaults_are_the_articles_constants() -> None:
    p = PuckWorldParams()
    assert (p.world_size, p.target_xy, p.spawn_min_distance, p.step_size, p.max_steps, p.reach_distance) == (
        500.0, (250.0, 250.0), 10.0, 2.0, 300, 5.0,
    )  # fmt: skip
    assert BAD_THETA.shape == (2, 6)


def test_reset_spawns_inside_the_square_away_from_the_target_and_is_seeded() -> None:
    env = PuckWorld()
    for seed in range(200):
        obs, info = env.reset(seed=seed)
        assert 0 <= obs[0] < 500 and 0 <= obs[1] < 500
        assert info["distance"] > 10
        np.testing.assert_array_equal(obs[2:], [250.0, 250.0])
    np.testing.assert_array_equal(env.reset(seed=7)[0], PuckWorld().reset(seed=7)[0])


def test_step_moves_by_two_per_axis_and_rewards_the_decrease_in_distance() -> None:
    env = PuckWorld()
    env.reset(options={"puck": (100.0, 300.0)})
    obs, reward, terminated, truncated, _ = env.step(np.array([2, 0]))
    np.testing.assert_array_equal(obs, [102.0, 298.0, 250.0, 250.0])
    assert reward == pytest.approx(math.hypot(150, 50) - math.hypot(148, 48))
    assert not terminated and not truncated


def test_episode_terminates_below_reach_distance_and_truncates_at_max_steps() -> None:
    env = PuckWorld()
    env.reset(options={"puck": (256.0, 250.0)})
    assert env.step([1, 1])[2:4] == (False, False)  # distance 6: not yet
    assert env.step([0, 1])[2:4] == (True, False)  # distance 4 < 5
    with pytest.raises(RuntimeError, match="reset"):
        env.step([1, 1])
    env = PuckWorld(PuckWorldParams(max_steps=3))
    env.reset(options={"puck": (0.0, 0.0)})
    ends = [env.step([1, 1])[2:4] for _ in range(3)]
    assert ends == [(False, False), (False, False), (False, True)]


def test_single_and_vectorised_give_identical_trajectories_for_the_same_seed_and_policy() -> None:
    for seed in range(5):
        single = play_single(seed, BAD_THETA)
        batch = run_episodes(POLICY, BAD_THETA, np.random.default_rng(seed), 1)
        episode = batch.episode(0)
        np.testing.assert_array_equal(episode.states, np.array(single["states"]))
        np.testing.assert_array_equal(episode.actions, np.array(single["actions"]))
        np.testing.assert_array_equal(episode.rewards, np.array(single["rewards"]))
        assert episode.reached == single["end"][0]


def test_fast_single_rollout_equals_the_gym_style_environment_driven_by_the_policy() -> None:
    for seed, theta in [(0, BAD_THETA), (1, GOOD_THETA), (2, 0.3 * GOOD_THETA)]:
        single = play_single(seed, theta)
        fast = run_episode(POLICY, theta, np.random.default_rng(seed))
        np.testing.assert_array_equal(fast.states, np.array(single["states"]))
        np.testing.assert_array_equal(fast.actions, np.array(single["actions"]))
        np.testing.assert_array_equal(fast.rewards, np.array(single["rewards"]))
        assert fast.reached == single["end"][0]


def test_vectorised_batch_matches_single_environments_started_and_driven_alike() -> None:
    batch = run_episodes(POLICY, 0.5 * GOOD_THETA, np.random.default_rng(3), 16)
    assert batch.reached.any() and batch.lengths.max() == batch.states.shape[0] - 1
    for i in range(16):
        ep = batch.episode(i)
        env = PuckWorld()
        env.reset(options={"puck": ep.states[0, :2]})
        for t in range(ep.steps):
            obs, r, terminated, truncated, _ = env.step(ep.actions[t])
            np.testing.assert_array_equal(obs, ep.states[t + 1])
            assert r == ep.rewards[t]
        assert terminated == ep.reached and (terminated or truncated)


def test_vectorised_environment_masks_finished_episodes() -> None:
    env = VectorPuckWorld(2)
    env.reset(options={"puck": [[256.0, 250.0], [0.0, 0.0]]})
    _, r, term, trunc, _ = env.step(np.array([[1, 1], [2, 2]]))
    assert term.tolist() == [False, False]
    _, r, term, _, _ = env.step(np.array([[0, 1], [2, 2]]))
    assert term.tolist() == [True, False] and env.active.tolist() == [False, True]
    frozen = env.puck[0].copy()
    _, r, term, trunc, _ = env.step(np.array([[0, 0], [2, 2]]))
    np.testing.assert_array_equal(env.puck[0], frozen)
    assert r[0] == 0.0 and not term[0] and not trunc[0]


def test_evaluation_of_a_good_policy_is_close_to_the_shortest_paths() -> None:
    strong = 30 * GOOD_THETA
    result = evaluate(POLICY, strong, np.random.default_rng(0), episodes=200)
    assert result.reached_fraction == 1.0
    assert result.solved()
    bad = evaluate(POLICY, BAD_THETA, np.random.default_rng(0), episodes=200)
    assert not bad.solved()


def test_single_puck_world_passes_the_gymnasium_env_checker() -> None:
    pytest.importorskip("gymnasium")
    from gymnasium.utils.env_checker import check_env

    check_env(PuckWorld(), skip_render_check=True)  # type: ignore[arg-type]  # a gymnasium.Env at runtime
