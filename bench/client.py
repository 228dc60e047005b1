"""Environment steps per second of a Gymnasium loop through the bridge, against the same loop in process.

    python bench/client.py                  # CartPole-v1, a budget of 2,000 steps per bridge run
    python bench/client.py --steps 5000 --json out.json

Four runs of the same training loop (CartPole-v1, REINFORCE over the observations and a bias,
returns to go, gamma 0.99, normalised, one update per episode, theta from 0):

* bridge, 1 env: `pgs_client.gym.train` against a `pgs serve` it starts (SQLite in /dev/shm,
  no worker): a decision per step, an episode's start and end per episode;
* bridge, 8 envs: the same with `gymnasium.vector` (8 sub-envs): one batch decision per step;
* in process, 1 and 8 envs: `service.rl`'s maths called directly (the policy's `sample` and
  `weighted_gradient_sum`, `step_weights`), no HTTP and no database.

Each run is a whole number of episodes, stopped at the first episode end past its step budget
(the in-process runs get 20x the budget: they are that much faster). The figures are steps per
second, and each bridge run's ratio to the in-process run with as many envs, measured in this run.
"""

from __future__ import annotations

import os
import sys

# As bench/harness.py: run as a script, this folder is sys.path[0] and bench/http.py would shadow
# the standard library's `http`. Put the repository there instead, where bench.harness is found.
if sys.path and os.path.realpath(sys.path[0] or os.curdir) == os.path.dirname(os.path.realpath(__file__)):
    sys.path[0] = os.path.dirname(os.path.dirname(os.path.realpath(__file__)))

import argparse
import json
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from bench.harness import Server, free_port
from pgs_client import Client
from pgs_client.gym import RemotePolicy, train
from service.rl.features import identity_with_bias
from service.rl.policy import SoftmaxLinearPolicy
from service.rl.reinforce import step_weights

REPO = Path(__file__).resolve().parents[1]
LEARNING_RATE, GAMMA = 0.05, 0.99
ENV = "CartPole-v1"
IN_PROCESS_FACTOR = 20


@dataclass(frozen=True)
class Run:
    name: str
    envs: int
    episodes: int
    steps: int
    seconds: float

    @property
    def steps_per_second(self) -> float:
        return self.steps / self.seconds


def make_env(envs: int) -> Any:
    return gym.make_vec(ENV, num_envs=envs) if envs > 1 else gym.make(ENV)


def bridge(client: Client, envs: int, budget: int, seed: int) -> Run:
    """`train` in rounds of episodes (as many as the envs) until the budget of steps is spent."""
    env, single = make_env(envs), gym.make(ENV)
    policy = RemotePolicy.for_spaces(
        client, single.observation_space, single.action_space, learning_rate=LEARNING_RATE, gamma=GAMMA
    )
    steps = episodes = 0
    start = time.perf_counter()
    while steps < budget:
        returns = train(env, policy, episodes=envs, seed=seed + episodes, progress=False)
        steps += int(sum(returns))  # CartPole pays 1 a step: a return is its episode's length
        episodes += len(returns)
    return Run(
        f"bridge, {envs} env{'s' if envs > 1 else ''}", envs, episodes, steps, time.perf_counter() - start
    )


