"""Safe rollout's power and its guard's delay, through the real service and its chore.

The service's app (``create_app`` on a temporary SQLite file, migrated) in process, in a TestClient;
its rollout chore run in process after every round, as a worker's round runs it (no settling
margin). Each run is a fresh policy:

* **Power.** Hello World (``+1`` for the middle action, ``-1`` otherwise). The champion is the
  article's rule at a learning rate of 0.001 from a theta that gives the middle action 0.3: a
  learner that stays poor for thousands of rewards. The challenger is the recommended learner
  (``softmax_regression`` from theta = 0) with ``auto_promote``. Rounds of ``--round`` decisions
  (one batch decision request, one batch reward); printed: the sampled, rewarded decisions it took
  until the chore promoted it (the round's end), median and range over ``--runs`` runs. With
  ``--article-alpha A`` the challenger is the champion's own rule and theta at another learning
  rate (``{"learner": {"kind": "article"}, "learning_rate": A}``, start champion): only alpha
  differs.
* **Guard.** After that promotion (the guard ``{window: --window, confidence: 0.95}`` set before
  it, so the promotion arms it), ``--before`` more decisions at the same rewards (250 by default:
  the drop falls mid-window), then the reward drops for good: ``-1`` for every action. Printed:
  the decisions after the drop until the guard's rollback (to the round), median and range. Before
  the drop the new champion earns about 0.93 (``1 - 2 * 0.05 * 2 / 3``), the previous one's lower
  bound was about -0.5.

The service samples with its own generator, so runs differ by their draws, not by a seed.

Run::

    PYTHONPATH=$PWD .venv/bin/python bench/rollout.py [--runs 10] [--round 20] [--window 100]
    PYTHONPATH=$PWD .venv/bin/python bench/rollout.py --article-alpha 0.5
"""

from __future__ import annotations

import sys
from pathlib import Path

if sys.path and Path(sys.path[0] or ".").resolve() == Path(__file__).resolve().parent:
    sys.path[0] = str(Path(__file__).resolve().parents[1])

import argparse
import statistics
import tempfile
from collections.abc import Callable
from functools import partial
from typing import Any

from fastapi.testclient import TestClient

from service.app import create_app
from service.chores.runner import Chore, run
from service.config import Settings
from service.db import make_engine
from service.migrate import upgrade
from service.rollout.chore import guard_champions, learn_and_score

CHAMPION = {"template": "hello_world", "theta": [[0.0, -0.15, 0.0]], "learning_rate": 0.001}


def play(client: TestClient, policy: str, n: int, reward: Callable[[int], float]) -> None:
    made = client.post(f"/v1/policies/{policy}/decisions/batch", json={"states": [[1.0]] * n}).json()[
        "decisions"
    ]
    rewards = [{"decision_id": d["id"], "reward": reward(d["heads"][0]["index"])} for d in made]
    assert client.post(f"/v1/policies/{policy}/rewards", json={"rewards": rewards}).status_code == 200


def history(client: TestClient, policy: str) -> list[dict[str, Any]]:
    items: list[dict[str, Any]] = client.get(f"/v1/policies/{policy}/history").json()["items"]
    return items


def one_run(client: TestClient, chore: Callable[[], int], args: argparse.Namespace) -> tuple[int, int | None]:
    """(events to promotion, events after the drop to the guard's rollback, None if it did not)."""
    policy = client.post("/v1/policies", json=CHAMPION).json()["id"]
    guard = {"reward_range": [-1, 1], "rollback_guard": {"window": args.window, "confidence": 0.95}}
    assert client.patch(f"/v1/policies/{policy}/safe-rollout", json=guard).status_code == 200
    body: dict[str, Any] = {"start": "zeros", "auto_promote": True}
    if args.article_alpha is not None:
        body = {"learner": {"kind": "article"}, "learning_rate": args.article_alpha, "auto_promote": True}
    made = client.post(f"/v1/policies/{policy}/challengers", json=body)
    assert made.status_code == 201, made.text
    middle = lambda a: 1.0 if a == 1 else -1.0  # noqa: E731
    events = 0
    while not history(client, policy):
        if events >= args.max_events:
            raise SystemExit(f"no promotion after {events} events")
        play(client, policy, args.round, middle)
        events += args.round
        chore()
    for _ in range(args.before // args.round):
        play(client, policy, args.round, middle)
        chore()
    after = 0
    while len(history(client, policy)) < 2:
        if after >= args.max_events:
            return events, None
        play(client, policy, args.round, lambda a: -1.0)
        after += args.round
        chore()
    assert history(client, policy)[0]["trigger"] == "guard"
    return events, after


def summary(values: list[int]) -> str:
    return f"median {statistics.median(values):g}, range {min(values)}-{max(values)} ({len(values)} runs)"


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--runs", type=int, default=10)
    parser.add_argument("--round", type=int, default=20, help="decisions per round (the resolution)")
    parser.add_argument("--window", type=int, default=100, help="the guard's window")
    parser.add_argument(
        "--before", type=int, default=250, help="decisions between promotion and the drop (mid-window)"
    )
    parser.add_argument("--max-events", type=int, default=5000)
    parser.add_argument(
        "--article-alpha", type=float, help="the challenger: the champion's rule at this learning rate"
    )
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as folder:
        url = f"sqlite:///{folder}/rollout.db"
        upgrade(url)
        engine = make_engine(url)
        sweeps = (
            partial(learn_and_score, clip=10.0),
            partial(guard_champions, clip=10.0),
        )
        chore = partial(run, engine, Chore("rollout", 500, sweeps))
        with TestClient(create_app(Settings(database_url=url, log_level="warning"))) as client:
            results = [one_run(client, chore, args) for _ in range(args.runs)]
        engine.dispose()
    promoted = [p for p, _ in results]
    delays = [d for _, d in results if d is not None]
    who = "the recommended learner"
    if args.article_alpha is not None:
        who = f"the article rule at alpha {args.article_alpha:g}"
    print(f"challenger: {who}; events to promotion (rounds of {args.round}): {summary(promoted)}")
    missed = len(results) - len(delays)
    delay = summary(delays) if delays else "none"
    print(
        f"guard's rollback delay after the drop (window {args.window}): {delay}"
        + (f"; {missed} runs not rolled back within {args.max_events}" if missed else "")
    )


if __name__ == "__main__":
    main()
