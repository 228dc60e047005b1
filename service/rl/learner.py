"""Learners that need no tuning: scale-free normalised adaptive steps and exploration that cannot collapse.

Three learners share one policy, the article's softmax-linear one (``z = phi @ theta``, a softmax per
head, ``pr'`` with the floor; service/rl/policy.py). They differ in how a reward moves theta:

* ``"article"``: the article's rule, ``theta += alpha R grad pr_a`` (with the policy's own baseline,
  floor and reward-model options); it lives in service/rl/reinforce.py and service/policies/domain.py
  and is not computed here. It is scale-dependent: multiply a feature by 1,000 and alpha must shrink
  by 10^6 (docs/engine.md).
* ``"softmax_regression"`` (the recommended default, chosen by bench/learning.py): theta is a reward
  model at a temperature. ``qhat(x, a) = sum_i phi . W[:, s_i + a_i]`` (one linear predictor per
  action of each head, summed over heads) with ``W = theta / lambda``, so the policy is
  ``pr_i = softmax(lambda q_i)``, VW's ``--softmax --lambda``. It is the entropy-regularised greedy
  policy of the model: ``softmax(lambda q)`` maximises ``pr . q + H(pr) / lambda``, so it cannot go
  greedy: two actions' odds are ``exp(lambda (q_a - q_b))``, finite while the model's gap is, and an
  action the model knows nothing of keeps the odds its prediction (0 at the start) gives it. Each
  reward fits ``W`` by squared loss on the taken action's columns, with the normalised adaptive step
  below and VW's invariant (importance-aware) form, so a step never overshoots its target.
* ``"policy_gradient"``: REINFORCE with a running-mean baseline,
  ``theta += step (R - b) grad log pr'_a``, with the normalised adaptive step below, and the floor
  ``epsilon`` so that it cannot go greedy.

Exploration. Every learner here mixes each head with the uniform distribution: ``pr' = (1 - eps) pr
+ eps / K`` with ``eps = epsilon K / K_max`` (``min_probability = epsilon / K_max``, ``K_max`` the
largest head), and every probability logged is that of ``pr'``, the distribution sampled from.

The normalised adaptive step (Ross, Mineiro & Langford 2013; Vowpal Wabbit's default ``--adaptive
--normalized``, gd.cc). Each weight ``i`` keeps ``s_i``, the largest ``|x_i|`` it has seen, and
``G_i``, the sum of its squared gradients; the learner keeps ``N``, the sum over examples of
``sum_i x_i^2 / s_i^2``, and ``t``, the number of examples. For one example, over the weights it
touches (``x_i != 0``), in this order:

1. ``s_i <- max(s_i, |x_i|)``; a weight whose scale grew from ``s`` to ``|x_i|`` is first multiplied
   by ``s / |x_i|`` (VW's rescale: the weight was learned for smaller inputs);
2. ``N <- N + sum_i x_i^2 / s_i^2``, ``t <- t + 1``;
3. ``G_i <- G_i + g_i^2`` with ``g_i = d x_i`` the gradient (``d`` the loss's derivative with respect
   to the prediction or logit the weight feeds);
4. ``w_i <- w_i - eta sqrt(t / N) g_i / (sqrt(G_i) s_i)`` (ascent for the policy gradient).

Multiply feature ``f`` by ``c``: ``s`` and ``sqrt(G)`` of its weights grow by ``c``, ``g`` by ``c``,
so the step on ``w`` shrinks by ``c`` and ``w x`` is the same: every prediction, logit and decision is
unchanged (up to rounding; tests/rl/test_learner.py checks it). ``N`` and ``t`` do not change. The same
holds for the scale of the rewards (``g / sqrt(G)`` does not depend on it).

The invariant form (squared loss only): the step moves the prediction by ``-d k`` with
``k = eta sqrt(t / N) sum_i x_i^2 / (sqrt(G_i) s_i)``; VW's importance-invariant update replaces the
factor ``k`` by ``1 - exp(-k)``, the limit of infinitely many small steps, so the prediction moves
towards its target and never past it, whatever ``eta``.

Batches apply their examples one at a time, in order, each against the theta its predecessors left.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from service.rl.policy import SoftmaxLinearPolicy

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

LearnerKind = Literal["article", "softmax_regression", "policy_gradient"]
LEARNER_KINDS: tuple[LearnerKind, ...] = ("article", "softmax_regression", "policy_gradient")
NORMALIZED_KINDS: tuple[LearnerKind, ...] = ("softmax_regression", "policy_gradient")
STATE_FORMAT = "service.rl.learner/1"
"""The layout of ``LearnerState.to_bytes`` (stored with theta; a new layout gets a new name)."""


@dataclass(frozen=True)
class LearnerSettings:
    """How rewards move theta; the defaults are the recommended learner (bench/learning.py)."""

    kind: LearnerKind = "softmax_regression"
    """``article`` (the article's rule), ``softmax_regression`` or ``policy_gradient`` (see the module)."""
    learning_rate: float = 0.5
    """eta of the normalised adaptive step (VW's default ``-l 0.5``); unused by ``article``."""
    temperature: float = 10.0
    """``softmax_regression``: lambda; the logits are lambda times the predicted rewards (``--lambda``)."""
    epsilon: float = 0.05
    """Uniform mixing of the largest head (VW's default ``--epsilon``); each action gets at least
    ``epsilon / K_max``. Unused by ``article`` (whose floor is the policy's ``min_probability``)."""
    baseline_rate: float = 0.1
    """``policy_gradient``: beta of the running-mean baseline ``b <- b + beta (R - b)``."""

    def __post_init__(self) -> None:
        if self.kind not in LEARNER_KINDS:
            raise ValueError(f"kind must be one of {LEARNER_KINDS}, got {self.kind!r}")
        for name, value, low, high in (
            ("learning_rate", self.learning_rate, 0.0, 1e6),
            ("temperature", self.temperature, 0.0, 1e6),
            ("baseline_rate", self.baseline_rate, 0.0, 1.0),
        ):
            if not (math.isfinite(value) and low < value <= high):
                raise ValueError(f"{name} must be in ({low:g}, {high:g}], got {value!r}")
        if not (math.isfinite(self.epsilon) and 0.0 <= self.epsilon <= 1.0):
            raise ValueError(f"epsilon must be in [0, 1], got {self.epsilon!r}")

    @property
    def normalized(self) -> bool:
        """Whether this learner's steps are the scale-free ones of this module."""
        return self.kind in NORMALIZED_KINDS

    def min_probability(self, head_sizes: Sequence[int]) -> float:
        """The floor of every action, ``epsilon / K_max``: 0 for ``article`` (its floor is the policy's)."""
        return self.epsilon / max(head_sizes) if self.normalized else 0.0


@dataclass(eq=False)
class LearnerState:
    """The normalised adaptive step's state over ``n`` weights (theta flattened in C order)."""

    scale: FloatArray
    """``s_i``: the largest ``|x_i|`` weight ``i`` has seen (0: never touched)."""
    g2: FloatArray
    """``G_i``: the sum of weight ``i``'s squared gradients."""
    norm_sum: float = 0.0
    """``N``: the sum over examples of ``sum_i x_i^2 / s_i^2``."""
    count: float = 0.0
    """``t``: the examples seen."""
    baseline: float = 0.0
    """``b`` of ``policy_gradient``'s running mean."""

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, LearnerState):
            return NotImplemented
        return (
            np.array_equal(self.scale, other.scale)
            and np.array_equal(self.g2, other.g2)
            and (self.norm_sum, self.count, self.baseline) == (other.norm_sum, other.count, other.baseline)
        )

    __hash__ = None  # type: ignore[assignment]  # mutable

    @classmethod
    def zeros(cls, n: int) -> LearnerState:
        return cls(scale=np.zeros(n), g2=np.zeros(n))

    @property
    def size(self) -> int:
        return int(self.scale.shape[0])

    def copy(self) -> LearnerState:
        return LearnerState(self.scale.copy(), self.g2.copy(), self.norm_sum, self.count, self.baseline)

    def to_dict(self) -> dict[str, Any]:
        """JSON form (floats round-trip exactly), as GET .../theta exports it."""
        return {
            "format": STATE_FORMAT,
            "scale": self.scale.tolist(),
            "g2": self.g2.tolist(),
            "norm_sum": self.norm_sum,
            "count": self.count,
            "baseline": self.baseline,
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any], n: int) -> LearnerState:
        """Invert ``to_dict``; ValueError for another format, length or a value out of range."""
        if data.get("format", STATE_FORMAT) != STATE_FORMAT:
            raise ValueError(f"learner state format {data.get('format')!r} is not {STATE_FORMAT!r}")
        try:
            scale = np.asarray(data["scale"], dtype=np.float64).reshape(-1)
            g2 = np.asarray(data["g2"], dtype=np.float64).reshape(-1)
            state = cls(
                scale, g2, float(data["norm_sum"]), float(data["count"]), float(data.get("baseline", 0.0))
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"learner state needs scale, g2, norm_sum and count: {exc}") from None
        state.check(n)
        return state

    def check(self, n: int) -> None:
        if self.scale.shape != (n,) or self.g2.shape != (n,):
            raise ValueError(f"learner state must have {n} scales and {n} accumulators (one per weight)")
        values = np.concatenate([self.scale, self.g2, [self.norm_sum, self.count, self.baseline]])
        if not np.all(np.isfinite(values)):
            raise ValueError("learner state must be finite")
        if np.any(self.scale < 0) or np.any(self.g2 < 0) or self.norm_sum < 0 or self.count < 0:
            raise ValueError("learner state's scales, accumulators and counts cannot be negative")
        # A scale is set by an example touching its weight, which adds at least its importance to
        # N: every state a learner made keeps this. Without it, a feature far below its scale adds
        # nothing to N, and a step's sqrt(t / N) divides by zero.
        if self.norm_sum == 0 and np.any(self.scale > 0):
            raise ValueError("learner state has scales but norm_sum 0, which no learner leaves")

    def to_bytes(self) -> bytes:
        """``[N, t, b, s_0.., G_0..]`` as little-endian float64 (the stored form)."""
        head = np.array([self.norm_sum, self.count, self.baseline], dtype="<f8")
        # Each array copied once: concatenating them first copied a large policy's state twice more.
        return b"".join(a.astype("<f8", copy=False).tobytes() for a in (head, self.scale, self.g2))

    @classmethod
    def from_bytes(cls, data: bytes, n: int) -> LearnerState:
        flat = np.frombuffer(data, dtype="<f8")
        if flat.shape != (3 + 2 * n,):
            raise ValueError(f"stored learner state has {flat.shape[0]} numbers, expected {3 + 2 * n}")
        return cls(
            flat[3 : 3 + n].copy(), flat[3 + n :].copy(), float(flat[0]), float(flat[1]), float(flat[2])
        )


