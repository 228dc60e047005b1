"""IPS, self-normalised IPS and doubly robust estimates from streamed sums, and their bootstrap.

For decision t with logged reward r_t, logged probability mu_t of the logged joint action a_t, and
the candidate's probability pi_t = pi(a_t | x_t), the importance weight is w_t = pi_t / mu_t, and:

    IPS   = (1/n) sum_t w_t r_t
    SNIPS = sum_t w_t r_t / sum_t w_t
    DR    = (1/n) sum_t [ sum_a pi(a|x_t) q(x_t, a) + w_t (r_t - q(x_t, a_t)) ]
          = IPS + (1/n) sum_t c_t,   with c_t = sum_a pi(a|x_t) q(x_t, a) - w_t q(x_t, a_t)

(q: the cross-fitted reward model, service.evaluation.reward_model). DR is kept as IPS plus the
control variate c, so that a candidate whose c is exactly 0 (the logging policy) gets DR = IPS.

The bootstrap is a streaming Poisson(1) bootstrap: decision t has count c_tb ~ Poisson(1) in
replicate b, and replicate b's estimates are the formulas above with every sum weighted by c_tb
and n replaced by sum_t c_tb. Only the B x columns sums are kept, chunk after chunk. The counts of
decision t depend only on the seed and t (its row index in the log): the same seed gives the same
replicates whatever the chunk sizes, and every candidate is resampled with the same counts. The
interval is the percentile interval of the B replicates.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

_U16 = 1 << 16
COUNT_STREAM = 0x0E7A1
"""Mixed into the seed, so the bootstrap's stream is not that of another user of the same seed."""
BOOTSTRAP_BLOCK = 4096
"""Units per block of the bootstrap's (units x B) counts: a few MB, whatever the chunk size."""
MAX_BOOTSTRAP_UNITS = 1 << 15
"""Above this many decisions, the bootstrap resamples consecutive blocks of decisions (see
``bootstrap_block``): the (units x B) counts are most of the engine's time otherwise."""


def _poisson_table() -> NDArray[np.uint8]:
    """Poisson(1) by inverse CDF on a 16-bit uniform u: the count of u is the smallest k with
    P(K <= k) > (u + 1/2) / 2^16 (P(K >= 9) = 1e-6 is below the 16-bit resolution)."""
    k = np.arange(20)
    pmf = np.exp(-1.0) / np.array([math.factorial(int(j)) for j in k], dtype=np.float64)
    cdf = np.cumsum(pmf)
    u = (np.arange(_U16) + 0.5) / _U16
    return np.searchsorted(cdf, u, side="right").astype(np.uint8)


POISSON_TABLE = _poisson_table()


