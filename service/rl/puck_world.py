"""Puck World, the article's second environment, as one environment and as a vectorised batch.

Every constant of the article's source is a field of :class:`PuckWorldParams` with the article's
value as default. ``PuckWorld`` follows the Gymnasium conventions (and is a ``gymnasium.Env`` when
Gymnasium is installed; it is never required); ``VectorPuckWorld`` steps ``N`` episodes at once as
arrays. Both move the puck with the same arithmetic, so the same start and the same actions give
bit-identical observations and rewards, and both draw the spawn from their generator the same way
(``rng.random()`` for x then y, re-drawn while too close), so ``VectorPuckWorld`` with one
environment and ``PuckWorld`` give identical trajectories from the same seed.

The puck is not confined to the square (the article's source does not clip it either); it can move at
most ``max_steps * step_size`` beyond an edge, which bounds the observation space.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

if TYPE_CHECKING:
    _EnvBase = object
else:  # Gymnasium is optional: subclass its Env only when it is there, so check_env accepts us
    try:
        from gymnasium import Env as _EnvBase
    except ImportError:  # pragma: no cover - exercised only without gymnasium
        _EnvBase = object

PUCK_WORLD_BAD_THETA: tuple[tuple[float, ...], ...] = (
    (-0.06344286448017344, -0.013060742152890104, 0.3612000714595811,
     -0.265469954891274, -0.25405646928285, -0.2317468792603885),
    (-0.32516165515685724, -0.03432296246933131, 0.383052435694907,
     0.2915076462546815, 0.046673970000944864, -0.17635189577351218),
)  # fmt: skip
"""The article's deliberately bad initial theta (2 features x 6 outputs); ``np.array`` it to use it."""

PUCK_WORLD_HEADS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("horizontal", ("left", "none", "right")),
    ("vertical", ("up", "none", "down")),
)
"""The two action heads and their labels; action index ``i`` moves by ``(i - 1) * step_size``."""
PUCK_WORLD_HEAD_SIZES: tuple[int, ...] = tuple(len(labels) for _, labels in PUCK_WORLD_HEADS)
STATE_DIM = 4


@dataclass(frozen=True)
class PuckWorldParams:
    """Puck World's constants, with the article's values as defaults (lengths in pixels)."""

    world_size: float = 500.0
    """Side of the square world; x grows rightwards, y downwards."""
    target: tuple[float, float] | None = None
    """Target position; ``None`` puts it at the centre ``(world_size / 2, world_size / 2)``."""
    spawn_min_distance: float = 10.0
    """The puck is spawned uniformly in the square, re-drawn while its distance to the target is <= this."""
    step_size: float = 2.0
    """Distance moved per step on each axis by a non-"none" action."""
    max_steps: int = 300
    """An episode is truncated after this many steps."""
    reach_distance: float = 5.0
    """An episode terminates (target reached) when the distance drops below this."""

    def __post_init__(self) -> None:
        if not (math.isfinite(self.world_size) and self.world_size > 0):
            raise ValueError(f"world_size must be positive and finite, got {self.world_size}")
        if self.max_steps < 1:
            raise ValueError(f"max_steps must be at least 1, got {self.max_steps}")
        if not (self.step_size > 0 and self.reach_distance > 0 and self.spawn_min_distance >= 0):
            raise ValueError("step_size and reach_distance must be positive, spawn_min_distance >= 0")
        if self.spawn_min_distance >= self.world_size / 2 and self.target is None:
            raise ValueError("spawn_min_distance leaves no room to spawn the puck")

    @property
    def target_xy(self) -> tuple[float, float]:
        if self.target is None:
            return (self.world_size / 2, self.world_size / 2)
        return (float(self.target[0]), float(self.target[1]))

    @property
    def observation_bounds(self) -> tuple[float, float]:
        """Lowest and highest coordinate an observation can hold."""
        reach = self.max_steps * self.step_size
        tx, ty = self.target_xy
        return (min(-reach, tx, ty), max(self.world_size + reach, tx, ty))

    def shortest_steps(self, puck: FloatArray) -> FloatArray:
        """Fewest steps from each start ``(..., 2)`` to the target: ``max(|dx|, |dy|) / step_size``."""
        tx, ty = self.target_xy
        return np.maximum(np.abs(tx - puck[..., 0]), np.abs(ty - puck[..., 1])) / self.step_size


