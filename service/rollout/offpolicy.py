"""A challenger learning off-policy from its champion's log: its probability of each logged action,
its importance weight, and its update (the same maths as a served policy's: service/rl and
service/policies/domain.py's LivePolicy, with the challenger's theta, learner and floor).

The weight of decision ``t`` is ``w_t = pi_t / mu_t``: ``pi_t`` the challenger's probability of the
logged joint action (each head's softmax over the decision's stored mask, then the challenger's
floor, the product over heads: what the challenger would have sampled), ``mu_t`` the logged
propensity (``decisions.probability``: the joint probability it was sampled with, or 1 for a
greedy decision). Learning uses ``min(w_t, C)``:

* ``softmax_regression`` and ``policy_gradient``: the example with importance ``min(w_t, C)`` in
  the normalised adaptive step (service/rl/learner.py: VW's importance-aware update, ``k -> w k``);
* ``article``: ``theta += alpha min(w_t, C) r_t grad pr_{a_t}``, i.e. the reward scaled by the
  weight (the rule is linear in it), with the policy's learning rate, objective and derivative and
  neither a baseline nor a reward model (a challenger has its own theta, not the champion's b or W).

Why a weight at all: an unweighted update learns from the champion's choices as if they were the
challenger's, which is right in expectation only for a challenger that samples as the champion
does (then ``w = 1``, and a challenger with the champion's settings and theta follows the
champion's updates exactly). Why the clip: a weight is at most ``1 / mu_min`` (60 for three actions
at VW's default floor), and one such step would undo many others; ``C`` bounds what one decision
can do, at a bias towards the champion's own choices that is small while the policies are close.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Protocol, TypeVar

import numpy as np

from service.errors import InvalidInput
from service.policies.interface import FloatArray, LivePolicy
from service.rl.learner import DenseLearner, LearnerSettings, LearnerState
from service.rollout.scoring import Scale, Scoreboard


@dataclass(frozen=True)
class LoggedDecision:
    """What a challenger reads of a rewarded decision."""

    id: str
    state: list[float]
    actions: list[int]
    probability: float
    mode: str | None
    allowed: list[list[int]] | None
    reward: float

    @property
    def sampled(self) -> bool:
        """Sampled (or made before modes were recorded, when greedy decisions were not told apart)."""
        return self.mode != "greedy"


class Logged(Protocol):
    """What the weight and the scores read of a rewarded decision, whoever logged it (a /v1
    policy's `LoggedDecision`, or a Personalizer loop's rank event: service/personalizer/challengers.py)."""

    @property
    def probability(self) -> float: ...  # mu: the logged propensity (1 for a greedy decision)

    @property
    def sampled(self) -> bool: ...  # scored only if sampled

    @property
    def reward(self) -> float: ...


D = TypeVar("D", bound=Logged)
D_contra = TypeVar("D_contra", bound=Logged, contravariant=True)


class OffPolicyModel(Protocol[D_contra]):
    """A challenger's policy: its probability of a decision's logged action, and its update."""

    def probability(self, decision: D_contra) -> float: ...

    def learn(self, decision: D_contra, weight: float) -> bool: ...


class ChallengerModel:
    """The challenger's policy on its champion's layout: ``live`` is a LivePolicy holding the
    challenger's theta, learner, learner state and floor."""

    def __init__(
        self,
        champion: LivePolicy,
        learner: LearnerSettings,
        min_probability: float,
        theta: FloatArray,
        learner_state: LearnerState | None,
    ) -> None:
        self.live = dataclasses.replace(
            champion,
            theta=np.array(theta, dtype=np.float64),
            learner=learner,
            learner_state=None if learner_state is None else learner_state.copy(),
            min_probability=min_probability,
            baseline_kind="none",
            baseline_value=0.0,
            reward_model_kind="none",
            reward_model_weights=None,
        )

    @property
    def theta(self) -> FloatArray:
        return self.live.theta

    @property
    def learner_state(self) -> LearnerState | None:
        return self.live.learner_state

    def probability(self, decision: LoggedDecision) -> float:
        """``pi(a_t | x_t)``: the challenger's probability of the logged joint action."""
        live = self.live
        phi = live.features(np.asarray([decision.state], dtype=np.float64))
        masks: list[Any] | None = None if decision.allowed is None else [decision.allowed]
        with np.errstate(all="ignore"):
            prs = live.math.distributions(live.theta, phi, live.allowed(masks, 1), live.floor)
        pi = 1.0
        for pr, a in zip(prs, decision.actions, strict=True):
            pi *= float(pr[0, a])
        return pi

    def learn(self, decision: LoggedDecision, weight: float) -> bool:
        """One importance-weighted update; False (and nothing changed) if it would not be finite."""
        live = self.live
        masks: list[Any] | None = None if decision.allowed is None else [decision.allowed]
        if not live.learner.normalized:
            try:
                live.apply_rewards([decision.state], [decision.actions], [weight * decision.reward], masks)
            except InvalidInput:
                return False
            return True
        phi = live.features(np.asarray([decision.state], dtype=np.float64))
        learner = DenseLearner(live.learner, live.math)
        state = learner.new_state() if live.learner_state is None else live.learner_state.copy()
        with np.errstate(over="ignore", invalid="ignore"):
            theta = learner.update(
                live.theta,
                state,
                phi,
                np.asarray([decision.actions], dtype=np.int64),
                [decision.reward],
                live.allowed(masks, 1),
                importance=[weight],
            )
        if not (np.all(np.isfinite(theta)) and np.all(np.isfinite(state.g2))):
            return False
        live.theta, live.learner_state = theta, state
        return True


def weight_of(model: OffPolicyModel[D], decision: D) -> float:
    """``w_t = pi_t / mu_t``, unclipped; infinite for a propensity that underflowed to 0 where the
    challenger has mass (the clip then bounds it), 0 where it has none."""
    pi = model.probability(decision)
    if decision.probability > 0.0:
        return pi / decision.probability
    return math.inf if pi > 0.0 else 0.0


def observe(model: OffPolicyModel[D], board: Scoreboard, scale: Scale, decision: D) -> tuple[float, bool]:
    """One rewarded decision, in the chore's order: the challenger's weight ``pi / mu`` at its theta
    before the decision, the scores (sampled decisions only), then its update with the clipped
    weight. The weight (unclipped), and whether the update was made (False: not finite, skipped)."""
    weight = weight_of(model, decision)
    if decision.sampled:
        board.add(scale, weight, decision.reward)
    return weight, model.learn(decision, min(weight, scale.clip))
