"""Softmax-linear policies over independent discrete action heads, as in the article.

``z = phi @ theta`` with ``theta`` of shape ``(n_features, sum(head_sizes))``; ``z`` is cut into one
slice per head, each slice goes through a numerically stable softmax, each head is sampled
independently by inverse CDF, and the joint probability is ``pr_a = prod_i pr_i[a_i]``.

Every method takes one state (``phi`` of shape ``(n_features,)``) or a batch (``(B, n_features)``).

Gradients (``objective``):

* ``"probability"`` (the article's, the default): ``grad pr_a = pr_a * phi^T (onehot(a) - pr)``,
  concatenated over heads;
* ``"log_probability"`` (standard REINFORCE): ``grad log pr_a = phi^T (onehot(a) - pr)``.

``derivative="finite_difference"`` computes the same quantity by the article's central difference
with ``h = 0.001``, one element of ``theta`` at a time.

Action masks and the exploration floor (both optional; without them every formula above is the
article's, to the bit). A mask ``allowed`` ``(B, n_outputs)`` says which actions of each head a
state may take: the softmax runs over the allowed ones only (the others' logits are ``-inf``, so
their probability is exactly 0 and their gradient 0). The floor ``min_probability`` mixes each
head with the uniform distribution over its ``K`` allowed actions:
``pr' = (1 - eps) pr + eps / K`` with ``eps = K * min_probability``; sampling, the probabilities
reported and the joint ``pr'_a = prod_i pr'_i[a_i]`` are those of ``pr'``, and so is the gradient:
``d pr'_i[a_i] / d z_i = (1 - eps_i) pr_i[a_i] (onehot(a_i) - pr_i)``, hence
``grad log pr'_a = sum_i c_i phi^T (onehot(a_i) - pr_i)`` with ``c_i = (1 - eps_i) pr_i[a_i] / pr'_i[a_i]``,
and ``grad pr'_a = pr'_a`` times that.

The plain path. For a tiny policy (Hello World's theta is 1 x 3) one decision is a handful of
multiplications, and numpy's fixed cost per call (a dozen calls per decision) is most of its time.
The ``plain_*`` functions at the end compute the same formulas, in the same order, on lists of
Python floats, one state at a time; tests/rl/test_plain.py checks them against the methods here.
``plain_pays`` says when to use them. bench/plain_maths.py (2 shared cores): for one state, a
decision or a reward of Hello World (1 x 3) or Puck World (2 x 6) takes 5-8x less time in plain
Python (about 7-14 us against 40-150 us); at 8 states the two are about even, and at 64 numpy takes
3-5x less. A Puck World episode by ``run_episode`` (plain) steps about 10x faster than by
``run_episodes(..., 1)`` (numpy).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import Literal

import numpy as np
from numpy.typing import NDArray

Objective = Literal["probability", "log_probability"]
Derivative = Literal["analytic", "finite_difference"]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

OBJECTIVES: tuple[Objective, ...] = ("probability", "log_probability")
DERIVATIVES: tuple[Derivative, ...] = ("analytic", "finite_difference")
GRADIENT_CHUNK = 16384
"""States per chunk when summing gradients over a large batch."""
FINITE_DIFFERENCE_STEP = 0.001
"""The article's ``h`` for the central difference ``(f(theta + h) - f(theta - h)) / 2h``."""
PLAIN_MAX_PARAMETERS = 64
"""Largest theta (features x outputs) that the plain path computes; numpy does bigger ones."""
PLAIN_MAX_STATES = 8
"""Most states of one call that the plain path computes (bench/plain_maths.py: even at 8 to 16)."""


def stable_softmax(z: NDArray[np.floating], axis: int = -1) -> FloatArray:
    """Softmax along ``axis`` that subtracts the maximum first, so large logits neither overflow nor NaN."""
    rows: FloatArray = np.moveaxis(np.asarray(z, dtype=np.float64), axis, 0)
    out: FloatArray = np.moveaxis(_softmax_rows(rows), 0, axis)
    return out