@functools.lru_cache(maxsize=64)
def _gym_spaces(params: PuckWorldParams) -> tuple[Any, Any]:
    """Gymnasium's action and observation spaces (``None`` without Gymnasium), built once per params."""
    try:
        from gymnasium import spaces
    except ImportError:  # pragma: no cover
        return None, None
    low, high = params.observation_bounds
    action_space = spaces.MultiDiscrete(list(PUCK_WORLD_HEAD_SIZES))
    return action_space, spaces.Box(low, high, shape=(STATE_DIM,), dtype=np.float64)


def distance(px: float, py: float, tx: float, ty: float) -> float:
    """Euclidean distance with the same operations as the vectorised ``np.sqrt`` (bit-identical)."""
    dx, dy = tx - px, ty - py
    return math.sqrt(dx * dx + dy * dy)


class PuckWorld(_EnvBase):
    """Move a puck to a fixed target in a square world (the article's Puck World).

    ## Action space
    ``MultiDiscrete([3, 3])``: a horizontal head (0 left, 1 none, 2 right) and a vertical head
    (0 up, 1 none, 2 down; y grows downward). Index ``i`` moves by ``(i - 1) * step_size``.

    ## Observation space
    ``Box(low, high, (4,), float64)``: ``[x_puck, y_puck, x_target, y_target]`` in pixels; the
    bounds allow for the puck leaving the square by up to ``max_steps * step_size``.

    ## Rewards
    The decrease in distance to the target: ``R_t = dist_{t-1} - dist_t`` (positive when closer).

    ## Starting state
    The puck is drawn uniformly in the square (``rng.random()`` for x, then for y), re-drawn while
    its distance to the target is <= ``spawn_min_distance``. ``reset(options={"puck": (x, y)})``
    starts it at a given position instead.

    ## Episode end
    Terminated when the distance drops below ``reach_distance`` (the target is reached); truncated
    after ``max_steps`` steps otherwise.
    """

    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012 - Gymnasium's class attribute
    render_mode: str | None = None

    def __init__(self, params: PuckWorldParams | None = None, *, rng: np.random.Generator | None = None):
        self.params = params if params is not None else PuckWorldParams()
        self._np_random: np.random.Generator | None = rng
        self._tx, self._ty = self.params.target_xy
        self._px = self._py = 0.0
        self._dist = 0.0
        self._steps = 0
        self._done = True
        self.action_space, self.observation_space = _gym_spaces(self.params)

    @property
    def np_random(self) -> np.random.Generator:
        """The generator that spawns the puck (created unseeded on first use, as Gymnasium does)."""
        if self._np_random is None:
            self._np_random = np.random.default_rng()
        return self._np_random

    @np_random.setter
    def np_random(self, rng: np.random.Generator) -> None:
        self._np_random = rng

    @property
    def state(self) -> FloatArray:
        return np.array([self._px, self._py, self._tx, self._ty])

    @property
    def puck(self) -> tuple[float, float]:
        """The puck's position as plain floats."""
        return (self._px, self._py)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[FloatArray, dict[str, Any]]:
        if seed is not None:
            self._np_random = np.random.default_rng(seed)
        if options and "puck" in options:
            self._px, self._py = (float(v) for v in options["puck"])
        else:
            self._px, self._py = self._spawn(self.np_random)
        self._dist = distance(self._px, self._py, self._tx, self._ty)
        self._steps = 0
        self._done = False
        return self.state, {"distance": self._dist}

    def _spawn(self, rng: np.random.Generator) -> tuple[float, float]:
        size = self.params.world_size
        while True:
            px, py = rng.random() * size, rng.random() * size
            if distance(px, py, self._tx, self._ty) > self.params.spawn_min_distance:
                return px, py

    def step(self, action: Any) -> tuple[FloatArray, float, bool, bool, dict[str, Any]]:
        ax, ay = (int(a) for a in np.asarray(action).reshape(-1))
        reward, terminated, truncated = self.move(ax, ay)
        return self.state, reward, terminated, truncated, {"distance": self._dist}

    def move(self, ax: int, ay: int) -> tuple[float, bool, bool]:
        """``step`` on plain ints and floats (no arrays): ``(reward, terminated, truncated)``."""
        if self._done:
            raise RuntimeError("the episode has ended; call reset() before step()")
        if not (0 <= ax <= 2 and 0 <= ay <= 2):
            raise ValueError(f"actions must be in {{0, 1, 2}}, got ({ax}, {ay})")
        step = self.params.step_size
        self._px += (ax - 1) * step
        self._py += (ay - 1) * step
        d0, self._dist = self._dist, distance(self._px, self._py, self._tx, self._ty)
        self._steps += 1
        terminated = self._dist < self.params.reach_distance
        truncated = not terminated and self._steps >= self.params.max_steps
        self._done = terminated or truncated
        return d0 - self._dist, terminated, truncated

    def render(self) -> None:
        return None

    def close(self) -> None:
        return None