class _Gathered:
    """The weights ``idx`` of one step and their scales and accumulators, read once, the steps made
    on these copies, and written back once (``put``): theta and the state are read and written
    through ``idx`` a few times a step otherwise, and with a large policy's strided columns those
    reads and writes were most of a step. Every number is computed as it was through the arrays."""

    def __init__(self, state: LearnerState, w: FloatArray, idx: IntArray, at: IntArray | None = None) -> None:
        # `at`: where the same weights are in the state, when its order is not theta's (by output).
        self.state, self.w, self.idx = state, w, idx
        self.at = idx if at is None else at
        self.weights = w[idx]
        self.scale = state.scale[self.at]
        self.g2 = state.g2[self.at]
        self.scale_grew = False

    def rescale(self, x: FloatArray) -> None:
        """Step 1 (the weights ``idx`` distinct): ``s_i <- max(s_i, |x_i|)``, and each weight
        multiplied by ``s / |x_i|`` where its scale grew from a non-zero one (by 1 elsewhere: left
        as it is, the same number)."""
        ax = np.abs(x)
        old = self.scale
        grown = ax > old
        if grown.any():
            factor = np.where(grown & (old > 0.0), old / np.where(grown, ax, 1.0), 1.0)
            self.weights = self.weights * factor
            self.scale = np.where(grown, ax, old)
            self.scale_grew = True

    def rates(self, x: FloatArray, g: FloatArray, weight: float = 1.0) -> FloatArray:
        """Steps 2-3 (after ``rescale``): returns ``sqrt(t / N) / (sqrt(G_i) s_i)`` per weight, 0
        where ``G_i = 0`` (the step 4 multiplies it by ``eta g_i``). An example of importance
        ``weight`` counts ``weight`` times in ``N``, ``t`` and ``G`` (VW's ``ec.weight``; 1.0 leaves
        every float as it was)."""
        state, s = self.state, self.scale
        state.norm_sum += weight * float(np.sum(np.square(x / s)))
        state.count += weight
        self.g2 = self.g2 + weight * np.square(g)
        root = np.sqrt(self.g2)
        safe = np.where(root > 0.0, root * s, 1.0)
        rate: FloatArray = np.where(root > 0.0, math.sqrt(state.count / state.norm_sum) / safe, 0.0)
        return rate

    def put(self) -> None:
        """Write the step's weights, scales and accumulators back."""
        self.w[self.idx] = self.weights
        if self.scale_grew:
            self.state.scale[self.at] = self.scale
        self.state.g2[self.at] = self.g2