@dataclass(frozen=True)
class SoftmaxLinearPolicy:
    """A linear map from features to logits, followed by one softmax per action head."""

    head_sizes: tuple[int, ...]
    """Number of actions of each head, in order."""
    n_features: int
    """Length of the feature vector ``phi``."""

    def __post_init__(self) -> None:
        if not self.head_sizes or any(int(k) < 1 for k in self.head_sizes):
            raise ValueError(f"head_sizes must be non-empty and positive, got {self.head_sizes!r}")
        if self.n_features < 1:
            raise ValueError(f"n_features must be positive, got {self.n_features}")

    @property
    def n_heads(self) -> int:
        return len(self.head_sizes)

    @property
    def n_outputs(self) -> int:
        """Number of columns of ``theta``: the sum of the head sizes."""
        return sum(self.head_sizes)

    @property
    def theta_shape(self) -> tuple[int, int]:
        return (self.n_features, self.n_outputs)

    @cached_property
    def head_slices(self) -> tuple[slice, ...]:
        """The columns of ``theta`` (and of ``z``) that belong to each head (worked out once: a
        batch decision asks for them several times, and numpy's cumsum costs microseconds)."""
        bounds = np.cumsum((0, *self.head_sizes))
        return tuple(slice(int(a), int(b)) for a, b in itertools.pairwise(bounds))

    def zeros(self) -> FloatArray:
        return np.zeros(self.theta_shape)

    # -- forward ---------------------------------------------------------------------------------
    # Internally a batch is laid out transposed, one row per output and one column per state: heads
    # are short (3 actions), and numpy is several times faster on a few long rows than on many short
    # ones. The public methods return the documented (B, k) shapes.

    def logits(self, theta: FloatArray, phi: FloatArray) -> FloatArray:
        """``z = phi @ theta``: shape ``(n_outputs,)`` or ``(B, n_outputs)``."""
        self._check(theta, phi)
        z: FloatArray = np.asarray(phi, dtype=np.float64) @ theta
        return z

    def _probabilities_t(
        self, theta: FloatArray, phi: FloatArray, allowed: BoolArray | None = None
    ) -> list[FloatArray]:
        """Per head, ``(k_i, B)`` probabilities of a batch ``phi`` ``(B, n_features)``; with a mask
        ``allowed`` ``(B, n_outputs)``, the softmax of each head over its allowed actions only."""
        self._check(theta, phi)
        return self._softmax_t(theta.T @ np.asarray(phi, dtype=np.float64).T, allowed)

    def _softmax_t(self, z_t: FloatArray, allowed: BoolArray | None) -> list[FloatArray]:
        """Per head, the softmax ``(k_i, B)`` of transposed logits ``z_t`` ``(n_outputs, B)``."""
        if allowed is not None:
            z_t = np.where(self._check_allowed(allowed, z_t.shape[1]).T, z_t, -np.inf)
        return [_softmax_rows(z_t[s]) for s in self.head_slices]

    def _explored_t(
        self, prs_t: list[FloatArray], allowed: BoolArray | None, min_probability: float
    ) -> list[FloatArray]:
        """``pr' = (1 - eps) pr + eps / K`` per head over its ``K`` allowed actions, ``eps = K * floor``."""
        if min_probability == 0.0:
            return prs_t
        out = []
        for pr, s in zip(prs_t, self.head_slices, strict=True):
            if allowed is None:
                k = float(pr.shape[0])
                out.append((1.0 - k * min_probability) * pr + min_probability)
            else:
                ok = allowed[:, s].T  # (k_i, B)
                k_b = ok.sum(axis=0)
                out.append(np.where(ok, (1.0 - k_b * min_probability) * pr + min_probability, 0.0))
        return out

    def probabilities(
        self, theta: FloatArray, phi: FloatArray, allowed: BoolArray | None = None
    ) -> list[FloatArray]:
        """One probability vector per head: each ``(k_i,)`` for one state, ``(B, k_i)`` for a batch
        (with a mask ``allowed`` ``(B, n_outputs)``, of the softmax over the allowed actions)."""
        one = np.ndim(phi) == 1
        mask = None if allowed is None else np.atleast_2d(allowed)
        prs_t = self._probabilities_t(theta, np.atleast_2d(phi), mask)
        return [pr[:, 0].copy() if one else pr.T for pr in prs_t]

    def sample(
        self, theta: FloatArray, phi: FloatArray, rng: np.random.Generator, greedy: bool = False
    ) -> IntArray:
        """Sample each head by inverse CDF: ``(n_heads,)`` or ``(B, n_heads)``.

        Draws one ``rng.random()`` per head per state, states in order and heads in order within a
        state, so a batch of one consumes the stream exactly as one state does. ``greedy`` takes the
        most probable action of each head and draws nothing.
        """
        one = np.ndim(phi) == 1
        prs_t = self._probabilities_t(theta, np.atleast_2d(phi))
        if greedy:
            actions = _argmax_rows(prs_t)
        else:
            actions = _inverse_cdf_rows(prs_t, rng.random((prs_t[0].shape[1], self.n_heads)))
        return actions[0] if one else actions

    def decide(
        self,
        theta: FloatArray,
        phi: FloatArray,
        rng: np.random.Generator,
        greedy: NDArray[np.bool_],
        allowed: BoolArray | None = None,
        min_probability: float = 0.0,
    ) -> tuple[list[FloatArray], IntArray, FloatArray]:
        """Probabilities per head ``(B, k_i)``, actions ``(B, n_heads)`` and ``pr_a`` ``(B,)`` of a batch.

        Draws ``rng.random((B, n_heads))`` as ``sample`` does, for every state: a state of ``greedy``
        (``(B,)``) takes the most probable action of each head instead of its draws, so whether one
        state is greedy changes no other state's action. With a mask and a floor (see the module),
        everything is of the masked, floored distribution, and a disallowed action is never taken.
        """
        prs_t = self._probabilities_t(theta, phi, allowed)
        return self._decide_t(
            prs_t, rng.random((prs_t[0].shape[1], self.n_heads)), greedy, allowed, min_probability
        )

    def decide_logits(
        self,
        z: FloatArray,
        draws: FloatArray,
        greedy: NDArray[np.bool_],
        allowed: BoolArray | None = None,
        min_probability: float = 0.0,
    ) -> tuple[list[FloatArray], IntArray, FloatArray]:
        """``decide`` from the logits ``z`` ``(B, n_outputs)`` themselves, with the uniform draws
        ``(B, n_heads)`` given: for callers whose logits are not ``phi @ theta`` of one theta (a
        batch of rank-and-reward requests, service/rl/ranking.py) and whose draws come from one
        generator per state."""
        prs_t = self._softmax_t(np.asarray(z, dtype=np.float64).T, allowed)
        return self._decide_t(prs_t, draws, greedy, allowed, min_probability)

    def distributions_logits(
        self, z: FloatArray, allowed: BoolArray | None = None, min_probability: float = 0.0
    ) -> list[FloatArray]:
        """``decide_logits``' probabilities alone, per head ``(B, k_i)``: no draws, no actions (for
        callers that only score, as offline evaluation does a million logged events)."""
        prs_t = self._softmax_t(np.asarray(z, dtype=np.float64).T, allowed)
        return [pr.T for pr in self._explored_t(prs_t, allowed, min_probability)]

    def _decide_t(
        self,
        prs_t: list[FloatArray],
        draws: FloatArray,
        greedy: NDArray[np.bool_],
        allowed: BoolArray | None,
        min_probability: float,
    ) -> tuple[list[FloatArray], IntArray, FloatArray]:
        prs_t = self._explored_t(prs_t, allowed, min_probability)
        actions = _inverse_cdf_rows(prs_t, draws)
        if allowed is not None:
            actions = _last_possible(prs_t, actions)
        greedy = np.asarray(greedy, dtype=np.bool_)
        if greedy.any():
            actions = np.where(greedy[:, None], _argmax_rows(prs_t), actions)
        return [pr.T for pr in prs_t], actions, _joint_probability_rows(prs_t, actions)

    def distributions(
        self,
        theta: FloatArray,
        phi: FloatArray,
        allowed: BoolArray | None = None,
        min_probability: float = 0.0,
        greedy: bool = False,
    ) -> list[FloatArray]:
        """Per head, the distribution ``(B, k_i)`` a decision of a batch ``phi`` is drawn from: the
        softmax over the allowed actions, then the floor (``decide``'s probabilities). ``greedy``:
        all mass on the action a greedy decision takes (the most probable allowed one, the first
        of equal maxima), then the floor, which makes it epsilon-greedy."""
        mask = None if allowed is None else np.atleast_2d(allowed)
        prs_t = self._probabilities_t(theta, np.atleast_2d(phi), mask)
        if greedy:
            argmax = _argmax_rows(prs_t)
            prs_t = [
                (np.arange(pr.shape[0])[:, None] == argmax[:, i]).astype(np.float64)
                for i, pr in enumerate(prs_t)
            ]
        return [pr.T for pr in self._explored_t(prs_t, mask, min_probability)]

    def pr_a(
        self,
        theta: FloatArray,
        phi: FloatArray,
        actions: NDArray[np.integer],
        allowed: BoolArray | None = None,
        min_probability: float = 0.0,
    ) -> float | FloatArray:
        """Joint probability ``prod_i pr_i[a_i]`` (of ``pr'`` with a mask or a floor): a float for
        one state, ``(B,)`` for a batch."""
        one = np.ndim(phi) == 1
        phi2 = np.atleast_2d(phi)
        a = self._check_actions(actions, phi2.shape[:1] if not one else ())
        mask = None if allowed is None else np.atleast_2d(allowed)
        prs_t = self._explored_t(self._probabilities_t(theta, phi2, mask), mask, min_probability)
        joint = _joint_probability_rows(prs_t, a.reshape(-1, self.n_heads))
        return float(joint[0]) if one else joint

    # -- gradients -------------------------------------------------------------------------------

    def gradient(
        self,
        theta: FloatArray,
        phi: FloatArray,
        actions: NDArray[np.integer],
        objective: Objective = "probability",
        derivative: Derivative = "analytic",
        allowed: BoolArray | None = None,
        min_probability: float = 0.0,
    ) -> FloatArray:
        """``grad_theta pr_a`` (or ``log pr_a``): ``(n_features, n_outputs)``, or ``(B, ...)`` for a batch."""
        _check_options(objective, derivative)
        if derivative == "finite_difference":
            return self._finite_difference(theta, phi, actions, objective, allowed, min_probability)
        phi = np.asarray(phi, dtype=np.float64)
        dz = self.logit_gradient(theta, phi, actions, objective, allowed, min_probability)
        grad: FloatArray = phi[..., :, None] * dz[..., None, :]  # phi^T dz, per state
        return grad

    def logit_gradient(
        self,
        theta: FloatArray,
        phi: FloatArray,
        actions: NDArray[np.integer],
        objective: Objective = "probability",
        allowed: BoolArray | None = None,
        min_probability: float = 0.0,
    ) -> FloatArray:
        """The objective's gradient with respect to ``z``; ``grad_theta = phi^T`` times this."""
        one = np.ndim(phi) == 1
        phi2 = np.atleast_2d(phi)
        a = self._check_actions(actions, phi2.shape[:1] if not one else ())
        mask = None if allowed is None else np.atleast_2d(allowed)
        a2 = a.reshape(-1, self.n_heads)
        dz_t = self._logit_gradient_t(theta, phi2, a2, objective, mask, min_probability)
        return dz_t[:, 0].copy() if one else dz_t.T

    def _logit_gradient_t(
        self,
        theta: FloatArray,
        phi: FloatArray,
        actions: IntArray,
        objective: Objective,
        allowed: BoolArray | None = None,
        min_probability: float = 0.0,
    ) -> FloatArray:
        prs_t = self._probabilities_t(theta, phi, allowed)
        explored_t = self._explored_t(prs_t, allowed, min_probability)
        columns = np.arange(actions.shape[0])
        # d log pr_a / d z = onehot(a) - pr, head by head (times c_i with a floor: see the module)
        dz_t = np.empty((self.n_outputs, actions.shape[0]))
        for i, (pr, s) in enumerate(zip(prs_t, self.head_slices, strict=True)):
            a_i = actions[:, i]
            for j in range(pr.shape[0]):
                np.subtract(a_i == j, pr[j], out=dz_t[s.start + j])
            if explored_t is not prs_t:
                picked, explored = pr[a_i, columns], explored_t[i][a_i, columns]
                dz_t[s] *= self._floor_factor(picked, explored, allowed, s, min_probability, pr.shape[0])
        if objective == "probability":
            dz_t *= _joint_probability_rows(explored_t, actions)  # grad pr_a = pr_a * grad log pr_a
        return dz_t

    @staticmethod
    def _floor_factor(
        picked: FloatArray, explored: FloatArray, allowed: BoolArray | None, head: slice,
        min_probability: float, k: int,
    ) -> FloatArray:  # fmt: skip
        """``c = (1 - eps) pr[a] / pr'[a]``, ``eps = K * min_probability`` (K allowed actions)."""
        k_b = float(k) if allowed is None else allowed[:, head].sum(axis=1)
        factor: FloatArray = (1.0 - k_b * min_probability) * picked / explored
        return factor

    def weighted_gradient_sum(
        self,
        theta: FloatArray,
        phi: FloatArray,
        actions: NDArray[np.integer],
        weights: FloatArray,
        objective: Objective = "probability",
        derivative: Derivative = "analytic",
        allowed: BoolArray | None = None,
        min_probability: float = 0.0,
    ) -> FloatArray:
        """``sum_t w_t grad_t`` over a batch, ``(n_features, n_outputs)``, without a ``(B, F, O)`` tensor."""
        _check_options(objective, derivative)
        phi = np.atleast_2d(np.asarray(phi, dtype=np.float64))
        weights = np.asarray(weights, dtype=np.float64).reshape(-1)
        actions = self._check_actions(np.asarray(actions).reshape(phi.shape[0], self.n_heads), phi.shape[:1])
        if derivative == "finite_difference":
            grads = self._finite_difference(theta, phi, actions, objective, allowed, min_probability)
            total: FloatArray = np.einsum("t,tfo->fo", weights, grads)
            return total
        total = np.zeros(self.theta_shape)
        for lo in range(0, phi.shape[0], GRADIENT_CHUNK):  # chunks keep the temporaries in cache
            hi = lo + GRADIENT_CHUNK
            mask = None if allowed is None else allowed[lo:hi]
            dz_t = self._logit_gradient_t(theta, phi[lo:hi], actions[lo:hi], objective, mask, min_probability)
            total += (phi[lo:hi].T * weights[lo:hi]) @ dz_t.T
        return total

    def _finite_difference(
        self,
        theta: FloatArray,
        phi: FloatArray,
        actions: NDArray[np.integer],
        objective: Objective,
        allowed: BoolArray | None = None,
        min_probability: float = 0.0,
    ) -> FloatArray:
        h = FINITE_DIFFERENCE_STEP

        def f(t: FloatArray) -> FloatArray:
            pr = np.asarray(self.pr_a(t, phi, actions, allowed, min_probability), dtype=np.float64)
            return np.log(pr) if objective == "log_probability" else pr

        batch_shape = np.shape(np.asarray(phi))[:-1]
        grad = np.zeros((*batch_shape, *self.theta_shape))
        for r in range(self.n_features):
            for c in range(self.n_outputs):
                plus, minus = theta.copy(), theta.copy()
                plus[r, c] += h
                minus[r, c] -= h
                grad[..., r, c] = (f(plus) - f(minus)) / (2 * h)
        return grad

    # -- validation ------------------------------------------------------------------------------

    def _check(self, theta: FloatArray, phi: FloatArray) -> None:
        if np.shape(theta) != self.theta_shape:
            raise ValueError(f"theta must have shape {self.theta_shape}, got {np.shape(theta)}")
        shape = np.shape(phi)
        if len(shape) not in (1, 2) or shape[-1] != self.n_features:
            expected = f"({self.n_features},) or (B, {self.n_features})"
            raise ValueError(f"phi must have shape {expected}, got {shape}")

    def _check_allowed(self, allowed: BoolArray, batch: int) -> BoolArray:
        mask = np.asarray(allowed, dtype=np.bool_)
        if mask.shape != (batch, self.n_outputs):
            raise ValueError(f"allowed must have shape {(batch, self.n_outputs)}, got {mask.shape}")
        if not all(mask[:, s].any(axis=1).all() for s in self.head_slices):
            raise ValueError("every head must allow at least one action")
        return mask

    def _check_actions(self, actions: NDArray[np.integer], batch_shape: tuple[int, ...]) -> IntArray:
        a = np.asarray(actions, dtype=np.int64)
        if a.shape != (*batch_shape, self.n_heads):
            raise ValueError(f"actions must have shape {(*batch_shape, self.n_heads)}, got {a.shape}")
        if np.any(a < 0) or np.any(a >= np.asarray(self.head_sizes)):
            raise ValueError(f"action index out of range for head sizes {self.head_sizes}")
        return a


