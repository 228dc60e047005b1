"""A champion stuck near a poor action, a stream of its decisions and rewards through the API, and
the rollout chore run in process (as a worker's round runs it)."""

from __future__ import annotations

from collections.abc import Callable
from functools import partial
from typing import Any

from service.chores.runner import Chore, run
from service.rollout.chore import guard_champions, learn_and_score
from tests.engines import engine_for

# Hello World (one constant feature, three actions, +1 for the middle one) with a theta that gives
# the middle action 0.3, and a learning rate so small that the champion stays there.
STUCK = {"template": "hello_world", "theta": [[0.0, -0.15, 0.0]], "learning_rate": 1e-9}


def make_policy(client: Any, **fields: Any) -> str:
    r = client.post("/v1/policies", json={**STUCK, **fields})
    assert r.status_code == 201, r.text
    return str(r.json()["id"])


def play(client: Any, policy: str, n: int, reward: Callable[[int], float] | None = None) -> list[int]:
    """n sampled decisions, each rewarded (by default +1 for the middle action, -1 otherwise)."""
    r = client.post(f"/v1/policies/{policy}/decisions/batch", json={"states": [[1.0]] * n})
    assert r.status_code == 201, r.text
    made = r.json()["decisions"]
    actions = [d["heads"][0]["index"] for d in made]
    pay = reward or (lambda a: 1.0 if a == 1 else -1.0)
    rewards = [{"decision_id": d["id"], "reward": pay(a)} for d, a in zip(made, actions, strict=True)]
    r = client.post(f"/v1/policies/{policy}/rewards", json={"rewards": rewards})
    assert r.status_code == 200, r.text
    return actions


def sweep(database_url: str, batch: int = 500) -> int:
    """One round of the rollout chore, as a worker runs it (no settling: the test's rewards are in)."""
    learn = partial(learn_and_score, clip=10.0)
    guard = partial(guard_champions, clip=10.0)
    return run(engine_for(database_url), Chore("rollout", batch, (learn, guard)))
