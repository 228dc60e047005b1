"""The engine's inputs: the policy's shape, the candidates, the log's chunks, the settings, and
the errors. Re-exported by service.evaluation.engine, which is what the surface imports."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
CandidateKind = Literal["current", "theta", "policy", "uniform", "logging"]
CandidateMode = Literal["sample", "greedy"]


class EvaluationCancelled(Exception):
    """``should_stop`` returned True between two chunks; nothing was returned."""


class EvaluationInputError(ValueError):
    """A candidate or the log cannot be evaluated as given (e.g. a theta of the wrong shape);
    the surface answers 422 and changes nothing."""


class EvaluationLogChanged(RuntimeError):
    """The second pass over the log did not see the rows of the first (the window was not fixed)."""


@dataclass(frozen=True)
class PolicyShape:
    """What the candidates need to score a state: the logged policy's feature map and heads."""

    feature_map: str
    """As stored on the policy ("identity", "puck_direction", ...)."""
    bias: bool
    """Whether the feature map appends a constant 1."""
    state_size: int
    n_features: int
    head_sizes: tuple[int, ...]
    """Actions per head, in head order."""


@dataclass(frozen=True)
class Candidate:
    """A policy to evaluate on the log.

    ``current``/``theta``/``policy`` carry a ``theta`` of the policy's layout
    ``(n_features, sum(head_sizes))``; ``uniform`` is uniform over each head's allowed actions;
    ``logging`` is the policy that made each decision (importance weight 1 on every logged action,
    so all three estimates equal the observed mean; it takes neither ``greedy`` nor a floor).
    ``sample`` evaluates the candidate's softmax distribution (over the stored mask's allowed
    actions); ``greedy`` puts all mass on each head's most probable allowed action (the first of
    equal maxima, as service.rl's greedy decisions). ``min_probability`` m then mixes each head with
    the uniform distribution over its K allowed actions, ``pr' = (1 - K m) pr + m``, as service.rl
    does for decisions (with ``greedy`` that is epsilon-greedy).
    """

    kind: CandidateKind
    mode: CandidateMode = "sample"
    theta: FloatArray | None = None
    """The policy's theta layout (as service.rl uses it); None for uniform and logging."""
    min_probability: float = 0.0
    """Exploration floor applied to this candidate (0 <= m <= 1 / largest head size)."""
    label: str | None = None
    """Echoed in the result, e.g. the other policy's id."""


@dataclass(frozen=True)
class LogChunk:
    """Consecutive logged decisions, in a fixed order (created_at, id) that both passes repeat."""

    states: FloatArray
    """(n, state_size) float64."""
    actions: NDArray[np.int64]
    """(n, H) int64: the chosen action of each head."""
    probability: FloatArray
    """(n,) float64: the logged joint probability of those actions (the one sampled from)."""
    rewards: FloatArray
    """(n,) float64: the reward applied (the client's or the default)."""
    allowed: Sequence[list[list[int]] | None]
    """Per decision, the stored mask: allowed action indices per head (None: all allowed)."""


@dataclass(frozen=True)
class EvaluationSettings:
    """The engine's knobs; the defaults are the documented method (docs/evaluation.md)."""

    replicates: int = 200
    """B, the number of Poisson(1) bootstrap replicates."""
    confidence: float = 0.95
    """Coverage of the percentile interval."""
    folds: int = 5
    """K of cross-fitting: a decision's fold is its row index in the log mod K."""
    ridge: float = 1.0
    """lambda of the reward model's ridge regression."""
    max_joint_actions: int = 64
    """Largest product of head sizes for which DR's reward model is one ridge per joint action;
    above it the model is additive over heads."""
    context_bits: int = 4
    """Personalizer logs (service/personalizer/offline.py): the reward model's features are each
    event's context features hashed into ``2**context_bits`` columns, and a constant."""
    unsupported_probability: float = 1e-6
    """A logged probability under this is "unsupported" when the candidate puts mass on it."""
    unsupported_warning_share: float = 0.05
    """Warn when more than this share of decisions is unsupported."""
    small_ess: float = 100.0
    small_ess_share: float = 0.01
    """Warn when the effective sample size is under ``small_ess`` or under this share of decisions."""

    def __post_init__(self) -> None:
        checks = {
            "replicates": self.replicates >= 1,
            "confidence": 0.0 < self.confidence < 1.0,
            "folds": self.folds >= 2,
            "ridge": self.ridge > 0.0,
            "max_joint_actions": self.max_joint_actions >= 1,
            "context_bits": 0 <= self.context_bits <= 8,
        }
        for name, ok in checks.items():
            if not ok:
                raise EvaluationInputError(
                    f"evaluation setting {name} = {getattr(self, name)!r} is out of range"
                )
