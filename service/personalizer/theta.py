"""theta of a loop: stored sparsely, served densely from a per-process cache keyed by version.

Stored: the non-zero weights of the ``2**bits`` vector as int32 indices then float64 values (12
bytes a weight). theta starts at 0 (as Vowpal Wabbit's does) and a reward touches only the
indices of its event's features, so a loop's blob is the size of what it has seen: the learning
test's loop (4 user types x 4 actions) stores a few kilobytes where the dense vector of 18 bits is
2 MiB, and a reward writes that, not 2 MiB (measured in docs/personalizer.md).

Served: ``z = theta . phi`` gathers a few thousand entries of the dense vector; each process keeps
the dense theta of each loop with its version, so a rank reads the loop's row (version included)
and only reads and expands the blob when another process changed theta.

Learned: a reward reads and writes only the weights its event's features touch, never the dense
vector: `gather` takes their values from the blob, `patch` writes them back into it, and
`gather_state` / `patch_state` do the same for the learner's state. Each gives exactly the bytes of
its dense counterpart (`decode`, then `encode`: tests/personalizer/test_theta.py), at the cost of
a search among the stored indices where the dense form paid passes over ``2**bits`` numbers (a
copy of theta, two zeroed vectors for the state, ``flatnonzero`` of each): with them, a reward cost
16.7 ms of CPU against a rank's 4.8, without them 9.7 (bench/personalizer_reward.py, the same run;
docs/benchmarks.md). The process's dense copy is patched likewise once the transaction committed
(`ThetaCache.patch`).
"""

from __future__ import annotations

import threading

import numpy as np
from numpy.typing import NDArray

from service.rl.learner import LearnerState

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


def encode(theta: FloatArray) -> bytes:
    nonzero = np.flatnonzero(theta).astype(np.int32)
    return nonzero.tobytes() + theta[nonzero].astype(np.float64).tobytes()


def decode(blob: bytes, dimension: int) -> FloatArray:
    indices, [values] = _split(blob, 0, 1)
    theta = np.zeros(dimension)
    theta[indices] = values
    return theta


def encode_state(state: LearnerState) -> bytes:
    """A loop's learner state as theta's blob: ``[N, t, b]``, then the weights it has touched
    (int32 indices) and their scales and accumulators (float64)."""
    touched = np.flatnonzero(state.scale).astype(np.int32)
    head = np.array([state.norm_sum, state.count, state.baseline], dtype=np.float64)
    return head.tobytes() + touched.tobytes() + state.scale[touched].tobytes() + state.g2[touched].tobytes()


def decode_state(blob: bytes | None, dimension: int) -> LearnerState:
    """Invert ``encode_state`` for a vector of ``dimension`` weights (None: a fresh state)."""
    state = LearnerState.zeros(dimension)
    if not blob:
        return state
    head = np.frombuffer(blob, dtype=np.float64, count=3)
    indices, [scale, g2] = _split(blob, 24, 2)
    state.scale[indices], state.g2[indices] = scale, g2
    state.norm_sum, state.count, state.baseline = (float(v) for v in head)
    return state


def _split(blob: bytes | None, offset: int, columns: int) -> tuple[NDArray[np.int32], list[FloatArray]]:
    """The stored indices of a sparse blob (after `offset` bytes of head) and its `columns` value
    arrays (read-only views of the blob)."""
    if not blob:
        return np.zeros(0, dtype=np.int32), [np.zeros(0) for _ in range(columns)]
    n = (len(blob) - offset) // (4 + 8 * columns)
    indices = np.frombuffer(blob, dtype=np.int32, count=n, offset=offset)
    at = offset + 4 * n
    values = [np.frombuffer(blob, dtype=np.float64, count=n, offset=at + 8 * n * c) for c in range(columns)]
    return indices, values


def _find(stored: NDArray[np.int32], indices: IntArray) -> tuple[IntArray, NDArray[np.bool_]]:
    """Where each of `indices` is, or would go, among the sorted `stored`, and whether it is there."""
    at = np.searchsorted(stored, indices)
    found = at < stored.shape[0]
    found[found] = stored[at[found]] == indices[found]
    return at, found


def _gathered(blob: bytes | None, offset: int, columns: int, indices: IntArray) -> list[FloatArray]:
    stored, values = _split(blob, offset, columns)
    at, found = _find(stored, indices)
    out = [np.zeros(indices.shape[0]) for _ in range(columns)]
    for o, v in zip(out, values, strict=True):
        o[found] = v[at[found]]
    return out


