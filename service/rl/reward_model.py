"""A model of the reward of every action, learned online, and the policy steps that use it.

One reward per decision says how good the action taken was, and nothing about the others; a
policy gradient from it alone (``(R - b) grad log pr_a``) moves only along the sampled action.
A reward model predicts every action's reward, so each step can use all of them.

The model (``kind: "linear"``) has theta's shape, ``W`` ``(n_features, n_outputs)``: one linear
predictor per action of each head, and a joint action's predicted reward is the sum over heads,
``qhat(x, a) = sum_i phi(x) . W[:, s_i + a_i]`` (``s_i`` the first column of head ``i``; with one
head, simply ``phi . w_a``). It is fitted to each reward in order by normalised least mean squares
(NLMS)::

    W[:, s_i + a_i] += rate * (R - qhat(x, a)) * phi / (n_heads * |phi|^2)    for every head i

after which ``qhat(x, a)`` has moved the fraction ``rate`` of the way to ``R``: the step does not
depend on the scale of the features (VW's normalised updates serve the same end), and any ``rate``
in ``(0, 1]`` is stable. A state whose ``phi`` is all zeros teaches the model nothing (every
prediction there is 0) and is skipped. Unweighted: the rewards of an action at a state estimate
its expected reward there whichever policy chose it, so the fit needs no importance weights (a
linear model that cannot be right everywhere fits the states the policy visits most, where its
errors matter most). ``W`` starts at zeros.

The policy's step (``step``), per state, as a gradient with respect to the logits ``z``
(``grad_theta = phi^T dz``; the update is ``theta += alpha * mean_t grad_t``, as without a model),
with ``q_i = phi @ W[:, head i]`` the predicted rewards of head ``i``'s actions and ``pr_i`` its
softmax (over its allowed actions: the others get ``dz = 0``):

* ``"natural"`` (the default): ``dz_i = q_i - pr_i . q_i``, each action's predicted advantage.
  This is the natural gradient (Kakade 2001) of the model's expected reward
  ``J = sum_i pr_i . q_i`` for a softmax: ``F dz = grad_z J`` with the softmax's Fisher matrix
  ``F = diag(pr) - pr pr^T``, since ``grad_z J = pr * (q - pr . q)``. It is policy mirror descent
  (Lan 2022) with the model as its critic: with one-hot features each step multiplies ``pr(a)``
  by ``exp(alpha (q_a - pr . q))`` (then normalises), whatever ``pr(a)`` is, where the plain
  gradient's ``pr`` factor makes a softmax slow to leave near-uniform and slower still to sharpen. It uses the
  model alone (no term in ``R``), so it inherits the model's bias.
* ``"doubly_robust"``: the all-action policy gradient with the model as a control variate,
  ``dz = grad_z J + (R - qhat(x, a)) grad_z f(a)``, ``f`` the policy's objective (``pr'_a`` or
  ``log pr'_a``, as without a model), ``grad_z J = (1 - eps_i) pr_i * (q_i - pr_i . q_i)`` with
  the exploration floor's ``eps_i`` (``J`` under the floored ``pr'``). With ``log_probability``
  its expectation is the true policy gradient whatever the model (``E[(R - qhat) grad log pr'_a]
  = grad J_true - grad J``): unbiased, the model only cutting the variance.

With a batch of rewards every step uses the ``W`` from before the batch; then ``W`` is fitted to
the rewards one by one, in order (as the running-mean baseline moves). bench/online.py measures
both steps on a contextual bandit (docs/benchmarks.md, "The reward model": the natural step
matches Vowpal Wabbit's best explorer there, the doubly robust one does not).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

import numpy as np
from numpy.typing import NDArray

RewardModelKind = Literal["none", "linear"]
RewardModelStep = Literal["natural", "doubly_robust"]
REWARD_MODEL_KINDS: tuple[RewardModelKind, ...] = ("none", "linear")
REWARD_MODEL_STEPS: tuple[RewardModelStep, ...] = ("natural", "doubly_robust")
DEFAULT_RATE = 0.3
"""NLMS's step: each reward moves its prediction 30% of the way (bench/online.py: 0.3 and 1 best)."""

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]


