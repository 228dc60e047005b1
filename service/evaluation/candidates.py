"""A candidate's distribution over each head's actions on logged states, by service.rl's maths.

``current``/``theta``/``policy``: ``SoftmaxLinearPolicy.distributions`` of the candidate's theta
(the softmax over the stored mask's allowed actions, greedy or not, then the floor). ``uniform``:
the same with theta = 0, whose softmax is uniform over each head's allowed actions. ``logging``
has no distribution here: its weight on every logged action is 1 by definition (the engine
handles it).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from service.rl.policy import SoftmaxLinearPolicy

FloatArray = NDArray[np.float64]
THETA_KINDS = ("current", "theta", "policy")
KINDS = (*THETA_KINDS, "uniform", "logging")
MODES = ("sample", "greedy")


class CandidateError(ValueError):
    """A candidate that cannot be scored; the engine turns it into EvaluationInputError."""


def checked_theta(
    policy: SoftmaxLinearPolicy, kind: str, mode: str, theta: FloatArray | None, min_probability: float
) -> FloatArray | None:
    """The theta the candidate is scored with (zeros for ``uniform``, None for ``logging``), or
    CandidateError naming what is wrong."""
    if kind not in KINDS:
        raise CandidateError(f"unknown candidate kind {kind!r}; choose one of {KINDS}")
    if mode not in MODES:
        raise CandidateError(f"unknown candidate mode {mode!r}; choose one of {MODES}")
    largest = max(policy.head_sizes)
    m = float(min_probability)
    if not math.isfinite(m) or not 0.0 <= m <= 1.0 / largest:
        raise CandidateError(
            f"min_probability must be between 0 and 1 / {largest} (the largest head's size), "
            f"got {min_probability}"
        )
    if kind == "logging" and (mode != "sample" or m != 0.0):
        raise CandidateError(
            "the logging candidate takes neither greedy nor a floor: the log stores only the "
            "probability of each chosen action, not the logging policy's other actions"
        )
    if kind not in THETA_KINDS:
        if theta is not None:
            raise CandidateError(f"a {kind} candidate takes no theta")
        return None if kind == "logging" else policy.zeros()
    if theta is None:
        raise CandidateError(f"a {kind} candidate needs a theta of shape {policy.theta_shape}")
    t = np.asarray(theta, dtype=np.float64)
    if t.shape != policy.theta_shape:
        raise CandidateError(
            f"candidate theta has shape {t.shape}, but this policy's features and heads need "
            f"{policy.theta_shape}"
        )
    if not np.all(np.isfinite(t)):
        raise CandidateError("candidate theta has values that are not finite numbers")
    return t


def distributions(
    policy: SoftmaxLinearPolicy,
    theta: FloatArray,
    phi: FloatArray,
    allowed: NDArray[np.bool_] | None,
    greedy: bool,
    min_probability: float,
) -> Sequence[FloatArray]:
    """Per head, ``(n, k_i)``: the candidate's probabilities on the logged states."""
    with np.errstate(over="ignore", invalid="ignore"):
        prs = policy.distributions(theta, phi, allowed, min_probability, greedy=greedy)
    if not all(np.isfinite(pr).all() for pr in prs):
        raise CandidateError("candidate theta gives logits that are not finite on some logged states")
    return prs
