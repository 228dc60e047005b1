"""theta of a loop: stored sparsely, served densely from a per-process cache keyed by version.

Stored: the non-zero weights of the ``2**bits`` vector as int32 indices then float64 values (12
bytes a weight). theta starts at 0 (as Vowpal Wabbit's does) and a reward touches only the
indices of its event's features, so a loop's blob is the size of what it has seen: the learning
test's loop (4 user types x 4 actions) stores a few kilobytes where the dense vector of 18 bits is
2 MiB, and a reward writes that, not 2 MiB (measured in docs/personalizer.md).

Served: ``z = theta . phi`` gathers a few thousand entries of the dense vector; each process keeps
the dense theta of each loop with its version, so a rank reads the loop's row (version included)
and only reads and expands the blob when another process changed theta.
"""

from __future__ import annotations

import threading

import numpy as np
from numpy.typing import NDArray

from service.rl.learner import LearnerState

FloatArray = NDArray[np.float64]


def encode(theta: FloatArray) -> bytes:
    nonzero = np.flatnonzero(theta).astype(np.int32)
    return nonzero.tobytes() + theta[nonzero].astype(np.float64).tobytes()


def decode(blob: bytes, dimension: int) -> FloatArray:
    n = len(blob) // 12
    indices = np.frombuffer(blob, dtype=np.int32, count=n)
    values = np.frombuffer(blob, dtype=np.float64, count=n, offset=4 * n)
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
    n = (len(blob) - 24) // 20
    indices = np.frombuffer(blob, dtype=np.int32, count=n, offset=24)
    state.scale[indices] = np.frombuffer(blob, dtype=np.float64, count=n, offset=24 + 4 * n)
    state.g2[indices] = np.frombuffer(blob, dtype=np.float64, count=n, offset=24 + 12 * n)
    state.norm_sum, state.count, state.baseline = (float(v) for v in head)
    return state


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

    def forget(self, loop_id: str) -> None:
        with self._lock:
            self._items.pop(loop_id, None)


CACHE = ThetaCache()
"""The process's cache (the API's rank and reward routes and a worker's default rewards share it)."""
