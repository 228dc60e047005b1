"""Personalizer reward against rank: the process's CPU time a call, through TestClient, old tree and new.

Each round runs, in a fresh process and on a fresh SQLite file (its loop at the defaults: the
recommended learner, 18 bits), ``--n`` ranks (the eventIds ``e0``, ``e1``, ... given, so that the
draws, hence the choices and theta, are the same in every tree) and then a reward for each, 1 for
every other event and 0 for the rest, all on one loop, through FastAPI's TestClient as the tests
call the service; it prints the CPU milliseconds (``time.process_time``: every thread of the process)
a rank and a reward, after a warm-up of 20 of each. Two bodies: ``small`` (the tests': a context of
one categorical feature, three actions of two features) and ``large`` (bench/personalizer.py's: 10
actions of 20 numeric features, 20 context features; about 4,400 weights a reward).

``--old-tree DIR`` (a checkout of the commit to compare with, e.g. ``git worktree add --detach
/tmp/old main``; its ``.venv`` if it has one, else this one's) runs the same rounds there,
alternating old and new (this machine is shared: the ratio of rounds seconds apart is the figure),
and prints the medians side by side with new / old; it also checks that both trees end with the
same theta, learner state and version (the learning must be identical, bit for bit).

    .venv/bin/python bench/personalizer_reward.py --old-tree /tmp/old [--n 200] [--rounds 3]

``--profile FILE`` profiles this tree's rewards (cProfile in the threads that run them, by thread CPU
time) and prints the top functions.
"""

from __future__ import annotations

import os
import sys

# Run as a script, this folder is sys.path[0] and bench/http.py would shadow the standard library's
# `http`: put the repository measured there instead (--child: the tree given, maybe another checkout).
if sys.path and os.path.realpath(sys.path[0] or os.curdir) == os.path.dirname(os.path.realpath(__file__)):
    sys.path[0] = os.path.dirname(os.path.dirname(os.path.realpath(__file__)))
if "--child" in sys.argv:
    sys.path.insert(0, sys.argv[sys.argv.index("--child") + 1])

import argparse
import hashlib
import json
import statistics
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Any

HERE = os.path.dirname(os.path.realpath(__file__))
BASE = "/personalizer/v1.0"
WARMUP = 20


def body(kind: str, i: int) -> dict[str, Any]:
    """Rank ``i``'s body: the tests' small one (four user types in turn) or bench/personalizer.py's."""
    if kind == "small":
        return {
            "contextFeatures": [{"user": {"type": "abcd"[i % 4]}}],
            "actions": [
                {"id": a, "features": [{"topic": a}, {"size": {"n": float(k + 1)}}]}
                for k, a in enumerate("xyz")
            ],
        }
    context = {f"c{j}": round((i * 7 + j * 13) % 100 / 100, 2) for j in range(20)}
    items = [{f"f{j}": round((k * 31 + j * 17) % 100 / 100, 2) for j in range(20)} for k in range(10)]
    return {
        "contextFeatures": [{"user": context}],
        "actions": [{"id": f"a{k}", "features": [{"item": item}]} for k, item in enumerate(items)],
    }


def child(tree: str, kind: str, n: int, profile: str | None) -> dict[str, Any]:
    """One round in this process (sys.path starts at `tree`): CPU ms a rank and a reward, and the
    loop's final theta, learner state and version."""
    import cProfile
    import pstats

    from fastapi.testclient import TestClient
    from sqlalchemy import create_engine, text

    import service
    from service.app import create_app
    from service.config import Settings
    from service.migrate import upgrade
    from service.personalizer.service import Personalizer

    assert os.path.realpath(service.__file__).startswith(os.path.realpath(tree)), service.__file__
    profiler = cProfile.Profile(time.thread_time) if profile else None
    if profiler is not None:  # the reward route runs in a worker thread: profile it there
        unprofiled = Personalizer.reward

        def profiled(self: Personalizer, owner: str, event_id: str, value: float) -> None:
            profiler.enable()
            try:
                unprofiled(self, owner, event_id, value)
            finally:
                profiler.disable()

        Personalizer.reward = profiled  # type: ignore[method-assign]
    with tempfile.TemporaryDirectory() as tmp:
        url = f"sqlite:///{tmp}/pgs.db"
        upgrade(url)
        app = create_app(Settings(database_url=url, log_level="warning"))
        with TestClient(app) as client:

            def rank(i: int) -> str:
                response = client.post(f"{BASE}/rank", json={**body(kind, i), "eventId": f"e{i}"})
                assert response.status_code == 201, response.text
                return str(response.json()["eventId"])

            def reward(event_id: str, i: int) -> None:
                response = client.post(f"{BASE}/events/{event_id}/reward", json={"value": float(i % 2)})
                assert response.status_code == 204, response.text

            for i in range(WARMUP):
                reward(rank(i), i)
            cpu = time.process_time()
            events = [rank(i) for i in range(WARMUP, WARMUP + n)]
            rank_cpu = time.process_time() - cpu
            cpu = time.process_time()
            for i, event_id in enumerate(events):
                reward(event_id, i)
            reward_cpu = time.process_time() - cpu
        engine = create_engine(url)
        with engine.connect() as conn:
            theta, state, version = conn.execute(
                text("SELECT theta, learner_state, version FROM personalizer_loops")
            ).one()
        engine.dispose()
    if profiler is not None and profile:
        profiler.dump_stats(profile)
        pstats.Stats(profile).sort_stats("tottime").print_stats(25)
    return {
        "rank_ms": 1e3 * rank_cpu / n,
        "reward_ms": 1e3 * reward_cpu / n,
        "theta": hashlib.sha256(bytes(theta)).hexdigest()[:16],
        "state": hashlib.sha256(bytes(state or b"")).hexdigest()[:16],
        "version": int(version),
    }


