"""The loop's maths on one event: phi from the request's JSON, the ranking served, the update.

Pure numpy over service/rl (hashing.py, ranking.py); the database lives in service.py.

* Online: sample from the softmax of ``z_a = theta . phi(context, a)`` over the actions not
  excluded, mixed with the uniform distribution by ``eps = explorationPercentage / 100``
  (``min_probability = eps / K`` for the ``K`` allowed actions of this request).
* Apprentice and LoggingOnly: serve the application's baseline, its first action not excluded,
  with probability 1; the policy's own first choice is recorded so that agreement can be counted.
* The update (not in LoggingOnly): the article's rule on the scores,
  ``theta <- theta + alpha (R - b) grad_theta pr'_a`` (or ``grad log pr'_a``), with ``pr'`` the
  policy's floored softmax at the reward time's theta, for the action that was served.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from service.rl import ranking
from service.rl.baseline import running_mean
from service.rl.hashing import Featurizer, HashedFeatures, SparseRows, flatten
from service.rl.policy import BoolArray, FloatArray, Objective

ONLINE, APPRENTICE, LOGGING_ONLY = "Online", "Apprentice", "LoggingOnly"


@dataclass(frozen=True)
class LoopMaths:
    """The settings of a loop that the maths reads."""

    bits: int
    interactions: tuple[tuple[str, str], ...]
    learning_rate: float
    objective: Objective
    baseline_kind: str
    baseline_rate: float
    exploration_percentage: float

    @property
    def featurizer(self) -> Featurizer:
        return Featurizer(bits=self.bits, interactions=self.interactions)


@dataclass(frozen=True)
class Served:
    probabilities: FloatArray  # per offered action, in the request's order
    chosen: int
    probability: float
    policy_choice: int  # the policy's most probable allowed action
    min_probability: float
    order: list[int]  # the ranking: chosen first, then by probability, excluded last


def rows_of(
    maths: LoopMaths, context: Sequence[dict[str, Any]], actions: Sequence[dict[str, Any]]
) -> SparseRows:
    """``phi(context, a)`` of each action (FeatureError for features that cannot be read)."""
    hashed_context = HashedFeatures.of(flatten(context))
    hashed_actions = [HashedFeatures.of(flatten(a["features"])) for a in actions]
    return maths.featurizer.rows(hashed_context, hashed_actions, [str(a["id"]) for a in actions])


def event_rng(event_id: str) -> np.random.Generator:
    """The sampling generator, seeded by the event's id as Personalizer does: a rank is reproducible."""
    seed = int.from_bytes(hashlib.blake2b(event_id.encode(), digest_size=8).digest(), "little")
    return np.random.default_rng(seed)


def serve(
    maths: LoopMaths, theta: FloatArray, rows: SparseRows, allowed: BoolArray, mode: str, event_id: str
) -> Served:
    z = ranking.scores(theta, rows)
    k_allowed = int(allowed.sum())
    min_probability = maths.exploration_percentage / 100.0 / k_allowed
    policy = ranking.rank(z, event_rng(event_id), allowed=allowed, min_probability=min_probability)
    policy_choice = int(np.argmax(np.where(allowed, policy.probabilities, -1.0)))
    if mode == ONLINE:
        probabilities, chosen, probability = policy.probabilities, policy.action, policy.probability
    else:  # the baseline: the application's first action that is not excluded
        chosen = int(np.flatnonzero(allowed)[0])
        probabilities = np.zeros_like(policy.probabilities)
        probabilities[chosen] = 1.0
        probability = 1.0
    # Ties (the baseline's zeros) are broken by the policy's own preference, then by request order.
    others = sorted(
        (i for i in range(len(allowed)) if i != chosen),
        key=lambda i: (not allowed[i], -probabilities[i], -policy.probabilities[i], i),
    )
    return Served(
        probabilities=probabilities,
        chosen=chosen,
        probability=float(probability),
        policy_choice=policy_choice,
        min_probability=min_probability,
        order=[chosen, *others],
    )


def learn(
    maths: LoopMaths,
    theta: FloatArray,
    baseline: float,
    rows: SparseRows,
    allowed: BoolArray,
    chosen: int,
    min_probability: float,
    reward: float,
) -> float:
    """Applies one reward to `theta` in place (the caller's own copy, never the cached array);
    returns the baseline after it. FloatingPointError when the step would make theta non-finite."""
    z = ranking.scores(theta, rows)
    dz = ranking.logit_gradient(z, chosen, maths.objective, allowed=allowed, min_probability=min_probability)
    running = maths.baseline_kind == "running_mean"
    step = maths.learning_rate * (reward - (baseline if running else 0.0))
    indices, values = ranking.theta_gradient(rows, dz)
    if not np.all(np.isfinite(theta[indices] + step * values)):
        raise FloatingPointError("the update would make theta non-finite")
    np.add.at(theta, indices, step * values)
    return running_mean(baseline, [reward], maths.baseline_rate) if running else baseline
