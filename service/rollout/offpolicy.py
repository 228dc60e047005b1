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
* ``article``: ``theta += alpha min(w_t, C) r_t grad pr_{a_t}``, the step scaled by the weight
  (the rule is linear in it), with the challenger's own learning rate ``alpha`` (the champion's
  for one made before it had its own) and the policy's objective and derivative; with the
  challenger's own running-mean baseline ``b``, ``min(w_t, C) (r_t - b)``, then ``b`` moves on the
  reward unweighted; with its own reward model ``W``, the model's step (the natural one, from the
  state alone, unweighted; the doubly robust one's correction ``(r_t - qhat(a_t))`` weighted), then
  ``W`` fitted to the reward unweighted. The policy's own update does it all
  (service/policies/domain.py's ``apply_rewards`` with ``importance``): the baseline and the model
  estimate from the rewards whichever policy chose the actions, so only the action's step needs
  the weight.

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
from service.rl.learner import LearnerSettings, LearnerState
from service.rl.reward_model import DEFAULT_RATE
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


@dataclass(frozen=True)
class ControlVariates:
    """The article rule's baseline and reward model of a challenger, as a policy has them (the
    fields of service/policies/domain.py's LivePolicy): none of either by default."""

    baseline_kind: str = "none"
    baseline_rate: float = 0.1
    baseline_value: float = 0.0
    reward_model_kind: str = "none"
    reward_model_rate: float = DEFAULT_RATE
    reward_model_step: str = "natural"
    reward_model_weights: FloatArray | None = None  # W, theta's shape; None until it learns


class ChallengerModel:
    """The challenger's policy on its champion's layout: ``live`` is a LivePolicy holding the
    challenger's theta, learner, learner state, floor, baseline and reward model, and its article-rule
    learning rate (None: the champion's)."""

    def __init__(
        self,
        champion: LivePolicy,
        learner: LearnerSettings,
        min_probability: float,
        theta: FloatArray,
        learner_state: LearnerState | None,
        control: ControlVariates | None = None,
        learning_rate: float | None = None,
    ) -> None:
        control = control or ControlVariates()
        weights = control.reward_model_weights
        self.live = dataclasses.replace(
            champion,
            theta=np.array(theta, dtype=np.float64),
            learner=learner,
            learner_state=None if learner_state is None else learner_state.copy(),
            min_probability=min_probability,
            learning_rate=champion.learning_rate if learning_rate is None else learning_rate,
            baseline_kind=control.baseline_kind,
            baseline_rate=control.baseline_rate,
            baseline_value=control.baseline_value,
            reward_model_kind=control.reward_model_kind,
            reward_model_rate=control.reward_model_rate,
            reward_model_step=control.reward_model_step,
            reward_model_weights=None if weights is None else np.array(weights, dtype=np.float64),
        )

    @property
    def theta(self) -> FloatArray:
        return self.live.theta

    @property
    def learner_state(self) -> LearnerState | None:
        return self.live.learner_state

    @property
    def baseline_value(self) -> float:
        return self.live.baseline_value

    @property
    def reward_model_weights(self) -> FloatArray | None:
        return self.live.reward_model_weights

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
        """One importance-weighted update, the policy's own (``apply_rewards`` with the weight as
        its importance); False (and nothing changed) if it would not be finite."""
        masks: list[Any] | None = None if decision.allowed is None else [decision.allowed]
        try:
            self.live.apply_rewards([decision.state], [decision.actions], [decision.reward], masks, [weight])
        except InvalidInput:
            return False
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
