"""A tiny Gymnasium environment whose learning is measurable in a few dozen episodes.

Each step shows a cue per head, +1 or -1 (a `Box` observation); an action copies the cue's sign
(index 1 for +1, 0 for -1) to earn 1 per head, else 0. An episode is `length` steps; a policy that
copies every cue returns `length * heads`, a uniform one half of it. With one head the action space
is `Discrete(2)`, with more `MultiDiscrete([2] * heads)`.
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces


class CueEnv(gymnasium.Env[np.ndarray, Any]):
    def __init__(self, heads: int = 1, length: int = 4) -> None:
        self.heads, self.length = heads, length
        self.observation_space = spaces.Box(-1.0, 1.0, shape=(heads,), dtype=np.float64)
        self.action_space: spaces.Space[Any] = (
            spaces.Discrete(2) if heads == 1 else spaces.MultiDiscrete([2] * heads)
        )
        self.cue = np.ones(heads)
        self.t = 0

    def _draw(self) -> np.ndarray:
        self.cue = self.np_random.choice([-1.0, 1.0], size=self.heads)
        return self.cue.copy()

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        self.t = 0
        return self._draw(), {}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        chosen = np.atleast_1d(np.asarray(action))
        reward = float(np.sum(chosen == (self.cue > 0)))
        self.t += 1
        return self._draw(), reward, self.t >= self.length, False, {}
