"""In-process streams for rollout's maths: a champion (service/policies/domain.py's LivePolicy, the
served policy's own maths) decides and learns, and a challenger watches its log through
service/rollout/offpolicy.py's `observe`, exactly as the chore does row by row."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from service.policies.domain import LivePolicy
from service.rl.learner import LearnerSettings
from service.rollout.offpolicy import ChallengerModel, LoggedDecision, observe
from service.rollout.scoring import Scale, Scoreboard

Reward = Callable[[np.random.Generator, list[float], list[int], int], float]  # rng, state, actions, step


def champion(
    learner: LearnerSettings,
    *,
    features: int = 2,
    actions: int = 3,
    theta: np.ndarray | None = None,
    min_probability: float = 0.0,
    learning_rate: float = 0.1,
    bias: bool = True,
) -> LivePolicy:
    """A policy on ``features`` numbers (and a constant 1 last, with ``bias``), one head."""
    head = {"name": "a", "actions": [f"a{i}" for i in range(actions)]}
    n = features + bias
    return LivePolicy(
        id="champion", version=0, state_size=features, feature_map="identity", bias=bias,
        n_features=n, heads=[head], learning_rate=learning_rate, objective="probability",
        derivative="analytic", theta=np.zeros((n, actions)) if theta is None else np.array(theta),
        learner=learner, min_probability=min_probability,
    )  # fmt: skip


@dataclass
class Run:
    weights: list[float] = field(default_factory=list)
    promoted_at: int | None = None  # the first event (1-based) at which the rule allowed promotion


def run(
    live: LivePolicy,
    model: ChallengerModel,
    reward: Reward,
    *,
    steps: int,
    seed: int,
    scale: Scale,
    confidence: float = 0.95,
    rule: str = "lower_vs_upper",
    greedy_share: float = 0.0,
    stop_at_promotion: bool = True,
) -> tuple[Run, Scoreboard]:
    rng = np.random.default_rng(seed)
    board = Scoreboard.new(confidence)
    out = Run()
    for step in range(steps):
        state = rng.normal(size=live.state_size).tolist()
        greedy = bool(rng.random() < greedy_share)
        _, _, actions, joints = live.decide([state], [greedy], rng)
        a = [int(x) for x in actions[0]]
        r = reward(rng, state, a, step)
        logged = LoggedDecision(str(step), state, a, 1.0 if greedy else float(joints[0]),
                                "greedy" if greedy else "sample", None, r)  # fmt: skip
        weight, _ = observe(model, board, scale, logged)
        out.weights.append(weight)
        live.apply_rewards([state], [a], [r])
        if out.promoted_at is None and board.eligible(scale, rule):
            out.promoted_at = board.events
            if stop_at_promotion:
                break
    return out, board