def _patched(
    blob: bytes | None, offset: int, indices: IntArray, new: list[FloatArray]
) -> tuple[NDArray[np.int32], list[FloatArray]]:
    """The stored weights with those at `indices` (sorted, distinct) set to `new`, and only those
    whose first column is non-zero: what ``flatnonzero`` of the dense vector (theta, or the
    state's scales) would keep."""
    stored, values = _split(blob, offset, len(new))
    at, found = _find(stored, indices)
    columns = [v.copy() for v in values]
    for column, n in zip(columns, new, strict=True):
        column[at[found]] = n[found]
    fresh = ~found  # inserted before the stored index they precede: the order stays ascending
    merged = np.insert(stored, at[fresh], indices[fresh].astype(np.int32))
    columns = [np.insert(c, at[fresh], n[fresh]) for c, n in zip(columns, new, strict=True)]
    keep = columns[0] != 0.0
    return merged[keep], [c[keep] for c in columns]


def gather(blob: bytes | None, indices: IntArray) -> FloatArray:
    """``decode(blob, dimension)[indices]`` without the dense vector (`indices` sorted, distinct)."""
    [values] = _gathered(blob, 0, 1, indices)
    return values


def patch(blob: bytes | None, indices: IntArray, values: FloatArray) -> bytes:
    """``encode`` of ``decode(blob)`` with ``theta[indices] = values`` (`indices` sorted, distinct),
    without the dense vector."""
    merged, [kept] = _patched(blob, 0, indices, [np.asarray(values, dtype=np.float64)])
    return merged.tobytes() + kept.tobytes()


def gather_state(blob: bytes | None, indices: IntArray) -> LearnerState:
    """The state of the weights `indices` (sorted, distinct) alone, as a ``LearnerState`` of
    ``len(indices)`` weights with the stored ``N``, ``t`` and ``b``: ``decode_state`` restricted to them."""
    scale, g2 = _gathered(blob, 24, 2, indices)
    state = LearnerState(scale=scale, g2=g2)
    if blob:
        state.norm_sum, state.count, state.baseline = (float(v) for v in np.frombuffer(blob, np.float64, 3))
    return state


def patch_state(blob: bytes | None, indices: IntArray, state: LearnerState) -> bytes:
    """``encode_state`` of ``decode_state(blob)`` with the weights `indices` set to `state`'s (as
    `gather_state` gave it, then updated) and its ``N``, ``t`` and ``b``."""
    merged, [scale, g2] = _patched(blob, 24, indices, [state.scale, state.g2])
    head = np.array([state.norm_sum, state.count, state.baseline], dtype=np.float64)
    return head.tobytes() + merged.tobytes() + scale.tobytes() + g2.tobytes()


class ThetaCache:
    """The dense theta of each loop this process has used, with its version. Readers never
    mutate what they get; an update works on a copy and puts the result back after its commit."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._items: dict[str, tuple[int, int, FloatArray]] = {}

    def get(self, loop_id: str, version: int, dimension: int) -> FloatArray | None:
        with self._lock:
            item = self._items.get(loop_id)
        if item is None or item[0] != version or item[1] != dimension:
            return None
        return item[2]

    def put(self, loop_id: str, version: int, theta: FloatArray) -> None:
        with self._lock:
            current = self._items.get(loop_id)
            if current is None or current[0] <= version:
                self._items[loop_id] = (version, int(theta.shape[0]), theta)

    def patch(self, loop_id: str, base: int, version: int, indices: IntArray, values: FloatArray) -> None:
        """Version `version` is version `base` with ``theta[indices] = values``: derived from the
        cached copy when that is `base` (the copy is new: readers may hold the old one), else left
        for the next reader to decode (the cache keeps no older version than it has)."""
        with self._lock:
            current = self._items.get(loop_id)
        if current is None or current[0] != base:
            return
        theta = current[2].copy()
        theta[indices] = values
        self.put(loop_id, version, theta)

    def forget(self, loop_id: str) -> None:
        with self._lock:
            self._items.pop(loop_id, None)


CACHE = ThetaCache()
"""The process's cache (the API's rank and reward routes and a worker's default rewards share it)."""