def _softmax_rows(z: FloatArray) -> FloatArray:
    """Stable softmax down the rows of ``z`` ``(k, ...)``: one probability vector per column.

    Row by row: numpy reduces a short axis slowly, and heads are short (3 actions)."""
    m = z[0]
    for j in range(1, z.shape[0]):
        m = np.maximum(m, z[j])
    e = np.exp(z - m)
    total = e[0]
    for j in range(1, z.shape[0]):
        total = total + e[j]
    out: FloatArray = e / total
    return out


def _inverse_cdf_rows(prs_t: list[FloatArray], u: FloatArray) -> IntArray:
    """Head ``i`` takes the first action whose cumulative probability exceeds ``u[:, i]``."""
    index = np.zeros(u.shape, dtype=np.int64)
    for i, pr in enumerate(prs_t):
        ui = u[:, i]
        cdf = pr[0]
        count = (cdf <= ui).astype(np.int64)
        for j in range(1, pr.shape[0] - 1):  # the last action takes what is left, rounding included
            cdf = cdf + pr[j]
            count += cdf <= ui
        index[:, i] = count
    return index


def _argmax_rows(prs_t: list[FloatArray]) -> IntArray:
    """Each head's most probable action (the first of equal maxima), ``(B, n_heads)``."""
    return np.stack([np.argmax(pr, axis=0) for pr in prs_t], axis=-1).astype(np.int64)