def regression_step(
    state: LearnerState,
    w: FloatArray,
    idx: IntArray,
    x: FloatArray,
    target: float,
    learning_rate: float,
    temperature: float = 1.0,
    weight: float = 1.0,
    at: IntArray | None = None,
) -> None:
    """One squared-loss step of ``p = w[idx] . x / temperature`` towards ``target`` (``w`` holds
    ``temperature`` times the regression's weights: theta), normalised, adaptive and invariant (the
    module's steps 1-4, with ``1 - exp(-k)`` for ``k``); ``w`` and ``state`` change in place.
    ``idx`` must be distinct and every ``x`` non-zero. ``weight`` is the example's importance
    (off-policy learning, service/rollout): the step is that of ``weight`` copies of the example in
    the invariant form, ``k -> weight k`` (VW's importance-aware update); 0 changes nothing. ``at``:
    where the weights ``idx`` of ``w`` are in ``state`` (``idx`` itself when omitted)."""
    if weight == 0.0:
        return
    if idx.size == 0:
        state.count += weight
        return
    step = _Gathered(state, w, idx, at)
    step.rescale(x)
    d = float(step.weights @ x) / temperature - target  # the loss's derivative p - y, at the rescaled weights
    rate = step.rates(x, d * x, weight) * learning_rate
    k = weight * float(np.sum(rate * x * x))
    if k > 0.0:
        factor = -math.expm1(-k) / k  # (1 - e^-k) / k: the prediction moves (1 - e^-k) of the way
        step.weights = step.weights - (temperature * factor * d * weight) * rate * x
    step.put()