def poisson_counts(seed: int, start: int, n: int, replicates: int) -> NDArray[np.uint8]:
    """Counts ``(n, B)`` of the global rows ``start .. start + n - 1``: row t's B counts come from
    the 64-bit words ``t * W .. t * W + W - 1`` of PCG64(seed) (``W = ceil(B / 4)``, four 16-bit
    uniforms per word), so they depend on nothing but the seed and t."""
    words = -(-replicates // 4)
    bit_generator = np.random.PCG64(np.random.SeedSequence([seed, COUNT_STREAM]))
    bit_generator.advance(start * words)
    raw = bit_generator.random_raw(n * words)
    uniforms = np.asarray(raw, dtype=np.uint64).view(np.uint16).reshape(n, words * 4)[:, :replicates]
    counts: NDArray[np.uint8] = POISSON_TABLE[uniforms]
    return counts


@dataclass
class PointSums:
    """One candidate's sums over the decisions (point estimates and diagnostics)."""

    n: int = 0
    wr: float = 0.0  # sum w r
    w: float = 0.0  # sum w
    w2: float = 0.0  # sum w^2
    cv: float = 0.0  # sum c (DR's control variate)
    max_w: float = 0.0
    unsupported: int = 0

    def add(self, w: FloatArray, wr: FloatArray, cv: FloatArray | None, unsupported: int) -> None:
        self.n += int(w.shape[0])
        self.wr += float(wr.sum())
        self.w += float(w.sum())
        self.w2 += float(np.dot(w, w))
        if cv is not None:
            self.cv += float(cv.sum())
        if w.shape[0]:
            self.max_w = max(self.max_w, float(w.max()))
        self.unsupported += unsupported


def ips(sum_wr: float | FloatArray, n: float | FloatArray) -> float | FloatArray:
    """``(1/n) sum w r``."""
    return _ratio(sum_wr, n)


def snips(sum_wr: float | FloatArray, sum_w: float | FloatArray) -> float | FloatArray:
    """``sum w r / sum w``."""
    return _ratio(sum_wr, sum_w)


def dr(sum_wr: float | FloatArray, sum_cv: float | FloatArray, n: float | FloatArray) -> float | FloatArray:
    """``(1/n) sum [w r + c]``, i.e. IPS plus the mean control variate."""
    return _ratio(sum_wr + sum_cv, n)  # c = 0 exactly gives IPS exactly: x + 0.0 == x


def _ratio(a: float | FloatArray, b: float | FloatArray) -> float | FloatArray:
    """``a / b``, NaN where ``b`` is 0 (an empty log; a candidate with no mass on any logged action)."""
    if isinstance(a, float) and isinstance(b, float | int):
        return a / b if b else math.nan
    with np.errstate(divide="ignore", invalid="ignore"):
        out: FloatArray = np.where(np.asarray(b) != 0, np.asarray(a) / np.asarray(b), np.nan)
    return out


def effective_sample_size(sums: PointSums) -> float:
    """``(sum w)^2 / sum w^2`` (NaN when every weight is 0 or there is no decision)."""
    return sums.w * sums.w / sums.w2 if sums.w2 > 0 else math.nan


def bootstrap_block(decisions: int) -> int:
    """Decisions per bootstrap unit: 1 up to ``MAX_BOOTSTRAP_UNITS`` decisions, then just enough
    that the log has at most that many units (32 for 10^6 decisions)."""
    return max(1, -(-decisions // MAX_BOOTSTRAP_UNITS))


@dataclass
class BootstrapSums:
    """Per replicate b: ``sum_t c_tb`` and ``sum_t c_tb v_t`` of every column v (B x columns).

    Decision t's count is that of its unit ``t // block`` (consecutive decisions; block = 1, one
    count per decision, for logs up to ``MAX_BOOTSTRAP_UNITS`` decisions)."""

    replicates: int
    columns: int
    block: int = 1
    counts: FloatArray = field(init=False)
    sums: FloatArray = field(init=False)

    def __post_init__(self) -> None:
        self.counts = np.zeros(self.replicates)
        self.sums = np.zeros((self.replicates, self.columns))

    def add(self, seed: int, start: int, values: FloatArray) -> None:
        """Add the rows ``values`` ``(n, columns)`` (global rows ``start ..``)."""
        n = values.shape[0]
        if n == 0:
            return
        first = start // self.block
        # the chunk's rows where a unit begins (and its first row, which may be inside a unit)
        bounds = np.union1d([0], np.arange(-start % self.block, n, self.block))
        unit_values = np.add.reduceat(values, bounds, axis=0) if self.block > 1 else values
        unit_sizes = np.diff(np.append(bounds, n)).astype(np.float64)
        for lo in range(0, unit_values.shape[0], BOOTSTRAP_BLOCK):
            hi = min(unit_values.shape[0], lo + BOOTSTRAP_BLOCK)
            c = poisson_counts(seed, first + lo, hi - lo, self.replicates).astype(np.float64)
            self.counts += unit_sizes[lo:hi] @ c
            self.sums += c.T @ unit_values[lo:hi]


def percentile_interval(replicates: FloatArray, confidence: float) -> tuple[float, float]:
    """The ``(1 - confidence) / 2`` and ``(1 + confidence) / 2`` quantiles of the finite replicates."""
    finite = replicates[np.isfinite(replicates)]
    if finite.size == 0:
        return math.nan, math.nan
    low, high = np.percentile(finite, [50.0 * (1.0 - confidence), 50.0 * (1.0 + confidence)])
    return float(low), float(high)
