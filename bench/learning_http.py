"""bench/learning.py's learners over HTTP: the same figure as in process, through the real service.

Two checks against a real ``pgs serve`` (started here on a free port of 127.0.0.1, a temporary
SQLite file, stopped by its PID):

* ``/v1`` policies: a stream of the suite (``--stream``, default ``digits``) played through
  ``POST /v1/policies`` (no learner settings: the recommended default; one head over the features
  plus a bias, theta at zeros), ``POST .../decisions`` and ``POST /v1/decisions/{id}/reward``, against
  the same stream in process (bench/learning.py's ``DensePolicy``) over ``--seeds`` seeds. The service
  samples with its own generator, so its figure is compared in units of the in-process runs' sd:
  within 3 sd is "the same figure".
* Personalizer loops through Azure Personalizer's official SDK (``azure-cognitiveservices-
  personalizer``), unchanged, on ``food``-style rounds with raw calories (hundreds) as an action
  feature and deterministic rewards: 1 for the food the user type likes at that time of day (the
  best of a score additive in user type and time of day), else 0. A new loop at its defaults
  (explorationPercentage 20: at most 0.8 + 0.2 / 4 = 0.85 is reachable). Printed: the last-300
  mean reward after ``--rounds`` rounds, and VW's ``--cb_explore_adf --epsilon 0.2 -q ::`` on the
  same rounds in process.

Run::

    PYTHONPATH=$PWD .venv/bin/python bench/learning_http.py [--stream digits] [--seeds 5] [--rounds 1500]
"""

from __future__ import annotations

import sys
from pathlib import Path

if sys.path and Path(sys.path[0] or ".").resolve() == Path(__file__).resolve().parent:
    sys.path[0] = str(Path(__file__).resolve().parents[1])

import argparse
import statistics
from collections.abc import Sequence
from typing import Any

import numpy as np

from bench.learning import FOODS, STREAMS, TIMES, USERS, Round, Stream, VowpalWabbit, make, play
from bench.online import running_service


class PolicyOverHttp:
    def __init__(self, base: str, stream: Stream) -> None:
        import httpx

        self.client = httpx.Client(base_url=base, timeout=60.0)
        d = stream.rounds[0].context.shape[0]
        body = {
            "features": d, "bias": True, "init": {"distribution": "zeros"},
            "heads": [{"name": "a", "actions": [str(k) for k in range(stream.n_actions)]}],
        }  # fmt: skip
        created = self.client.post("/v1/policies", json=body)
        created.raise_for_status()
        self.policy_id: str = created.json()["id"]
        self.learner = created.json()["learner"]

    def choose(self, r: Round) -> tuple[int, Any]:
        answer = self.client.post(
            f"/v1/policies/{self.policy_id}/decisions", json={"state": r.context.tolist()}
        )
        answer.raise_for_status()
        body = answer.json()
        return int(body["heads"][0]["index"]), body["id"]

    def learn(self, token: Any, reward: float) -> None:
        self.client.post(f"/v1/decisions/{token}/reward", json={"reward": reward}).raise_for_status()


def food_rounds(seed: int, rounds: int) -> tuple[Stream, np.ndarray]:
    rng = np.random.default_rng(seed)
    # the food liked is the best of a score additive in user type and time of day, which a linear
    # model of user x food and time x food (-q ::) can represent
    score = rng.normal(size=(len(USERS), 1, len(FOODS))) + rng.normal(size=(1, len(TIMES), len(FOODS)))
    liked = np.argmax(score, axis=2)
    features = np.array([[cal] for _, _, cal in FOODS])
    out = []
    for _ in range(rounds):
        u, t = int(rng.integers(len(USERS))), int(rng.integers(len(TIMES)))
        r = (np.arange(len(FOODS)) == liked[u, t]).astype(np.float64)
        onehot = np.zeros(len(USERS) + len(TIMES))
        onehot[u], onehot[len(USERS) + t] = 1.0, 1.0
        out.append(
            Round(onehot, r, action_features=features, categorical={"user": USERS[u], "time": TIMES[t]})
        )
    return Stream("food_deterministic", len(FOODS), out), liked


def through_sdk(base: str, stream: Stream) -> list[float]:
    from azure.cognitiveservices.personalizer import PersonalizerClient
    from azure.cognitiveservices.personalizer.models import RankableAction, RankRequest
    from msrest.authentication import CognitiveServicesCredentials

    client = PersonalizerClient(  # type: ignore[no-untyped-call]
        base, CognitiveServicesCredentials("unused: auth is off")
    )
    actions = [
        RankableAction(id=name, features=[{"kind": kind, "calories": calories}])
        for name, kind, calories in FOODS
    ]
    index = {name: i for i, (name, _, _) in enumerate(FOODS)}
    rewards = []
    for t, r in enumerate(stream.rounds):
        assert r.categorical is not None
        context = [{"user": r.categorical["user"]}, {"time": r.categorical["time"]}]
        answer = client.rank(  # type: ignore[no-untyped-call]
            RankRequest(actions=actions, context_features=context, event_id=f"e{t}")
        )
        reward = float(r.rewards[index[answer.reward_action_id]])
        client.events.reward(answer.event_id, value=reward)  # type: ignore[no-untyped-call]
        rewards.append(reward)
    return rewards


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--stream", default="digits")
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--rounds", type=int, default=1500)
    args = parser.parse_args(argv)
    stream = STREAMS[args.stream](0)
    local = [play(make("softmax_regression", stream, seed), stream) for seed in range(args.seeds)]
    mean, sd = statistics.mean(local), statistics.stdev(local)
    food, _ = food_rounds(0, args.rounds)
    vw_rewards: list[float] = []

    class Recording(VowpalWabbit):
        def learn(self, token: Any, reward: float) -> None:
            vw_rewards.append(reward)
            super().learn(token, reward)

    play(Recording("--epsilon 0.2", food.n_actions, 0), food)
    with running_service() as service:
        over_http = PolicyOverHttp(service.base, stream)
        http_figure = play(over_http, stream)
        sdk_rewards = through_sdk(service.base, food)
    print(f"/v1 policies, stream {args.stream} (seed 0), learner {over_http.learner['kind']}:")
    print(f"  in process over {args.seeds} sampling seeds: {mean:.3f} (sd {sd:.3f})")
    print(f"  over HTTP: {http_figure:.3f} ({(http_figure - mean) / sd:+.1f} sd)")
    print(f"Personalizer SDK, {args.rounds} rounds of food with raw calories, a new loop at its defaults:")
    print(f"  last-300 mean reward {np.mean(sdk_rewards[-300:]):.3f}, progressive {np.mean(sdk_rewards):.3f}")
    print(f"  VW --cb_explore_adf --epsilon 0.2 -q :: in process: last-300 {np.mean(vw_rewards[-300:]):.3f}, "
          f"progressive {np.mean(vw_rewards):.3f}")  # fmt: skip


if __name__ == "__main__":
    main()
