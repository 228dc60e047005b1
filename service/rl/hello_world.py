"""Hello World, the article's first environment: learn which of three actions is rewarded.

One constant feature ``x = [1]``, one head of three actions (left, middle, right); the reward is +1
for the target action and -1 for any other. Each episode is one decision.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

HELLO_WORLD_ACTIONS: tuple[str, ...] = ("left", "middle", "right")
HELLO_WORLD_HEAD_SIZES: tuple[int, ...] = (len(HELLO_WORLD_ACTIONS),)
HELLO_WORLD_STATE: tuple[float, ...] = (1.0,)
"""The one constant state (and feature vector, with the identity map)."""


def target_index(target: int | str) -> int:
    """Accept an action index or its label."""
    if isinstance(target, str):
        if target not in HELLO_WORLD_ACTIONS:
            raise ValueError(f"unknown Hello World action {target!r}; choose one of {HELLO_WORLD_ACTIONS}")
        return HELLO_WORLD_ACTIONS.index(target)
    if not 0 <= int(target) < len(HELLO_WORLD_ACTIONS):
        raise ValueError(f"target must be in 0..{len(HELLO_WORLD_ACTIONS) - 1}, got {target}")
    return int(target)


@dataclass(frozen=True)
class HelloWorldParams:
    """Hello World's constants, with the article's values as defaults."""

    target: int | str = "middle"
    """The rewarded action, as an index or a label."""
    reward_hit: float = 1.0
    """Reward for choosing the target."""
    reward_miss: float = -1.0
    """Reward for any other action."""


class HelloWorld:
    """The article's Hello World, with Gymnasium-style ``reset``/``step``.

    ## Action space
    One head of 3 actions: 0 left, 1 middle, 2 right.

    ## Observation space
    The constant ``[1.0]``.

    ## Rewards
    ``reward_hit`` (+1) for the target action, ``reward_miss`` (-1) otherwise.

    ## Episode end
    Every episode is one step: ``step`` always returns ``terminated=True``.
    """

    def __init__(self, params: HelloWorldParams | None = None):
        self.params = params if params is not None else HelloWorldParams()
        self.target = target_index(self.params.target)

    @property
    def state(self) -> NDArray[np.float64]:
        return np.array(HELLO_WORLD_STATE)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[NDArray[np.float64], dict[str, Any]]:
        return self.state, {}

    def rewards(self, actions: NDArray[np.integer]) -> NDArray[np.float64]:
        """Rewards for a batch of actions ``(B,)`` or ``(B, 1)``."""
        a = np.asarray(actions).reshape(-1)
        return np.where(a == self.target, self.params.reward_hit, self.params.reward_miss).astype(np.float64)

    def step(self, action: Any) -> tuple[NDArray[np.float64], float, bool, bool, dict[str, Any]]:
        reward = float(self.rewards(np.asarray(action).reshape(1))[0])
        return self.state, reward, True, False, {"hit": reward == self.params.reward_hit}
