"""Logs for the engine's tests: hand-made ones, and logs simulated from a known reward model."""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass

import numpy as np

from service.evaluation.engine import LogChunk, PolicyShape
from service.rl.features import make_feature_map
from service.rl.policy import SoftmaxLinearPolicy


def chunks_of(log: LogChunk, size: int) -> Callable[[], Iterator[LogChunk]]:
    """The log as a factory of chunks of ``size`` decisions (the last one shorter)."""

    def factory() -> Iterator[LogChunk]:
        n = len(log.rewards)
        for lo in range(0, n, size):
            hi = min(n, lo + size)
            yield LogChunk(
                log.states[lo:hi], log.actions[lo:hi], log.probability[lo:hi], log.rewards[lo:hi],
                list(log.allowed[lo:hi]),
            )  # fmt: skip

    return factory


@dataclass(frozen=True)
class World:
    """Contexts drawn uniformly from a fixed set, and a linear mean reward per joint action, so a
    candidate's true value is an exact finite sum."""

    shape: PolicyShape
    contexts: np.ndarray  # (m, state_size)
    reward_weights: np.ndarray  # (n_features, n_joint_actions): mean reward = phi . w[:, joint(a)]
    noise: float

    @property
    def policy(self) -> SoftmaxLinearPolicy:
        return SoftmaxLinearPolicy(self.shape.head_sizes, self.shape.n_features)

    def phi(self, states: np.ndarray) -> np.ndarray:
        return make_feature_map(self.shape.feature_map, bias=self.shape.bias)(states)  # type: ignore[arg-type]

    def joint_distribution(self, prs: Sequence[np.ndarray]) -> np.ndarray:
        joint = prs[0]
        for pr in prs[1:]:
            joint = (joint[:, :, None] * pr[:, None, :]).reshape(joint.shape[0], -1)
        return joint

    def true_value(self, theta: np.ndarray, greedy: bool = False, floor: float = 0.0) -> float:
        """E_x sum_a pi(a|x) E[r | x, a] over the fixed contexts (uniform)."""
        phi = self.phi(self.contexts)
        prs = self.policy.distributions(theta, phi, None, floor, greedy=greedy)
        mean = phi @ self.reward_weights  # (m, joint actions)
        return float(np.mean(np.sum(self.joint_distribution(prs) * mean, axis=1)))

    def log(self, rng: np.random.Generator, n: int, theta_log: np.ndarray, floor: float) -> LogChunk:
        """n decisions sampled by the logging policy (service.rl's decide), rewards from the model."""
        states = self.contexts[rng.integers(0, len(self.contexts), n)]
        phi = self.phi(states)
        _, actions, probability = self.policy.decide(theta_log, phi, rng, np.zeros(n, bool), None, floor)
        joint = np.ravel_multi_index(tuple(actions.T), self.shape.head_sizes)
        mean = np.einsum("nf,fn->n", phi, self.reward_weights[:, joint])
        rewards = mean + self.noise * rng.normal(size=n)
        return LogChunk(states, actions, probability, rewards, [None] * n)


def world(head_sizes: tuple[int, ...], seed: int = 0, contexts: int = 12, noise: float = 1.0) -> World:
    rng = np.random.default_rng(seed)
    shape = PolicyShape("identity", True, 2, 3, head_sizes)
    joint = int(np.prod(head_sizes))
    return World(shape, rng.normal(size=(contexts, 2)), rng.normal(0, 1.0, (3, joint)), noise)
