"""Feature maps: from an environment state to the policy's feature vector ``phi``.

* ``identity``: ``phi = x``, optionally followed by a constant bias column of ones.
* ``puck_direction``: Puck World's ``[x_puck, y_puck, x_target, y_target]`` to the direction
  towards the target, ``[dx, dy] / (sqrt(dx^2 + dy^2) + 0.1)`` with ``d = target - puck``, exactly
  as the article's source does (the ``+ 0.1``, ``PUCK_DIRECTION_EPSILON``, keeps it finite on the
  target).

Each map takes one state ``(d,)`` or a batch ``(B, d)`` and keeps that shape's batch dimension.
``make_plain_feature_map`` gives the same maps on one state as plain Python floats, for the plain
path of tiny policies (see ``service.rl.policy``); they use the same operations in the same order,
so both give the same bits (tests/rl/test_plain.py).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Literal

import numpy as np
from numpy.typing import NDArray

FeatureMapName = Literal["identity", "puck_direction"]
FeatureMap = Callable[[NDArray[np.floating]], NDArray[np.float64]]
PlainFeatureMap = Callable[[Sequence[float]], list[float]]

FEATURE_MAPS: tuple[FeatureMapName, ...] = ("identity", "puck_direction")
PUCK_DIRECTION_EPSILON = 0.1
"""Added to the distance in ``puck_direction`` (the article's value)."""
PUCK_STATE_DIM = 4


def identity(states: NDArray[np.floating]) -> NDArray[np.float64]:
    """``phi = x``."""
    return np.asarray(states, dtype=np.float64)


def identity_with_bias(states: NDArray[np.floating]) -> NDArray[np.float64]:
    """``phi = [x, 1]``."""
    x = np.asarray(states, dtype=np.float64)
    return np.concatenate([x, np.ones((*x.shape[:-1], 1))], axis=-1)


def puck_direction(states: NDArray[np.floating]) -> NDArray[np.float64]:
    """``[dx, dy] / (sqrt(dx^2 + dy^2) + 0.1)`` with ``d = target - puck``."""
    x = np.asarray(states, dtype=np.float64)
    if x.shape[-1] != PUCK_STATE_DIM:
        raise ValueError(f"puck_direction needs states [x_puck, y_puck, x_target, y_target], got {x.shape}")
    d = x[..., 2:4] - x[..., 0:2]
    mag = np.sqrt(d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1]) + PUCK_DIRECTION_EPSILON
    phi: NDArray[np.float64] = d / mag[..., None]
    return phi


def puck_direction_with_bias(states: NDArray[np.floating]) -> NDArray[np.float64]:
    """``puck_direction`` followed by a constant 1."""
    phi = puck_direction(states)
    return np.concatenate([phi, np.ones((*phi.shape[:-1], 1))], axis=-1)


def make_feature_map(name: FeatureMapName, *, bias: bool = False) -> FeatureMap:
    """The feature map called ``name``; ``bias`` appends a constant 1 column."""
    maps: dict[tuple[str, bool], FeatureMap] = {
        ("identity", False): identity,
        ("identity", True): identity_with_bias,
        ("puck_direction", False): puck_direction,
        ("puck_direction", True): puck_direction_with_bias,
    }
    try:
        return maps[(name, bias)]
    except KeyError:
        raise ValueError(f"unknown feature map {name!r}; choose one of {FEATURE_MAPS}") from None


def plain_identity(state: Sequence[float]) -> list[float]:
    """``identity`` of one state, as floats."""
    return [float(x) for x in state]


def plain_identity_with_bias(state: Sequence[float]) -> list[float]:
    """``identity_with_bias`` of one state, as floats."""
    return [*(float(x) for x in state), 1.0]


def plain_puck_direction(state: Sequence[float]) -> list[float]:
    """``puck_direction`` of one state, as floats."""
    if len(state) != PUCK_STATE_DIM:
        raise ValueError(
            f"puck_direction needs states [x_puck, y_puck, x_target, y_target], got {len(state)}"
        )
    dx, dy = state[2] - state[0], state[3] - state[1]
    mag = math.sqrt(dx * dx + dy * dy) + PUCK_DIRECTION_EPSILON
    return [dx / mag, dy / mag]


def plain_puck_direction_with_bias(state: Sequence[float]) -> list[float]:
    """``puck_direction_with_bias`` of one state, as floats."""
    return [*plain_puck_direction(state), 1.0]


def make_plain_feature_map(name: FeatureMapName, *, bias: bool = False) -> PlainFeatureMap:
    """``make_feature_map(name, bias=bias)`` for one state on plain Python floats."""
    maps: dict[tuple[str, bool], PlainFeatureMap] = {
        ("identity", False): plain_identity,
        ("identity", True): plain_identity_with_bias,
        ("puck_direction", False): plain_puck_direction,
        ("puck_direction", True): plain_puck_direction_with_bias,
    }
    try:
        return maps[(name, bias)]
    except KeyError:
        raise ValueError(f"unknown feature map {name!r}; choose one of {FEATURE_MAPS}") from None


def n_features_for(name: FeatureMapName, state_dim: int, *, bias: bool = False) -> int:
    """Length of ``phi`` that ``make_feature_map(name, bias=bias)`` gives for states of ``state_dim``."""
    if name == "identity":
        base = state_dim
    elif name == "puck_direction":
        if state_dim != PUCK_STATE_DIM:
            raise ValueError(f"puck_direction needs a state of dimension {PUCK_STATE_DIM}, got {state_dim}")
        base = 2
    else:
        raise ValueError(f"unknown feature map {name!r}; choose one of {FEATURE_MAPS}")
    return base + int(bias)