class VectorPuckWorld:
    """``num_envs`` Puck World episodes stepped together as arrays.

    State is kept as arrays over environments. It does not auto-reset: an episode that has ended is
    masked (``active`` is False; it no longer moves, its reward is 0 and it is neither terminated nor
    truncated again) until the next ``reset()``, which is what a batch of training trajectories
    wants. ``reset`` draws the spawns as ``rng.random((n, 2))`` for all pending environments, then
    again for those too close to the target, so one environment consumes the stream as
    ``PuckWorld`` does.
    """

    def __init__(
        self, num_envs: int, params: PuckWorldParams | None = None, *, rng: np.random.Generator | None = None
    ):
        if num_envs < 1:
            raise ValueError(f"num_envs must be at least 1, got {num_envs}")
        self.num_envs = num_envs
        self.params = params if params is not None else PuckWorldParams()
        self.np_random = rng if rng is not None else np.random.default_rng()
        self.target = np.array(self.params.target_xy)
        self.puck = np.zeros((num_envs, 2))
        self.dist = np.zeros(num_envs)
        self.steps = np.zeros(num_envs, dtype=np.int64)
        self.active = np.zeros(num_envs, dtype=bool)

    @property
    def states(self) -> FloatArray:
        """``(num_envs, 4)``: ``[x_puck, y_puck, x_target, y_target]`` per environment."""
        return np.concatenate([self.puck, np.broadcast_to(self.target, self.puck.shape)], axis=1)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[FloatArray, dict[str, Any]]:
        if seed is not None:
            self.np_random = np.random.default_rng(seed)
        if options and "puck" in options:
            self.puck = np.array(options["puck"], dtype=np.float64).reshape(self.num_envs, 2)
        else:
            self.puck = self._spawn(self.num_envs)
        self.dist = self._distance(self.puck)
        self.steps = np.zeros(self.num_envs, dtype=np.int64)
        self.active = np.ones(self.num_envs, dtype=bool)
        return self.states, {"distance": self.dist.copy()}

    def _spawn(self, n: int) -> FloatArray:
        puck = np.empty((n, 2))
        pending = np.arange(n)
        while pending.size:
            puck[pending] = self.np_random.random((pending.size, 2)) * self.params.world_size
            pending = pending[self._distance(puck[pending]) <= self.params.spawn_min_distance]
        return puck

    def _distance(self, puck: FloatArray) -> FloatArray:
        d = self.target - puck
        out: FloatArray = np.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1])
        return out

    def step(
        self, actions: NDArray[np.integer]
    ) -> tuple[FloatArray, FloatArray, BoolArray, BoolArray, dict[str, Any]]:
        """Move every active puck; ``actions`` is ``(num_envs, 2)`` (rows of inactive ones are ignored)."""
        actions = np.asarray(actions).reshape(self.num_envs, 2)
        idx = np.flatnonzero(self.active)
        rewards, terminated, truncated = self.move(idx, actions[idx])
        full_r = np.zeros(self.num_envs)
        full_term = np.zeros(self.num_envs, dtype=bool)
        full_trunc = np.zeros(self.num_envs, dtype=bool)
        full_r[idx], full_term[idx], full_trunc[idx] = rewards, terminated, truncated
        return self.states, full_r, full_term, full_trunc, {"distance": self.dist.copy()}

    def move(
        self, idx: NDArray[np.intp], actions: NDArray[np.integer]
    ) -> tuple[FloatArray, BoolArray, BoolArray]:
        """Step only environments ``idx`` (all active) with ``actions`` ``(len(idx), 2)``; compact results."""
        if not np.all(self.active[idx]):
            raise RuntimeError("an episode in idx has ended; call reset() before stepping it")
        if np.any((actions < 0) | (actions > 2)):
            raise ValueError("actions must be in {0, 1, 2}")
        puck = self.puck[idx] + (actions - 1) * self.params.step_size
        self.puck[idx] = puck
        d1 = self._distance(puck)
        rewards = self.dist[idx] - d1
        self.dist[idx] = d1
        self.steps[idx] += 1
        terminated = d1 < self.params.reach_distance
        truncated = ~terminated & (self.steps[idx] >= self.params.max_steps)
        self.active[idx] = ~(terminated | truncated)
        return rewards, terminated, truncated
