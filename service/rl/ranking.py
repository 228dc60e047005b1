"""Rank-and-reward policies: a softmax over the scores of the actions one request offers.

The score of action ``a`` is ``z_a = theta . phi(context, a)`` with ``phi`` the hashed features of
service/rl/hashing.py, and the actions (and how many there are) change from request to request.
Everything after the scores is the article's policy with one head of ``K`` actions: the stable
softmax, the mask (excluded actions get probability exactly 0), the exploration floor, inverse-CDF
sampling, ``pr_a`` and the gradient with respect to the logits. So this module computes none of it
itself: it hands ``z`` to ``SoftmaxLinearPolicy`` as the theta of a one-feature policy (``phi = [1]``,
``theta = z`` as a ``1 x K`` row, hence ``logits = z``), and only adds the chain rule through the
sparse features: ``grad_theta = sum_k (d objective / d z_k) phi_k``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from service.rl.hashing import SparseRows
from service.rl.policy import BoolArray, FloatArray, IntArray, Objective, SoftmaxLinearPolicy

_ONE = np.ones((1, 1))


def _over(k: int) -> SoftmaxLinearPolicy:
    return SoftmaxLinearPolicy(head_sizes=(k,), n_features=1)


@dataclass(frozen=True)
class Ranked:
    """One ranking: every offered action's probability, the one chosen and its probability."""

    probabilities: FloatArray
    action: int
    probability: float


def scores(theta: FloatArray, rows: SparseRows) -> FloatArray:
    """``z_k = theta . phi_k`` for each offered action."""
    return rows.dot(theta)


def rank(
    z: FloatArray,
    rng: np.random.Generator,
    *,
    allowed: BoolArray | None = None,
    min_probability: float = 0.0,
    greedy: bool = False,
) -> Ranked:
    """Sample one action from the (masked, floored) softmax of ``z``, as a decision does."""
    k = int(z.shape[0])
    mask = None if allowed is None else np.asarray(allowed, dtype=np.bool_)[None, :]
    prs, actions, joint = _over(k).decide(
        z[None, :], _ONE, rng, np.array([greedy]), allowed=mask, min_probability=min_probability
    )
    return Ranked(probabilities=prs[0][0], action=int(actions[0, 0]), probability=float(joint[0]))


def rank_many(
    z: FloatArray, draws: FloatArray, *, allowed: BoolArray | None = None, min_probability: float = 0.0
) -> tuple[FloatArray, IntArray, FloatArray]:
    """``rank`` of ``B`` requests of ``K`` actions at once: the scores ``z`` ``(B, K)``, each request's
    own uniform draw ``draws`` ``(B,)`` (its generator's first ``random()``, which is what `rank`
    draws), the masks ``(B, K)`` and one floor. The probabilities ``(B, K)``, the actions ``(B,)`` and
    their probabilities ``(B,)``, each row as `rank` gives it for that request alone (the softmax
    runs row by row)."""
    b, k = z.shape
    prs, actions, joint = _over(k).decide_logits(
        z,
        np.asarray(draws, dtype=np.float64).reshape(b, 1),
        np.zeros(b, dtype=np.bool_),
        allowed,
        min_probability,
    )
    return prs[0], actions[:, 0], joint


def probability(
    z: FloatArray, action: int, *, allowed: BoolArray | None = None, min_probability: float = 0.0
) -> float:
    """``pr'_a`` of one offered action."""
    mask = None if allowed is None else np.asarray(allowed, dtype=np.bool_)[None, :]
    pr = _over(int(z.shape[0])).pr_a(z[None, :], _ONE, np.array([[action]]), mask, min_probability)
    return float(np.asarray(pr)[0])


def logit_gradient(
    z: FloatArray,
    action: int,
    objective: Objective,
    *,
    allowed: BoolArray | None = None,
    min_probability: float = 0.0,
) -> FloatArray:
    """The objective's gradient with respect to the scores ``z`` (``(K,)``)."""
    mask = None if allowed is None else np.asarray(allowed, dtype=np.bool_)[None, :]
    dz = _over(int(z.shape[0])).logit_gradient(
        z[None, :], _ONE, np.array([[action]]), objective, mask, min_probability
    )
    out: FloatArray = dz[0]
    return out


def theta_gradient(rows: SparseRows, dz: FloatArray) -> tuple[IntArray, FloatArray]:
    """``grad_theta = sum_k dz_k phi_k`` as sparse ``(indices, values)`` (indices may repeat)."""
    lengths = np.diff(rows.starts)
    return rows.indices, rows.values * np.repeat(dz, lengths)


def apply_update(theta: FloatArray, rows: SparseRows, dz: FloatArray, step: float) -> None:
    """``theta <- theta + step * grad_theta`` in place, ``step = learning_rate * (R - b)``."""
    indices, values = theta_gradient(rows, dz)
    np.add.at(theta, indices, step * values)


def shared_floor(exploration: float, k_allowed: int) -> float:
    """Each allowed action's floor when ``exploration`` is shared among ``k_allowed`` of them, as a
    Personalizer loop explores."""
    return exploration / k_allowed


def served_flat(z: FloatArray, offsets: IntArray, allowed: BoolArray, exploration: float) -> FloatArray:
    """The served probabilities of requests laid end to end: request ``i``'s scores are
    ``z[offsets[i]:offsets[i + 1]]``, its mask the same slice of ``allowed``, its floor ``exploration``
    shared among its allowed actions (``exploration / K_allowed`` each), as a Personalizer loop serves
    them. Requests of the same size and allowed count are ranked together (`rank_many`'s
    probabilities)."""
    out = np.empty_like(z)
    sizes = np.diff(offsets)
    if not sizes.shape[0]:
        return out
    k_allowed = np.add.reduceat(allowed, offsets[:-1])
    # The requests grouped by (size, allowed count) with numpy, each group's in order: with a dict
    # of lists built request by request and z[at] a chunk of 1,000 offline events took 0.51 ms, 0.31 so.
    keys = sizes * (int(sizes.max()) + 1) + k_allowed
    if keys.min() == keys.max():  # the usual chunk: one group
        groups = [np.arange(sizes.shape[0])]
    else:
        groups = [np.flatnonzero(keys == key) for key in np.unique(keys)]
    for members in groups:
        k, allowed_k = int(sizes[members[0]]), int(k_allowed[members[0]])
        at = (offsets[members][:, None] + np.arange(k)).ravel()  # the members' actions, flat
        # rank_many's probabilities without its draws (np.take: z[at], gathered faster)
        floor = shared_floor(exploration, allowed_k)
        (prs,) = _over(k).distributions_logits(
            np.take(z, at).reshape(-1, k), np.take(allowed, at).reshape(-1, k), floor
        )
        out[at] = prs.ravel()
    return out