def inverse_cdf(prs: list[FloatArray], u: FloatArray) -> IntArray:
    """Inverse-CDF sampling of probabilities ``(B, k_i)`` per head with uniforms ``u`` ``(B, n_heads)``."""
    return _inverse_cdf_rows([np.asarray(p).T for p in prs], u)


def _last_possible(prs_t: list[FloatArray], actions: IntArray) -> IntArray:
    """Inverse CDF gives the last action what rounding leaves; where that one has probability 0
    (masked), the last action that has any takes it instead."""
    columns = np.arange(actions.shape[0])
    for i, pr in enumerate(prs_t):
        impossible = pr[actions[:, i], columns] == 0.0
        if impossible.any():
            last = pr.shape[0] - 1 - np.argmax(pr[::-1] > 0.0, axis=0)
            actions[:, i] = np.where(impossible, last, actions[:, i])
    return actions


def _joint_probability_rows(prs_t: list[FloatArray], actions: IntArray) -> FloatArray:
    columns = np.arange(actions.shape[0])
    joint = prs_t[0][actions[:, 0], columns]
    for i in range(1, len(prs_t)):
        joint = joint * prs_t[i][actions[:, i], columns]
    return joint


def joint_probability(prs: Sequence[FloatArray], actions: NDArray[np.integer]) -> FloatArray:
    """``pr_a = prod_i pr_i[a_i]`` of a batch: per-head probabilities ``(B, k_i)`` (as
    ``distributions`` returns them) and actions ``(B, n_heads)``."""
    return _joint_probability_rows([np.asarray(p).T for p in prs], np.asarray(actions, dtype=np.int64))