def in_process(envs: int, budget: int, seed: int) -> Run:
    """The same loop with the policy maths called directly: sample each step, one update per episode."""
    env = make_env(envs)
    policy = SoftmaxLinearPolicy(head_sizes=(2,), n_features=5)
    theta, rng = policy.zeros(), np.random.default_rng(seed)
    observations, _ = env.reset(seed=seed) if envs > 1 else (None, None)
    trajectories: list[tuple[list[np.ndarray], list[int], list[float]]] = [([], [], []) for _ in range(envs)]
    steps = episodes = 0
    start = time.perf_counter()
    if envs == 1:
        while steps < budget:
            observation, _ = env.reset(seed=seed + episodes)
            phis, actions, rewards, done = [], [], [], False
            while not done:
                phi = identity_with_bias(np.asarray(observation, dtype=np.float64)[None, :])[0]
                action = int(policy.sample(theta, phi, rng)[0])
                observation, reward, terminated, truncated, _ = env.step(action)
                phis.append(phi)
                actions.append(action)
                rewards.append(float(reward))
                done = bool(terminated or truncated)
            theta = update(policy, theta, phis, actions, rewards)
            steps, episodes = steps + len(rewards), episodes + 1
    else:
        resetting = np.zeros(envs, dtype=bool)
        while steps < budget:
            phi = identity_with_bias(np.asarray(observations, dtype=np.float64))
            chosen = policy.sample(theta, phi, rng)[:, 0]
            observations, reward, terminated, truncated, _ = env.step(chosen)
            for i in range(envs):
                if resetting[i]:  # NEXT_STEP autoreset: this step reset it, its action was ignored
                    resetting[i] = False
                    continue
                phis, acts, rewards = trajectories[i]
                phis.append(phi[i])
                acts.append(int(chosen[i]))
                rewards.append(float(reward[i]))
                if terminated[i] or truncated[i]:
                    theta = update(policy, theta, phis, acts, rewards)
                    steps, episodes = steps + len(rewards), episodes + 1
                    trajectories[i] = ([], [], [])
                    resetting[i] = True
    return Run(
        f"in process, {envs} env{'s' if envs > 1 else ''}", envs, episodes, steps, time.perf_counter() - start
    )


def update(
    policy: SoftmaxLinearPolicy,
    theta: np.ndarray,
    phis: list[np.ndarray],
    actions: list[int],
    rewards: list[float],
) -> np.ndarray:
    """What the service's episode end does: theta + alpha (1/T) sum_t w_t grad log pr_{a_t}."""
    weights = step_weights(
        np.asarray(rewards)[:, None],
        np.array([len(rewards)]),
        reward_to_go=True,
        gamma=GAMMA,
        baseline="normalize",
    )[:, 0]
    gradient = policy.weighted_gradient_sum(
        theta, np.stack(phis), np.asarray(actions)[:, None], weights, objective="log_probability"
    )
    new: np.ndarray = theta + LEARNING_RATE * gradient
    return new


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n", 1)[0])
    parser.add_argument("--steps", type=int, default=2000, help="step budget of each bridge run")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--json", type=Path, help="also write the figures here")
    args = parser.parse_args(argv)

    runs: list[Run] = []
    with tempfile.TemporaryDirectory(dir="/dev/shm" if os.path.isdir("/dev/shm") else None) as folder:
        port = free_port()
        env = {**os.environ, "PGS_DATABASE_URL": f"sqlite:///{folder}/pgs.db", "PGS_LOG_LEVEL": "warning"}
        argv_serve = [sys.executable, "-m", "service.cli", "serve", "--port", str(port), "--workers", "0"]
        server = Server("client", argv_serve, env, port, Path(folder))
        try:
            server.wait_ready()
            with Client(server.base) as client:
                for envs in (1, 8):
                    runs.append(bridge(client, envs, args.steps, args.seed))
                    print(f"  {runs[-1].name}: {runs[-1].steps_per_second:,.0f} steps/s", file=sys.stderr)
        finally:
            server.stop()
    for envs in (1, 8):
        runs.append(in_process(envs, args.steps * IN_PROCESS_FACTOR, args.seed))
        print(f"  {runs[-1].name}: {runs[-1].steps_per_second:,.0f} steps/s", file=sys.stderr)

    baseline = {r.envs: r for r in runs if r.name.startswith("in process")}
    print(f"{ENV}, REINFORCE, environment steps per second (ratio: to in process with as many envs)")
    print(f"{'run':<20} {'episodes':>8} {'steps':>8} {'seconds':>8} {'steps/s':>9} {'ratio':>7}")
    for r in runs:
        ratio = r.steps_per_second / baseline[r.envs].steps_per_second
        print(
            f"{r.name:<20} {r.episodes:>8} {r.steps:>8} {r.seconds:>8.2f} "
            f"{r.steps_per_second:>9,.0f} {ratio:>7.3f}"
        )
    one, eight = (next(r for r in runs if r.name == f"bridge, {n} env{'s' if n > 1 else ''}") for n in (1, 8))
    print(f"bridge, 8 envs / bridge, 1 env: {eight.steps_per_second / one.steps_per_second:.2f}x")
    if args.json:
        figures = [{**asdict(r), "steps_per_second": r.steps_per_second} for r in runs]
        args.json.write_text(json.dumps({"env": ENV, "runs": figures}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