def ascent_step(
    state: LearnerState,
    w: FloatArray,
    idx: IntArray,
    x: FloatArray,
    g: FloatArray,
    learning_rate: float,
    weight: float = 1.0,
    at: IntArray | None = None,
) -> None:
    """One normalised adaptive ascent step ``w_i += eta sqrt(t / N) g_i / (sqrt(G_i) s_i)`` on the
    weights ``idx`` (distinct, every ``x`` non-zero), ``g`` the objective's gradient of each.
    ``weight``: the example's importance (the gradient is ``weight g``, counted ``weight`` times).
    ``at``: where the weights ``idx`` of ``w`` are in ``state`` (``idx`` itself when omitted)."""
    if weight == 0.0:
        return
    if idx.size == 0:
        state.count += weight
        return
    step = _Gathered(state, w, idx, at)
    step.rescale(x)
    step.weights = step.weights + step.rates(x, g, weight) * learning_rate * (weight * g)
    step.put()


@dataclass(frozen=True)
class DenseLearner:
    """A normalised learner over a ``SoftmaxLinearPolicy``'s theta ``(n_features, n_outputs)``.

    ``by_output``: the state's scales and accumulators are in output order (weight ``(f, o)`` at
    ``o * n_features + f``: an output's weights together, as a large policy's rows are stored),
    theta staying in C order (at ``f * n_outputs + o``); else in theta's C order. A step touches an
    action's column: 1,000 numbers of a 1,000-feature policy, each on a cache line of its own in C
    order, and reading them from memory was most of a large policy's step (docs/benchmarks.md)."""

    settings: LearnerSettings
    policy: SoftmaxLinearPolicy
    by_output: bool = False

    def __post_init__(self) -> None:
        if not self.settings.normalized:
            raise ValueError("the article's rule is not a normalised learner")

    @property
    def min_probability(self) -> float:
        return self.settings.min_probability(self.policy.head_sizes)

    def new_state(self) -> LearnerState:
        return LearnerState.zeros(self.policy.n_features * self.policy.n_outputs)

    def state_index(self, idx: IntArray) -> IntArray:
        """Where the weights ``idx`` of theta (C order) are in the state (``by_output``)."""
        if not self.by_output:
            return idx
        n_features, n_outputs = self.policy.theta_shape
        at: IntArray = (idx % n_outputs) * n_features + idx // n_outputs
        return at

    def update(
        self,
        theta: FloatArray,
        state: LearnerState,
        phi: FloatArray,
        actions: IntArray,
        rewards: Sequence[float],
        allowed: BoolArray | None = None,
        importance: Sequence[float] | None = None,
        *,
        in_place: bool = False,
    ) -> FloatArray:
        """The new theta after the rewards of a batch, example by example (``state`` changes in
        place; theta does not, unless ``in_place``: then ``theta``, a C-contiguous float64 array, is
        updated and returned, and only the weights ``touched`` names change, so that an update
        costs what its examples touch, not the size of theta). ``phi`` ``(B, F)``, actions
        ``(B, n_heads)``, ``allowed`` ``(B, O)``; ``importance`` (off-policy learning): each
        example's importance weight, 1 when omitted."""
        s = self.settings
        n_outputs = self.policy.n_outputs
        phi = np.atleast_2d(np.asarray(phi, dtype=np.float64))
        actions = np.asarray(actions, dtype=np.int64).reshape(phi.shape[0], self.policy.n_heads)
        if in_place:
            if not (isinstance(theta, np.ndarray) and theta.dtype == np.float64 and theta.flags.c_contiguous):
                raise ValueError("an update in place needs theta as a C-contiguous float64 array")
            flat = theta.reshape(-1)  # a view: the steps below write theta itself
        else:
            flat = np.array(theta, dtype=np.float64).reshape(-1)
        starts = np.asarray([h.start for h in self.policy.head_slices], dtype=np.int64)
        for b in range(phi.shape[0]):
            nz = np.flatnonzero(phi[b])
            x_f = phi[b, nz]
            reward = float(rewards[b])
            weight = 1.0 if importance is None else float(importance[b])
            if s.kind == "softmax_regression":
                columns = actions[b] + starts
                idx = (nz[:, None] * n_outputs + columns[None, :]).reshape(-1)
                x = np.repeat(x_f, columns.shape[0])
                regression_step(
                    state, flat, idx, x, reward, s.learning_rate, s.temperature, weight, self.state_index(idx)
                )
            else:
                mask = None if allowed is None else allowed[b : b + 1]
                theta_now = flat.reshape(self.policy.theta_shape)
                dz = self.policy.logit_gradient(
                    theta_now,
                    phi[b : b + 1],
                    actions[b : b + 1],
                    "log_probability",
                    mask,
                    self.min_probability,
                )[0]  # at the theta before the step, as VW predicts before it updates
                advantage = reward - state.baseline
                idx = (nz[:, None] * n_outputs + np.arange(n_outputs)[None, :]).reshape(-1)
                x = np.repeat(x_f, n_outputs)
                g = advantage * (x_f[:, None] * dz[None, :]).reshape(-1)
                ascent_step(state, flat, idx, x, g, s.learning_rate, weight, self.state_index(idx))
                state.baseline += s.baseline_rate * (reward - state.baseline)
        out: FloatArray = flat.reshape(self.policy.theta_shape)
        return out

    def touched(self, phi: FloatArray, actions: IntArray) -> IntArray:
        """The weights (indices into theta flattened in C order, sorted, distinct) that ``update``
        may change for these examples, and with them their scales and accumulators (at
        ``state_index`` of these): the taken actions' columns of the non-zero features for
        ``softmax_regression``, every column of them for ``policy_gradient``."""
        n_outputs = self.policy.n_outputs
        phi = np.atleast_2d(np.asarray(phi, dtype=np.float64))
        actions = np.asarray(actions, dtype=np.int64).reshape(phi.shape[0], self.policy.n_heads)
        starts = np.asarray([h.start for h in self.policy.head_slices], dtype=np.int64)
        everything = np.arange(n_outputs)
        parts = []
        for b in range(phi.shape[0]):
            nz = np.flatnonzero(phi[b])
            columns = actions[b] + starts if self.settings.kind == "softmax_regression" else everything
            parts.append((nz[:, None] * n_outputs + columns[None, :]).reshape(-1))
        if len(parts) == 1:  # already sorted and distinct (nz and each example's columns are)
            one: IntArray = parts[0]
            return one
        # Sorted by hand: np.unique hashes, some 40 us for a column of 1,000 weights.
        joined = np.sort(np.concatenate(parts)) if parts else np.zeros(0, dtype=np.int64)
        if joined.size == 0:
            return joined
        touched: IntArray = joined[np.concatenate(([True], joined[1:] != joined[:-1]))]
        return touched


