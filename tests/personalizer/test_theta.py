"""theta.py's sparse reads and writes of a reward give exactly the bytes of the dense forms."""

from __future__ import annotations

import numpy as np
import pytest

from service.personalizer import theta as theta_store
from service.rl.learner import LearnerState

DIMENSION = 1 << 10


def _dense(rng: np.random.Generator, share: float) -> np.ndarray:
    theta = np.zeros(DIMENSION)
    where = rng.random(DIMENSION) < share
    theta[where] = rng.normal(size=int(where.sum()))
    return theta


def _touched(rng: np.random.Generator, n: int) -> np.ndarray:
    return np.unique(rng.integers(0, DIMENSION, size=n)).astype(np.int64)


@pytest.mark.parametrize("seed", range(20))
def test_gather_and_patch_of_theta_are_decode_then_encode(seed: int) -> None:
    rng = np.random.default_rng(seed)
    theta = _dense(rng, [0.0, 0.01, 0.3, 1.0][seed % 4])
    blob = theta_store.encode(theta)
    indices = _touched(rng, [0, 1, 50, 2000][seed // 5 % 4])
    assert np.array_equal(theta_store.gather(blob, indices), theta[indices])
    values = rng.normal(size=indices.shape[0])
    values[rng.random(indices.shape[0]) < 0.3] = 0.0  # weights that become 0 leave the blob
    theta[indices] = values
    assert theta_store.patch(blob, indices, values) == theta_store.encode(theta)


@pytest.mark.parametrize("seed", range(20))
def test_gather_and_patch_of_the_learner_state_are_decode_then_encode(seed: int) -> None:
    rng = np.random.default_rng(seed)
    fresh = seed % 4 == 0
    scale = np.zeros(DIMENSION) if fresh else np.abs(_dense(rng, [0.01, 0.3, 1.0][seed % 3]))
    state = LearnerState(scale=scale, g2=np.where(scale > 0, rng.random(DIMENSION), 0.0))
    if not fresh:
        state.norm_sum, state.count, state.baseline = 3.5, 7.0, -0.25
    blob = None if fresh else theta_store.encode_state(state)
    dense = theta_store.decode_state(blob, DIMENSION)
    assert dense == state
    indices = _touched(rng, [0, 1, 50, 2000][seed // 5 % 4])
    local = theta_store.gather_state(blob, indices)
    assert np.array_equal(local.scale, dense.scale[indices]) and np.array_equal(local.g2, dense.g2[indices])
    assert (local.norm_sum, local.count, local.baseline) == (dense.norm_sum, dense.count, dense.baseline)
    grown = np.maximum(local.scale, rng.random(indices.shape[0]) * (rng.random(indices.shape[0]) < 0.7))
    local.scale, local.g2 = grown, local.g2 + np.where(grown > 0, rng.random(indices.shape[0]), 0.0)
    local.norm_sum, local.count, local.baseline = 9.0, 8.0, 0.5
    dense.scale[indices], dense.g2[indices] = local.scale, local.g2
    dense.norm_sum, dense.count, dense.baseline = 9.0, 8.0, 0.5
    assert theta_store.patch_state(blob, indices, local) == theta_store.encode_state(dense)


def test_the_cache_patches_only_the_version_it_was_derived_from() -> None:
    cache = theta_store.ThetaCache()
    theta = np.zeros(8)
    cache.put("loop", 3, theta)
    cache.patch("loop", 3, 4, np.array([1, 5]), np.array([0.5, -2.0]))
    patched = cache.get("loop", 4, 8)
    assert patched is not None and patched.tolist() == [0, 0.5, 0, 0, 0, -2.0, 0, 0]
    assert theta.tolist() == [0.0] * 8  # the copy a reader holds is never changed
    cache.patch("loop", 3, 5, np.array([0]), np.array([1.0]))  # not derived from version 4: ignored
    assert cache.get("loop", 5, 8) is None and cache.get("loop", 4, 8) is patched
