"""CartPole-v1 learned by the service, end to end: start `pgs serve` (or `make serve`), then

    python examples/cartpole.py                      # 8 environments stepped together, 300 episodes
    python examples/cartpole.py --envs 1 --episodes 200 --url http://127.0.0.1:8000

Needs `pip install 'clients/python[gym]'` (the Makefile's set-up installs it). The policy is the
service's softmax-linear one over the 4 observations and a bias; each episode is an episode of the
service, whose end makes one REINFORCE update (returns to go, discounted, normalised). It prints the
mean return per block of episodes, and the greedy policy's return at the end.
"""

from __future__ import annotations

import argparse
import statistics
import sys

import gymnasium as gym

from pgs_client import Client
from pgs_client.gym import RemotePolicy, train


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n", 1)[0])
    parser.add_argument("--url", help="the service (default: $PGS_URL, else http://127.0.0.1:8000)")
    parser.add_argument("--episodes", type=int, default=300)
    parser.add_argument(
        "--envs", type=int, default=8, help="sub-environments of a gymnasium.vector env (1: none)"
    )
    parser.add_argument("--learning-rate", type=float, default=0.3)
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args(argv)

    env = gym.make_vec("CartPole-v1", num_envs=args.envs) if args.envs > 1 else gym.make("CartPole-v1")
    single = gym.make("CartPole-v1")
    with Client(args.url) as pgs:
        policy = RemotePolicy.for_spaces(
            pgs,
            single.observation_space,
            single.action_space,
            name="cartpole",
            learning_rate=args.learning_rate,
        )
        print(f"policy {policy.id}", file=sys.stderr)
        returns = train(env, policy, episodes=args.episodes, seed=args.seed)
        block = max(1, args.episodes // 10)
        for start in range(0, len(returns), block):
            chunk = returns[start : start + block]
            print(
                f"episodes {start + 1:4d}-{start + len(chunk):4d}: mean return {statistics.mean(chunk):6.1f}"
            )
        observation, _ = single.reset(seed=args.seed + 1000)
        greedy, done = 0.0, False
        while not done:  # the learned policy, greedy, not recorded
            observation, reward, terminated, truncated, _ = single.step(
                policy.act(observation, greedy=True, record=False)
            )
            greedy, done = greedy + float(reward), bool(terminated or truncated)
        print(f"greedy return after training: {greedy:.0f} (500 is CartPole-v1's most)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