def mask_from_indices(
    head_sizes: Sequence[int], masks: Sequence[Sequence[Sequence[int]] | None]
) -> BoolArray | None:
    """Stored masks (per decision, the allowed action indices of each head; None: all allowed) as
    the ``allowed`` booleans ``(B, sum(head_sizes))`` the methods take; None if no decision has one.
    ValueError if a mask has another number of heads or an index out of its head's range."""
    if masks.count(None) == len(masks):  # the common case, at C speed
        return None
    rows = [b for b, m in enumerate(masks) if m is not None]
    masked = [m for m in masks if m is not None]
    if not masked:
        return None
    if any(len(m) != len(head_sizes) for m in masked):
        raise ValueError(f"every mask must list the allowed actions of {len(head_sizes)} heads")
    row_index = np.asarray(rows, dtype=np.int64)
    out = np.ones((len(masks), sum(head_sizes)), dtype=np.bool_)
    out[row_index] = False
    lo = 0
    for i, k in enumerate(head_sizes):
        # one flat array per head, built at C speed: masks can be on every one of 10^6 decisions
        counts = np.fromiter((len(m[i]) for m in masked), dtype=np.int64, count=len(masked))
        columns = np.fromiter(itertools.chain.from_iterable(m[i] for m in masked), dtype=np.int64)
        if columns.size and (columns.min() < 0 or columns.max() >= k):
            raise ValueError(f"a mask of head {i} names an action outside 0..{k - 1}")
        out[np.repeat(row_index, counts), lo + columns] = True
        lo += k
    return out


