"""The loop's maths on one event: phi from the request's JSON, the ranking served, the update.

Pure numpy over service/rl (hashing.py, ranking.py); the database lives in service.py.

* Online: sample from the softmax of ``z_a = theta . phi(context, a)`` over the actions not
  excluded, mixed with the uniform distribution by ``eps = explorationPercentage / 100``
  (``min_probability = eps / K`` for the ``K`` allowed actions of this request).
* Apprentice and LoggingOnly: serve the application's baseline, its first action not excluded,
  with probability 1; the policy's own first choice is recorded so that agreement can be counted.
* The update (not in LoggingOnly), by the loop's learner (service/learners.py):
  ``softmax_regression`` (a new loop's) fits ``theta / lambda`` to the reward of the served action's
  features by the normalised adaptive step (service/rl/learner.py), so the scores are ``lambda``
  times predicted rewards; ``policy_gradient`` steps ``(R - b) grad log pr'_a`` the same way; the
  article's rule (loops stored before learners) is
  ``theta <- theta + alpha (R - b) grad_theta pr'_a`` (or ``grad log pr'_a``), with ``pr'`` the
  policy's floored softmax at the reward time's theta, for the action that was served. The loop's
  exploration is its ``explorationPercentage`` whatever the learner (VW's ``--epsilon``).
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from service.learners import settings_from_json
from service.rl import ranking
from service.rl.baseline import running_mean
from service.rl.hashing import Featurizer, HashedFeatures, SparseRows, flatten
from service.rl.learner import (
    LearnerSettings,
    LearnerState,
    sparse_policy_gradient_update,
    sparse_regression_update,
)
from service.rl.policy import BoolArray, FloatArray, Objective

ONLINE, APPRENTICE, LOGGING_ONLY = "Online", "Apprentice", "LoggingOnly"
ARTICLE_RULE = LearnerSettings(kind="article")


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
    learner: LearnerSettings = ARTICLE_RULE

    @property
    def exploration(self) -> float:
        """The exploration share (exploration_percentage as a fraction), shared among the allowed actions."""
        return self.exploration_percentage / 100.0

    @property
    def featurizer(self) -> Featurizer:
        return Featurizer(bits=self.bits, interactions=self.interactions)


MATHS_COLUMNS = (
    "bits", "interactions", "learning_rate", "objective", "baseline_kind", "baseline_rate",
    "exploration_percentage", "learner",
)  # fmt: skip
"""The loop's columns that its maths reads (a challenger's settings have the same names)."""


def maths_from(columns: Mapping[str, Any]) -> LoopMaths:
    """The maths of a loop's settings by their column names (MATHS_COLUMNS): a loop's, a
    challenger's (service/personalizer/rollout.py's SETTINGS), or the rank's read of its loop,
    which has no `learner` (it learns nothing: the article's rule stands in)."""
    return LoopMaths(
        bits=int(columns["bits"]),
        interactions=tuple((str(c), str(a)) for c, a in columns["interactions"]),
        learning_rate=float(columns["learning_rate"]),
        objective="log_probability" if columns["objective"] == "log_probability" else "probability",
        baseline_kind=str(columns["baseline_kind"]),
        baseline_rate=float(columns["baseline_rate"]),
        exploration_percentage=float(columns["exploration_percentage"]),
        learner=settings_from_json(columns.get("learner")),
    )


@dataclass(frozen=True)
class Served:
    probabilities: FloatArray  # per offered action, in the request's order
    chosen: int
    probability: float
    policy_choice: int  # the policy's most probable allowed action
    min_probability: float
    order: list[int]  # the ranking: chosen first, then by probability, excluded last


def hashed_of(
    context: Sequence[dict[str, Any]], actions: Sequence[dict[str, Any]]
) -> tuple[HashedFeatures, list[HashedFeatures], list[str]]:
    """A logged event's context and actions hashed (FeatureError for features that cannot be read),
    and its action ids."""
    hashed_actions = [HashedFeatures.of(flatten(a["features"])) for a in actions]
    return HashedFeatures.of(flatten(context)), hashed_actions, [str(a["id"]) for a in actions]


def rows_of(
    maths: LoopMaths, context: Sequence[dict[str, Any]], actions: Sequence[dict[str, Any]]
) -> SparseRows:
    """``phi(context, a)`` of each action (FeatureError for features that cannot be read)."""
    return maths.featurizer.rows(*hashed_of(context, actions))


def allowed_of(actions: Sequence[dict[str, Any]], excluded: Sequence[str]) -> BoolArray:
    """A logged event's actions that were not excluded, as a mask."""
    out = set(excluded)
    return np.array([str(a["id"]) not in out for a in actions])


def event_draw(event_id: str) -> float:
    """The rank's uniform draw in [0, 1), from its eventId (the high 53 bits of its BLAKE2b): the same
    eventId and theta give the same ranking, as Personalizer's sampling seeded by the eventId does.

    It was the first draw of a numpy generator seeded with that hash; making the generator (its
    SeedSequence) cost 50 microseconds a rank, a twentieth of a rank's whole time."""
    digest = int.from_bytes(hashlib.blake2b(event_id.encode(), digest_size=8).digest(), "little")
    return (digest >> 11) * 2.0**-53


def serve(
    maths: LoopMaths, theta: FloatArray, rows: SparseRows, allowed: BoolArray, mode: str, event_id: str
) -> Served:
    return serve_many(maths, theta, [rows], [allowed], mode, [event_id])[0]


def serve_many(
    maths: LoopMaths,
    theta: FloatArray,
    rows: Sequence[SparseRows],
    allowed: Sequence[BoolArray],
    mode: str,
    event_ids: Sequence[str],
) -> list[Served]:
    """`serve` for several requests of one loop: those with as many actions and allowed actions
    (the same floor) are sampled and ordered together, with one numpy call for all (a batch of the
    writer's). Each one is what it would be alone: the same scores, probabilities and draw."""
    return serve_scores(maths, [ranking.scores(theta, r) for r in rows], allowed, mode, event_ids)


def serve_scores(
    maths: LoopMaths,
    scores: Sequence[FloatArray],
    allowed: Sequence[BoolArray],
    mode: str,
    event_ids: Sequence[str],
) -> list[Served]:
    """`serve_many` from each request's scores ``z_a = theta . phi(context, a)``, for a caller that
    scores each request as soon as its phi is made (service/personalizer/ranks.py)."""
    served: list[Served | None] = [None] * len(scores)
    groups: dict[tuple[int, int], list[int]] = {}
    for i, (z_i, ok) in enumerate(zip(scores, allowed, strict=True)):
        groups.setdefault((int(z_i.shape[0]), int(np.count_nonzero(ok))), []).append(i)  # sum(): 1 us more
    for (k, k_allowed), members in groups.items():
        min_probability = ranking.shared_floor(maths.exploration, k_allowed)
        z = np.stack([scores[i] for i in members])
        mask = np.stack([allowed[i] for i in members])
        draws = np.array([event_draw(event_ids[i]) for i in members])
        policy, actions, joint = ranking.rank_many(z, draws, allowed=mask, min_probability=min_probability)
        policy_choices = np.argmax(np.where(mask, policy, -1.0), axis=1)
        if mode == ONLINE:
            shown, chosen, probability = policy, actions, joint
        else:  # the baseline: the application's first action that is not excluded
            chosen = np.argmax(mask, axis=1)
            shown = np.zeros_like(policy)
            shown[np.arange(len(members)), chosen] = 1.0
            probability = np.ones(len(members))
        # The ranking: the served action, then the allowed ones before the excluded, by probability;
        # ties (the baseline's zeros) broken by the policy's own preference, then by request order.
        index = np.broadcast_to(np.arange(k), shown.shape)
        order = np.lexsort((index, -policy, -shown, ~mask, index != chosen[:, None]), axis=-1)
        # Python numbers of the whole group at once (a tolist an array, not one conversion a value)
        chosen_l, probability_l, choices_l = chosen.tolist(), probability.tolist(), policy_choices.tolist()
        for row, (i, order_row) in enumerate(zip(members, order.tolist(), strict=True)):
            served[i] = Served(
                probabilities=shown[row],
                chosen=chosen_l[row],
                probability=probability_l[row],
                policy_choice=choices_l[row],
                min_probability=min_probability,
                order=order_row,
            )
    return [s for s in served if s is not None]


def learn(
    maths: LoopMaths,
    theta: FloatArray,
    baseline: float,
    rows: SparseRows,
    allowed: BoolArray,
    chosen: int,
    min_probability: float,
    reward: float,
    state: LearnerState | None = None,
    importance: float = 1.0,
) -> float:
    """Applies one reward to `theta` in place (the caller's own copy, never the cached array), and
    to the learner's `state` (required by a normalised learner); returns the baseline after it.
    FloatingPointError when the step would make theta non-finite (then neither changed).

    `importance`: the example's weight, for a challenger learning off-policy from the loop's log
    (service/personalizer/challengers.py): a normalised learner's importance-aware step
    (service/rl/learner.py), the article rule's step times it (the rule is linear in it). The
    baselines track the rewards unweighted (a baseline only centres the step). 1 changes nothing."""
    if maths.learner.normalized:
        if state is None:
            raise ValueError("a normalised learner needs its state")
        # the update touches only the weights of these features: those are saved, not 2^bits of them
        indices, values = (
            rows.row(chosen) if maths.learner.kind == "softmax_regression" else (rows.indices, rows.values)
        )
        touched = np.unique(indices)
        saved = (
            theta[touched],
            state.scale[touched],
            state.g2[touched],
            state.norm_sum,
            state.count,
            state.baseline,
        )
        if maths.learner.kind == "softmax_regression":
            sparse_regression_update(maths.learner, theta, state, indices, values, reward, importance)
        else:
            z = ranking.scores(theta, rows)
            dz = ranking.logit_gradient(
                z, chosen, "log_probability", allowed=allowed, min_probability=min_probability
            )
            per_entry = np.repeat(dz, np.diff(rows.starts))
            sparse_policy_gradient_update(
                maths.learner, theta, state, indices, values, per_entry, reward, importance
            )
        if not (np.all(np.isfinite(theta[touched])) and np.all(np.isfinite(state.g2[touched]))):
            theta[touched], state.scale[touched], state.g2[touched] = saved[:3]
            state.norm_sum, state.count, state.baseline = saved[3:]
            raise FloatingPointError("the update would make theta non-finite")
        return baseline
    z = ranking.scores(theta, rows)
    dz = ranking.logit_gradient(z, chosen, maths.objective, allowed=allowed, min_probability=min_probability)
    running = maths.baseline_kind == "running_mean"
    step = importance * maths.learning_rate * (reward - (baseline if running else 0.0))
    indices, values = ranking.theta_gradient(rows, dz)
    if not np.all(np.isfinite(theta[indices] + step * values)):
        raise FloatingPointError("the update would make theta non-finite")
    np.add.at(theta, indices, step * values)
    return running_mean(baseline, [reward], maths.baseline_rate) if running else baseline
