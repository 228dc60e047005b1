"""The doubly robust estimator's direct-method reward model: cross-fitted ridge regressions.

A decision's fold is its row index in the log mod K. Pass 1 accumulates, per fold and per group
(a joint action, or one head's action: see below), ``X^T X``, ``X^T r``, ``sum X`` and the count,
where ``X`` are the policy's features with a constant 1 appended (``make_feature_map(...,
bias=True)``). The model that scores a decision of fold f is fitted on the other folds only:

    rbar_-f = mean reward of the other folds
    beta_-f,g = (X^T X + lambda I)^-1 X^T (r - rbar_-f)      (sums over the other folds' rows of group g)
    q_-f(x, g) = rbar_-f + x . beta_-f,g

The targets are centred on the other folds' mean, so a group with few (or no) rows shrinks to the
mean reward rather than to 0, and the ridge system is never singular.

Groups. When the product of the head sizes is at most ``max_joint_actions``, each joint action is a
group (one "set" of groups; ``q(x, a) = q(x, g(a))`` with ``g`` the joint action's C-order index).
Above it the model is additive over heads: one set per head, each fitted on the same rewards, and
``q(x, a) = sum_i q_i(x, a_i) - (H - 1) rbar``. Either way the direct term needs, per set, only the
candidate's distribution over that set's groups (the product of the heads' distributions for the
joint set, the head's own for an additive one): ``sum_a pi(a|x) q(x, a) = sum_sets sum_g
pi_set(g|x) q_set(x, g) - (sets - 1) rbar``, since each set's distribution sums to 1.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


def rows_of_fold(start: int, n: int, folds: int, fold: int) -> slice:
    """The rows of a chunk (global rows ``start .. start + n - 1``) whose fold is ``fold``."""
    return slice((fold - start) % folds, n, folds)


class CrossFittedRidge:
    """Pass 1's accumulator and pass 2's predictions of the cross-fitted reward model."""

    def __init__(
        self, head_sizes: Sequence[int], n_model_features: int, *, folds: int, ridge: float, max_joint: int
    ) -> None:
        self.head_sizes = tuple(int(k) for k in head_sizes)
        self.folds = folds
        self.ridge = ridge
        self.joint = math.prod(self.head_sizes) <= max_joint
        self.set_sizes = (math.prod(self.head_sizes),) if self.joint else self.head_sizes
        d = n_model_features
        # Per set, fold and group: [X r]^T X, (d + 1, d): X^T X on top, X^T r below. X's last column
        # is the constant 1, so X^T X's last row is sum X and its corner the count.
        self._moments = [np.zeros((folds, g, d + 1, d)) for g in self.set_sizes]
        self._reward_sum = np.zeros(folds)
        self._count = np.zeros(folds)
        self._beta: list[FloatArray] = []  # per set, (K, G, d) after fit()
        self._rbar = np.zeros(folds)

    def reserve(self, groups: int) -> None:
        """Room for ``groups`` groups in the joint set, for a log whose groups are learnt as it is read
        (Personalizer's action ids: a decision's "joint action" is its action's index among the ids
        seen so far). A new group has no rows: its model is the other folds' mean reward."""
        (moments,) = self._moments
        if groups > moments.shape[1]:
            grown = np.zeros((self.folds, max(groups, 2 * moments.shape[1]), *moments.shape[2:]))
            grown[:, : moments.shape[1]] = moments
            self._moments = [grown]
            self.head_sizes = self.set_sizes = (grown.shape[1],)

    def groups(self, actions: IntArray) -> list[IntArray]:
        """Each decision's group in each set: its joint action's index, or each head's action."""
        if self.joint:
            return [np.ravel_multi_index(tuple(actions.T), self.head_sizes).astype(np.int64)]
        return [actions[:, i] for i in range(len(self.head_sizes))]

    def accumulate(self, start: int, x: FloatArray, actions: IntArray, rewards: FloatArray) -> None:
        """Pass 1: add a chunk (global rows ``start ..``) to its folds' sums."""
        n = x.shape[0]
        for f in range(self.folds):
            rows = rows_of_fold(start, n, self.folds, f)
            self._reward_sum[f] += rewards[rows].sum()
            self._count[f] += rewards[rows].shape[0]
        fold = (start + np.arange(n)) % self.folds
        xr_unsorted = np.empty((n, x.shape[1] + 1))
        xr_unsorted[:, :-1], xr_unsorted[:, -1] = x, rewards
        for moments, g_size, groups in zip(self._moments, self.set_sizes, self.groups(actions), strict=True):
            key = fold * g_size + groups
            # numpy's stable sort of 16-bit keys is a radix sort, 8x faster than of int64 here
            order = np.argsort(key.astype(np.int16) if self.folds * g_size < 2**15 else key, kind="stable")
            xr = np.take(xr_unsorted, order, axis=0)  # np.take: 5x faster than xr_unsorted[order]
            bounds = np.concatenate(([0], np.cumsum(np.bincount(key, minlength=self.folds * g_size))))
            for k in np.flatnonzero(bounds[1:] > bounds[:-1]):  # the (fold, group) pairs present
                lo, hi = bounds[k], bounds[k + 1]
                f, g = divmod(int(k), g_size)
                moments[f, g] += xr[lo:hi].T @ xr[lo:hi, :-1]  # one product per group: the cost of pass 1

    def fit(self) -> None:
        """Fit the K out-of-fold models (see the module docstring)."""
        total_r, total_n = self._reward_sum.sum(), self._count.sum()
        other_n = total_n - self._count
        # A fold with no other fold's data (a log of fewer rows than folds) predicts 0: DR = IPS there.
        self._rbar = np.where(other_n > 0, (total_r - self._reward_sum) / np.maximum(other_n, 1), 0.0)
        self._beta = []
        for moments in self._moments:
            d = moments.shape[-1]
            beta = np.zeros((self.folds, moments.shape[1], d))
            for f in range(self.folds):
                m = moments[[j for j in range(self.folds) if j != f]].sum(axis=0)
                xtx, xtr, xsum = m[:, :d, :], m[:, d, :], m[:, d - 1, :]
                rhs = xtr - self._rbar[f] * xsum  # X^T (r - rbar)
                beta[f] = np.linalg.solve(xtx + self.ridge * np.eye(d), rhs[..., None])[..., 0]
            self._beta.append(beta)

    def predict(self, start: int, x: FloatArray) -> tuple[list[FloatArray], FloatArray]:
        """Pass 2: per set, ``q_set(x, g)`` ``(n, G)`` of each decision by its fold's out-of-fold
        model, and the ``rbar`` of that model ``(n,)``."""
        n = x.shape[0]
        rbar = self._rbar[(start + np.arange(n)) % self.folds]
        out = []
        for beta in self._beta:
            q = np.empty((n, beta.shape[1]))
            for f in range(self.folds):
                rows = rows_of_fold(start, n, self.folds, f)
                q[rows] = x[rows] @ beta[f].T + self._rbar[f]
            out.append(q)
        return out, rbar

    def predict_pairs(self, start: int, x: FloatArray, rows: IntArray, groups: IntArray) -> FloatArray:
        """``predict``'s ``q[rows, groups]`` (joint set) for a log whose decisions offer their own sets of
        groups: ``q(x_i, g)`` of each (decision ``rows[k]``, group ``groups[k]``) pair only."""
        fold = (start + rows) % self.folds
        beta = self._beta[0]
        # np.take of rows: the same arrays as x[rows] and beta[fold, groups], gathered several times faster
        pairs = np.take(beta.reshape(-1, beta.shape[-1]), fold * beta.shape[1] + groups, axis=0)
        q: FloatArray = self._rbar[fold] + np.einsum("md,md->m", np.take(x, rows, axis=0), pairs)
        return q

    def set_distributions(self, prs: Sequence[FloatArray]) -> list[FloatArray]:
        """A candidate's per-head distributions ``(n, k_i)`` as distributions over each set's groups:
        for the joint set, the product over heads (C order, as ``groups``)."""
        if not self.joint:
            return list(prs)
        joint = prs[0]
        for pr in prs[1:]:
            joint = (joint[:, :, None] * pr[:, None, :]).reshape(joint.shape[0], -1)
        return [joint]

    def direct_and_logged(
        self, q: Sequence[FloatArray], rbar: FloatArray, prs: Sequence[FloatArray], groups: Sequence[IntArray]
    ) -> tuple[FloatArray, FloatArray]:
        """``sum_a pi(a|x) q(x, a)`` and ``q(x, a_logged)`` of each decision, ``(n,)`` each."""
        rows = np.arange(rbar.shape[0])
        extra = (len(q) - 1) * rbar  # the additive model counts rbar once per head
        direct = -extra
        logged = -extra
        for q_set, pi, g in zip(q, self.set_distributions(prs), groups, strict=True):
            direct = direct + np.einsum("ng,ng->n", pi, q_set)
            logged = logged + q_set[rows, g]
        return direct, logged