def _check_options(objective: str, derivative: str) -> None:
    if objective not in OBJECTIVES:
        raise ValueError(f"objective must be one of {OBJECTIVES}, got {objective!r}")
    if derivative not in DERIVATIVES:
        raise ValueError(f"derivative must be one of {DERIVATIVES}, got {derivative!r}")


# -- the same formulas on plain Python floats, one state at a time ---------------------------------

PlainTheta = list[list[float]]
"""theta as rows of floats (``theta.tolist()``): ``n_features`` rows of ``n_outputs``."""


def plain_pays(n_parameters: int, n_states: int) -> bool:
    """Whether the plain path beats numpy for ``n_states`` states of a theta of ``n_parameters``."""
    return n_parameters <= PLAIN_MAX_PARAMETERS and n_states <= PLAIN_MAX_STATES


def plain_logits(theta: PlainTheta, phi: Sequence[float]) -> list[float]:
    """``z = phi @ theta`` of one state, summed over features in order."""
    z = [phi[0] * t for t in theta[0]]
    for p, row in zip(phi[1:], theta[1:], strict=True):
        z = [v + p * t for v, t in zip(z, row)]  # noqa: B905 - rows of one theta have one length
    return z


def plain_probabilities(
    z: Sequence[float], head_sizes: Sequence[int], exp: Callable[[float], float] = math.exp
) -> list[list[float]]:
    """One stable softmax per head's slice of ``z``, as ``_softmax_rows`` computes it. (``exp`` is
    bound as a default for speed: this runs once per step of every single-episode rollout.)"""
    prs = []
    lo = 0
    for k in head_sizes:
        hi = lo + k
        head = z[lo:hi]
        m = max(head)
        e = [exp(v - m) for v in head]
        total = sum(e)  # left to right from e[0] (0 + e[0] is exact), as _softmax_rows
        prs.append([v / total for v in e])
        lo = hi
    return prs