def run(tree: Path, kind: str, n: int, profile: Path | None = None) -> dict[str, Any]:
    """`child` in a process of its own, with the tree's interpreter (or this one's)."""
    python = tree / ".venv" / "bin" / "python"
    command = [str(python if python.exists() else sys.executable), __file__, "--child", str(tree)]
    command += ["--body", kind, "--n", str(n)] + (["--profile", str(profile)] if profile else [])
    env = {**os.environ, "PGS_LOG_LEVEL": "warning", "PYTHONWARNINGS": "ignore"}
    out = subprocess.run(command, cwd=tree, env=env, capture_output=True, text=True, check=False)
    if out.returncode != 0:
        raise SystemExit(f"the round in {tree} failed:\n{out.stderr[-3000:]}")
    *printed, last = out.stdout.strip().splitlines()
    if printed:
        print("\n".join(printed))
    result: dict[str, Any] = json.loads(last)
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="CPU a Personalizer reward and rank, old tree and new.")
    parser.add_argument("--child", metavar="TREE", help=argparse.SUPPRESS)
    parser.add_argument("--n", type=int, default=200, help="ranks, then rewards, a round")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--body", choices=("small", "large", "both"), default="both")
    parser.add_argument("--old-tree", type=Path, help="a checkout to compare with (same run, alternating)")
    parser.add_argument("--profile", type=Path, help="cProfile this tree's rewards (one round) to this file")
    args = parser.parse_args(argv)
    if args.child:
        print(json.dumps(child(args.child, args.body, args.n, str(args.profile) if args.profile else None)))
        return 0
    new = Path(HERE).parent
    if args.profile:
        print(run(new, "small" if args.body == "both" else args.body, args.n, args.profile))
        return 0
    trees = ([("old", args.old_tree.resolve())] if args.old_tree else []) + [("new", new)]
    kinds = ("small", "large") if args.body == "both" else (args.body,)
    print(f"{args.n} ranks then {args.n} rewards a round, {args.rounds} rounds a tree; {os.cpu_count()} CPUs")
    print(f"load before: {os.getloadavg()[0]:.2f}")
    print("| body | tree | rank CPU ms | reward CPU ms | reward / rank |")
    print("|---|---|---:|---:|---:|")
    same = True
    for kind in kinds:
        results: dict[str, list[dict[str, Any]]] = {name: [] for name, _ in trees}
        for _ in range(args.rounds):
            for name, tree in trees:
                results[name].append(run(tree, kind, args.n))
        medians = {
            name: {k: statistics.median(r[k] for r in rs) for k in ("rank_ms", "reward_ms")}
            for name, rs in results.items()
        }
        for name, m in medians.items():
            ratio = m["reward_ms"] / m["rank_ms"]
            print(f"| {kind} | {name} | {m['rank_ms']:.2f} | {m['reward_ms']:.2f} | {ratio:.2f} |")
        if args.old_tree:
            old, now = medians["old"], medians["new"]
            print(
                f"| {kind} | new / old | {now['rank_ms'] / old['rank_ms']:.2f} | "
                f"{now['reward_ms'] / old['reward_ms']:.2f} | |"
            )
            ends = {(r["theta"], r["state"], r["version"]) for rs in results.values() for r in rs}
            same = same and len(ends) == 1
            print(f"| {kind} | learned | {'identical' if len(ends) == 1 else f'DIFFERENT: {ends}'} | | |")
    print(f"load after: {os.getloadavg()[0]:.2f}")
    return 0 if same else 1


if __name__ == "__main__":
    raise SystemExit(main())