def sparse_regression_update(
    settings: LearnerSettings,
    theta: FloatArray,
    state: LearnerState,
    indices: IntArray,
    values: FloatArray,
    reward: float,
    weight: float = 1.0,
) -> None:
    """``softmax_regression`` on a hashed weight vector (rank-and-reward: one weight vector scores
    every action, ``z_a = theta . phi(context, a)``): one reward of the action whose sparse features
    are ``(indices, values)``; repeated indices add up, as in the score. ``theta`` changes in place.
    ``weight``: the example's importance (a loop's challenger learning off-policy; 1 on-policy)."""
    if settings.kind != "softmax_regression":
        raise ValueError("the sparse update is softmax_regression's")
    unique, inverse = np.unique(np.asarray(indices, dtype=np.int64), return_inverse=True)
    x = np.bincount(inverse, weights=np.asarray(values, dtype=np.float64), minlength=unique.shape[0])
    keep = x != 0.0
    idx, x = unique[keep], x[keep]
    regression_step(state, theta, idx, x, reward, settings.learning_rate, settings.temperature, weight)


def sparse_policy_gradient_update(
    settings: LearnerSettings,
    theta: FloatArray,
    state: LearnerState,
    indices: IntArray,
    values: FloatArray,
    dz: FloatArray,
    reward: float,
    weight: float = 1.0,
) -> None:
    """``policy_gradient`` on a hashed weight vector: ``indices``/``values`` every offered action's
    sparse features, ``dz`` (per entry) the logit gradient ``d log pr'_a / d z_k`` of the entry's
    action. A weight's input ``x_i`` is its largest ``|phi_k[i]|`` over the actions (the scale it
    must be invariant to); its gradient ``(R - b) sum_k dz_k phi_k[i]``. ``theta`` changes in place.
    ``weight``: the example's importance (1 on-policy); the baseline tracks the rewards unweighted."""
    if settings.kind != "policy_gradient":
        raise ValueError("the sparse policy-gradient update is policy_gradient's")
    unique, inverse = np.unique(np.asarray(indices, dtype=np.int64), return_inverse=True)
    v = np.asarray(values, dtype=np.float64)
    x = np.zeros(unique.shape[0])
    np.maximum.at(x, inverse, np.abs(v))
    g = (reward - state.baseline) * np.bincount(inverse, weights=v * dz, minlength=unique.shape[0])
    keep = x != 0.0
    ascent_step(state, theta, unique[keep], x[keep], g[keep], settings.learning_rate, weight)
    state.baseline += settings.baseline_rate * (reward - state.baseline)
