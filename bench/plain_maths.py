"""Does the plain-Python path of tiny policies still pay? numpy against plain floats, per call.

For a Hello World policy (theta 1 x 3) and a Puck World policy (2 x 6), the time of
``LivePolicy.decide`` and ``LivePolicy.apply_rewards`` on batches of 1 to 64 states, once forced
onto numpy and once onto the plain path (``service.rl.policy.plain_*``); then Puck World episodes
of the article's bad theta, by ``run_episode`` (plain) and by ``run_episodes(..., 1)`` (numpy).
Each figure is the best of several interleaved repeats, so that other load on the machine inflates
it as little as possible. ``ratio`` is numpy's time over plain's: above 1 the plain path pays.

Usage: ``python bench/plain_maths.py [--batches 1 4 8 16 64]``.
"""

from __future__ import annotations

import argparse
import sys
import time
import timeit
from collections.abc import Callable
from pathlib import Path

import numpy as np

# the repository instead of bench/, whose http.py would hide the standard library's http
sys.path.pop(0)
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from service.policies.domain import LivePolicy
from service.rl.features import FeatureMapName, n_features_for
from service.rl.puck_world import PUCK_WORLD_BAD_THETA
from service.rl.reinforce import TrainingConfig
from service.rl.rollouts import run_episode, run_episodes

POLICIES: dict[str, tuple[FeatureMapName, int, tuple[int, ...]]] = {
    "hello_world 1x3": ("identity", 1, (3,)),
    "puck_world 2x6": ("puck_direction", 4, (3, 3)),
}
REPEATS = 7


def live_policy(
    feature_map: FeatureMapName, state_size: int, sizes: tuple[int, ...], plain: bool
) -> LivePolicy:
    n_features = n_features_for(feature_map, state_size)
    heads = [{"name": f"h{i}", "actions": [str(j) for j in range(k)]} for i, k in enumerate(sizes)]
    policy = LivePolicy(
        id="p", version=0, state_size=state_size, feature_map=feature_map, bias=False,
        n_features=n_features, heads=heads, learning_rate=0.01, objective="probability",
        derivative="analytic", theta=np.random.default_rng(0).uniform(-0.5, 0.5, (n_features, sum(sizes))),
    )  # fmt: skip
    setattr(policy, "plain_python", lambda n_states: plain)  # noqa: B010 - force one path
    return policy


def best_per_call(calls: dict[str, Callable[[], object]]) -> dict[str, float]:
    """Seconds per call of each, the best of REPEATS rounds that run them in turn."""
    number = {
        name: max(1, int(0.02 / min(timeit.repeat(f, number=1, repeat=3)))) for name, f in calls.items()
    }
    best = dict.fromkeys(calls, float("inf"))
    for _ in range(REPEATS):
        for name, f in calls.items():
            best[name] = min(best[name], timeit.timeit(f, number=number[name]) / number[name])
    return best


def decide_and_reward(
    policy: LivePolicy, states: list[list[float]]
) -> tuple[Callable[[], object], Callable[[], object]]:
    """A batch of decisions of ``states``, and the rewards of one such batch (small, theta barely moves)."""
    greedy, rewards, rng = [False] * len(states), [0.5] * len(states), np.random.default_rng(2)
    actions = policy.decide(states, greedy, rng)[2]
    return (lambda: policy.decide(states, greedy, rng)), (
        lambda: policy.apply_rewards(states, actions, rewards)
    )


def online(batches: list[int]) -> None:
    print(f"{'policy':16s} {'states':>6s} | {'decide: numpy':>13s} {'plain':>8s} {'ratio':>6s} | "
          f"{'reward: numpy':>13s} {'plain':>8s} {'ratio':>6s}")  # fmt: skip
    for label, (feature_map, state_size, sizes) in POLICIES.items():
        for n in batches:
            states = np.random.default_rng(1).uniform(0, 500, (n, state_size)).tolist()
            calls: dict[str, Callable[[], object]] = {}
            for path in ("numpy", "plain"):
                policy = live_policy(feature_map, state_size, sizes, plain=path == "plain")
                decide, reward = decide_and_reward(policy, states)
                calls[f"decide {path}"], calls[f"reward {path}"] = decide, reward
            t = best_per_call(calls)
            us = {k: v * 1e6 for k, v in t.items()}
            print(
                f"{label:16s} {n:6d} | {us['decide numpy']:10.1f} us {us['decide plain']:5.1f} us "
                f"{t['decide numpy'] / t['decide plain']:6.2f} | {us['reward numpy']:10.1f} us "
                f"{us['reward plain']:5.1f} us {t['reward numpy'] / t['reward plain']:6.2f}"
            )


def episodes() -> None:
    policy, theta = TrainingConfig().make_policy(), np.array(PUCK_WORLD_BAD_THETA)
    seeds = range(10)
    steps = sum(run_episode(policy, theta, np.random.default_rng(s)).steps for s in seeds)

    def plain() -> None:
        for s in seeds:
            run_episode(policy, theta, np.random.default_rng(s))

    def numpy() -> None:
        for s in seeds:
            run_episodes(policy, theta, np.random.default_rng(s), 1)

    start = time.perf_counter()
    t = best_per_call({"plain": plain, "numpy": numpy})
    print(
        f"Puck World episodes ({steps} steps): run_episode (plain) {steps / t['plain']:,.0f} steps/s, "
        f"run_episodes(1) (numpy) {steps / t['numpy']:,.0f} steps/s, ratio {t['numpy'] / t['plain']:.2f} "
        f"({time.perf_counter() - start:.0f} s)"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 4, 8, 16, 64])
    args = parser.parse_args()
    online(args.batches)
    episodes()


if __name__ == "__main__":
    main()
