"""Learning: a simulated application with a hidden preference per user type, through the loop's
rank and reward (the database included, without HTTP)."""

from __future__ import annotations

import numpy as np
import pytest

from service.personalizer.service import Personalizer, RankRequest

TYPES = ("sports", "news", "food", "tech")
ARTICLES = ("basketball", "election", "recipe", "gadget")
PREFERRED = dict(zip(TYPES, ARTICLES, strict=True))  # hidden from the loop
ACTIONS = [
    {"id": a, "features": [{"topic": a}, {"meta": {"length": float(n)}}]} for n, a in enumerate(ARTICLES, 1)
]


def _request(user: str, hour: int, event_id: str) -> RankRequest:
    context = [{"user": {"type": user}}, {"time": {"hour": hour / 24}}]
    return RankRequest(
        context=context, actions=ACTIONS, excluded=[], event_id=event_id, defer_activation=False
    )


@pytest.mark.slow
def test_progressive_reward_rises_well_above_uniform_and_each_type_gets_its_article_first(
    loops: Personalizer,
) -> None:
    rng = np.random.default_rng(7)
    rewards = []
    for t in range(300):
        user = TYPES[int(rng.integers(len(TYPES)))]
        result = loops.rank("", _request(user, int(rng.integers(24)), f"e{t}"))
        reward = 1.0 if result.reward_action_id == PREFERRED[user] else 0.0
        loops.reward("", result.event_id, reward)
        rewards.append(reward)
    uniform = 1 / len(ARTICLES)
    assert np.mean(rewards[:50]) < 0.5
    # With 20% exploration the best possible is 0.8 + 0.2 / 4 = 0.85.
    assert np.mean(rewards[-100:]) > 0.7 > 2.5 * uniform
    for user in TYPES:
        ranking = loops.rank("", _request(user, 12, f"final-{user}")).ranking
        most_probable = max(ranking, key=lambda r: float(r["probability"]))
        assert most_probable["id"] == PREFERRED[user]
        assert float(most_probable["probability"]) > 0.7
