"""Safe rollout's power on a Personalizer loop, through the real service and its chore.

The service's app (``create_app`` on a temporary SQLite file, migrated) in process, in a TestClient;
the loop challengers' sweep (service/personalizer/challengers.py) run after every round of
``--round`` rank-and-reward calls, with its settling margin passed (as a worker would run it 5 s
later). Each run is a fresh loop: two user types, three actions, one rewarded action per type
(reward 1, else 0). The loop serves uniformly (``--cb_explore_adf --epsilon 1``: value 1/3); the
challenger is ``--cb_explore_adf --epsilon 0.05`` from theta = 0 (value about 0.97 once learned),
with ``isAutoOptimizationEnabled``. Printed: the rank events until the chore promoted it (to the
round), median and range over ``--runs`` runs (each with its own eventIds, hence its own draws).

Run::

    PYTHONPATH=$PWD .venv/bin/python bench/loop_rollout.py [--runs 10] [--round 20]
"""

from __future__ import annotations

import sys
from pathlib import Path

if sys.path and Path(sys.path[0] or ".").resolve() == Path(__file__).resolve().parent:
    sys.path[0] = str(Path(__file__).resolve().parents[1])

import argparse
import statistics
import tempfile
from datetime import timedelta

import numpy as np
from fastapi.testclient import TestClient

from service.app import create_app
from service.config import Settings
from service.db import make_engine, make_sessionmaker, transaction, utcnow
from service.migrate import upgrade
from service.personalizer.chores import learn_and_score

BASE = "/personalizer/v1.0"
PREVIEW = "/personalizer/configurations/service?api-version=2022-09-01-preview"
BEST = {"a": "x", "b": "z"}
ACTIONS = [{"id": i, "features": [{"topic": i}]} for i in ("x", "y", "z")]


def one_run(run: int, round_size: int, limit: int) -> int | None:
    with tempfile.TemporaryDirectory() as directory:
        url = f"sqlite:///{directory}/pgs.db"
        upgrade(url)
        engine = make_engine(url)
        sessions = make_sessionmaker(engine)
        rng = np.random.default_rng(run)
        with TestClient(create_app(Settings(database_url=url))) as client:
            policy = {"name": "uniform", "arguments": "--cb_explore_adf --epsilon 1"}
            assert client.put(f"{BASE}/configurations/policy", json=policy).status_code == 200
            better = {"name": "greedy", "arguments": "--cb_explore_adf --epsilon 0.05"}
            assert client.post(f"{BASE}/challengers", json=better).status_code == 201
            config = client.get(PREVIEW).json()
            assert client.put(PREVIEW, json={**config, "isAutoOptimizationEnabled": True}).status_code == 200
            events = 0
            while events < limit:
                for _ in range(round_size):
                    user = "a" if rng.random() < 0.5 else "b"
                    body = {
                        "contextFeatures": [{"user": user}],
                        "actions": ACTIONS,
                        "eventId": f"r{run}-{events}",
                    }
                    chosen = client.post(f"{BASE}/rank", json=body).json()["rewardActionId"]
                    value = 1.0 if chosen == BEST[user] else 0.0
                    client.post(f"{BASE}/events/r{run}-{events}/reward", json={"value": value})
                    events += 1
                with transaction(sessions) as session:
                    learn_and_score(session, 10_000, clip=10.0, now=utcnow() + timedelta(seconds=60))
                if client.get(f"{BASE}/history").json()["value"]:
                    engine.dispose()
                    return events
        engine.dispose()
    return None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=10)
    parser.add_argument("--round", type=int, default=20)
    parser.add_argument("--limit", type=int, default=5000)
    args = parser.parse_args()
    found = []
    for r in range(args.runs):
        found.append(one_run(r, args.round, args.limit))
        print(f"run {r}: {found[-1] if found[-1] is not None else 'not promoted'}", flush=True)
    done = [n for n in found if n is not None]
    print(f"promoted in {len(done)} of {args.runs} runs (limit {args.limit} events)")
    if done:
        print(
            f"events to the automatic promotion: median {statistics.median(done):g}, "
            f"range {min(done)}-{max(done)}"
        )


if __name__ == "__main__":
    main()
