"""Reading the log: each chunk checked against the policy's shape and turned into the arrays the
estimators use (features by service.rl's feature map, masks by service.rl's mask_from_indices)."""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from service.evaluation.inputs import EvaluationCancelled, EvaluationInputError, LogChunk, PolicyShape
from service.rl.features import FEATURE_MAPS, make_feature_map, n_features_for
from service.rl.policy import SoftmaxLinearPolicy, mask_from_indices

FloatArray = NDArray[np.float64]
PROBABILITY_ROUNDING = 1e-9
"""A logged probability may exceed 1 by this much (a product of floored probabilities rounds)."""


@dataclass(frozen=True)
class Rows:
    """One chunk, checked: ``x`` the reward model's features (the policy's with a constant 1
    appended), ``phi`` the policy's, ``allowed`` the masks as booleans (None: none in the chunk)."""

    n: int
    x: FloatArray
    phi: FloatArray
    actions: NDArray[np.int64]
    probability: FloatArray
    rewards: FloatArray
    allowed: NDArray[np.bool_] | None


class Ticker:
    """Cancellation before every chunk, progress after it (over both passes)."""

    def __init__(
        self,
        progress: Callable[[int, int], None] | None,
        should_stop: Callable[[], bool] | None,
        total: int | None,
    ) -> None:
        self._progress, self._should_stop = progress, should_stop
        self.total = 2 * total if total is not None else 0
        self.done = 0

    def known(self, decisions: int) -> None:
        """After pass 1: the log's size is known."""
        self.total = 2 * decisions

    def check(self) -> None:
        if self._should_stop is not None and self._should_stop():
            raise EvaluationCancelled("the evaluation was cancelled")

    def tick(self, n: int) -> None:
        self.done += n
        if self._progress is not None:
            self._progress(self.done, self.total)


class LogReader:
    """Checks chunks against one policy's shape."""

    def __init__(self, shape: PolicyShape) -> None:
        if shape.feature_map not in FEATURE_MAPS:
            raise EvaluationInputError(
                f"unknown feature map {shape.feature_map!r}; the engine knows {FEATURE_MAPS}"
            )
        try:
            self.policy = SoftmaxLinearPolicy(tuple(int(k) for k in shape.head_sizes), int(shape.n_features))
            expected = n_features_for(shape.feature_map, shape.state_size, bias=shape.bias)
        except ValueError as exc:
            raise EvaluationInputError(str(exc)) from None
        if expected != shape.n_features:
            raise EvaluationInputError(
                f"{shape.feature_map} features of {shape.state_size}-number states have {expected} columns, "
                f"not {shape.n_features}"
            )
        self.shape = shape
        # The reward model's features: the policy's map with its constant column (one map, one copy).
        self._features = make_feature_map(shape.feature_map, bias=True)

    def read(self, chunks: Iterable[LogChunk], ticker: Ticker, *, masks: bool = True) -> Iterator[Rows]:
        """The non-empty chunks, checked; cancellation before each, progress after each. Without
        ``masks`` (pass 1: the reward model does not use them) the masks are neither converted nor
        checked, and ``allowed`` is None: at 10 actions they cost 1-2 us per masked decision."""
        it = iter(chunks)
        while True:
            ticker.check()  # before pulling the next chunk: pulling it is a read of the database
            chunk = next(it, None)
            if chunk is None:
                return
            rows = self.rows(chunk, masks=masks)
            if rows.n:
                yield rows
            ticker.tick(rows.n)

    def rows(self, chunk: LogChunk, *, masks: bool = True) -> Rows:
        h, n = len(self.shape.head_sizes), len(chunk.rewards)
        states = (
            np.asarray(chunk.states, dtype=np.float64).reshape(n, -1)
            if n
            else np.zeros((0, self.shape.state_size))
        )
        actions = (
            np.asarray(chunk.actions, dtype=np.int64).reshape(n, -1) if n else np.zeros((0, h), np.int64)
        )
        probability = np.ascontiguousarray(chunk.probability, dtype=np.float64)
        rewards = np.ascontiguousarray(chunk.rewards, dtype=np.float64)
        if states.shape != (n, self.shape.state_size):
            raise EvaluationInputError(
                f"logged states must have {self.shape.state_size} numbers, got {states.shape}"
            )
        if actions.shape != (n, h) or probability.shape != (n,) or len(chunk.allowed) != n:
            raise EvaluationInputError(
                f"a chunk of {n} rewards needs {n} x {h} actions, {n} probabilities and {n} masks"
            )
        if not (np.isfinite(rewards).all() and np.isfinite(states).all()):
            raise EvaluationInputError("logged states and rewards must be finite numbers")
        if not ((probability > 0.0) & (probability <= 1.0 + PROBABILITY_ROUNDING)).all():
            raise EvaluationInputError("logged probabilities must be in (0, 1]")
        if n and ((actions < 0).any() or (actions >= np.asarray(self.shape.head_sizes)).any()):
            raise EvaluationInputError(f"logged actions out of range for head sizes {self.shape.head_sizes}")
        allowed = self._allowed(chunk, actions) if masks else None
        with np.errstate(all="ignore"):
            x = self._features(states)
        if not np.isfinite(x).all():
            raise EvaluationInputError("the features of some logged states are not finite numbers")
        phi = x if self.shape.bias else x[:, :-1]
        return Rows(n, x, phi, actions, probability, rewards, allowed)

    def _allowed(self, chunk: LogChunk, actions: NDArray[np.int64]) -> NDArray[np.bool_] | None:
        try:
            allowed = mask_from_indices(self.policy.head_sizes, chunk.allowed)
        except (ValueError, TypeError) as exc:
            raise EvaluationInputError(f"a logged mask does not fit the heads: {exc}") from None
        if allowed is None:
            return None
        rows = np.arange(actions.shape[0])
        for i, s in enumerate(self.policy.head_slices):
            if not allowed[:, s].any(axis=1).all():
                raise EvaluationInputError(f"a logged mask allows no action of head {i}")
            if not allowed[rows, s.start + actions[:, i]].all():
                raise EvaluationInputError(f"a decision logged an action of head {i} that its mask forbids")
        return allowed