def columns(actions: IntArray, head_slices: Sequence[slice]) -> IntArray:
    """The column of ``W`` (and of theta) of each head's action: ``(B, n_heads)``."""
    starts = np.asarray([s.start for s in head_slices], dtype=np.int64)
    out: IntArray = np.asarray(actions, dtype=np.int64) + starts
    return out


def predict(
    weights: FloatArray, phi: FloatArray, actions: IntArray, head_slices: Sequence[slice]
) -> FloatArray:
    """``qhat(x_t, a_t) = sum_i phi_t . W[:, s_i + a_{t,i}]`` for a batch: ``(B,)``."""
    q = np.asarray(phi, dtype=np.float64) @ weights  # (B, n_outputs)
    picked = np.take_along_axis(q, columns(actions, head_slices), axis=1)
    out: FloatArray = picked.sum(axis=1)
    return out


def fit(
    weights: FloatArray,
    phi: FloatArray,
    actions: IntArray,
    rewards: Sequence[float],
    head_slices: Sequence[slice],
    rate: float,
) -> FloatArray:
    """NLMS on each ``(phi_t, a_t, R_t)`` in order, from ``weights`` (a new array is returned)."""
    w = np.array(weights, dtype=np.float64)
    cols = columns(actions, head_slices)
    n_heads = len(head_slices)
    for p, c, r in zip(np.asarray(phi, dtype=np.float64), cols, rewards, strict=True):
        norm = float(p @ p)
        if norm == 0.0:
            continue  # phi = 0 predicts 0 for every action, whatever W: nothing to learn
        error = r - float(p @ w[:, c].sum(axis=1))
        w[:, c] += (rate * error / (n_heads * norm)) * p[:, None]
    return w


def _centred(q: FloatArray, pr: FloatArray, allowed: BoolArray | None) -> FloatArray:
    """``q - pr . q`` per row, 0 where an action is not allowed."""
    centred: FloatArray = q - (pr * q).sum(axis=1, keepdims=True)
    if allowed is not None:
        centred = np.where(allowed, centred, 0.0)
    return centred


def natural_step(
    q: FloatArray, prs: Sequence[FloatArray], head_slices: Sequence[slice], allowed: BoolArray | None = None
) -> FloatArray:
    """``dz_i = q_i - pr_i . q_i`` per head (0 for disallowed actions): ``(B, n_outputs)``.

    ``q`` ``(B, n_outputs)`` the predicted rewards ``phi @ W``; ``prs`` the softmax of each head
    ``(B, k_i)`` (over its allowed actions, without the floor)."""
    dz = np.zeros_like(q)
    for pr, s in zip(prs, head_slices, strict=True):
        dz[:, s] = _centred(q[:, s], pr, None if allowed is None else allowed[:, s])
    return dz


def expected_reward_gradient(
    q: FloatArray,
    prs: Sequence[FloatArray],
    head_slices: Sequence[slice],
    allowed: BoolArray | None = None,
    min_probability: float = 0.0,
) -> FloatArray:
    """``grad_z sum_i pr'_i . q_i = (1 - eps_i) pr_i * (q_i - pr_i . q_i)``: ``(B, n_outputs)``,
    ``eps_i = K_i * min_probability`` over head ``i``'s ``K_i`` allowed actions."""
    dz = np.zeros_like(q)
    for pr, s in zip(prs, head_slices, strict=True):
        mask = None if allowed is None else allowed[:, s]
        k = float(pr.shape[1]) if mask is None else mask.sum(axis=1, keepdims=True)
        dz[:, s] = (1.0 - k * min_probability) * pr * _centred(q[:, s], pr, mask)
    return dz