def plain_inverse_cdf(pr: Sequence[float], u: float) -> int:
    """The first action whose cumulative probability exceeds ``u`` (the last takes what is left),
    with the cumulative sums of ``_inverse_cdf_rows``."""
    last = len(pr) - 1
    cdf = 0.0
    for i in range(last):
        cdf += pr[i]
        if u < cdf:
            return i
    return last


def plain_argmax(pr: Sequence[float]) -> int:
    """The most probable action, the first of equal maxima as ``np.argmax``."""
    return max(range(len(pr)), key=pr.__getitem__)


def plain_pr_a(prs: Sequence[Sequence[float]], actions: Sequence[int]) -> float:
    """``pr_a = prod_i pr_i[a_i]``."""
    pr_a = prs[0][actions[0]]
    for pr, a in zip(prs[1:], actions[1:], strict=True):
        pr_a *= pr[a]
    return pr_a


def plain_weighted_gradient_sum(
    theta: PlainTheta,
    phis: Sequence[Sequence[float]],
    actions: Sequence[Sequence[int]],
    weights: Sequence[float],
    head_sizes: Sequence[int],
    objective: Objective = "probability",
) -> PlainTheta:
    """``weighted_gradient_sum`` (analytic): ``sum_t w_t grad_t`` with ``grad = phi^T dz``,
    ``dz = onehot(a) - pr`` per head, times ``pr_a`` for the ``probability`` objective."""
    _check_options(objective, "analytic")
    total = [[0.0] * len(theta[0]) for _ in theta]
    for phi, a, w in zip(phis, actions, weights, strict=True):
        prs = plain_probabilities(plain_logits(theta, phi), head_sizes)
        dz: list[float] = []
        for pr, a_i in zip(prs, a, strict=True):
            dz.extend((1.0 if j == a_i else 0.0) - p for j, p in enumerate(pr))
        if objective == "probability":
            pr_a = plain_pr_a(prs, a)
            dz = [v * pr_a for v in dz]
        for p, row in zip(phi, total, strict=True):
            for j, v in enumerate(dz):
                row[j] += w * (p * v)
    return total


def plain_finite(values: Sequence[float]) -> bool:
    return all(math.isfinite(v) for v in values)
