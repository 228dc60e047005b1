"""CPU time per decision and per reward, in process: no HTTP server, no client; two trees in turn.

The service's ASGI application (`create_app(tune_gc=True)`, as `pgs serve` builds it) on a fresh
SQLite file is called directly with ``--concurrency`` requests in flight (bench/batch_cpu.py's
driver, for single decisions and rewards): a Hello World policy's ``POST .../decisions`` and
``POST /v1/decisions/{id}/reward``, and with ``--sizes`` a policy of that many parameters
(features + bias, 100 actions, bench/harness.py's sized policy). It prints the process's CPU time
(every thread: the writer's COMMIT too) per request. What it leaves out (uvicorn, httptools, the
client) is the same for every tree, so it gives the service's own share, without the noise of a
load generator on the same cores.

With ``--old-tree DIR`` each round runs this tree and DIR's (its own .venv) in turn, each in a
fresh process, and prints the medians and their ratio: on a shared machine only figures taken in
the same run compare.

    .venv/bin/python bench/hot_cpu.py [--old-tree DIR] [--rounds 5] [--requests 200] [--sizes 100000]
"""

from __future__ import annotations

import os
import sys

# Run as `python bench/hot_cpu.py`, this folder is sys.path[0], and its http.py would shadow the
# standard library's `http` package (which starlette imports): drop it, as bench/http.py does.
if sys.path and os.path.realpath(sys.path[0] or os.curdir) == os.path.dirname(os.path.realpath(__file__)):
    sys.path.pop(0)

import argparse
import asyncio
import cProfile
import importlib.util
import json
import math
import statistics
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Any

import orjson

HERE = Path(__file__).resolve().parent.parent


def _load_harness() -> Any:
    """This checkout's bench/harness.py, read from beside this file: a child for --old-tree has DIR
    first on sys.path, and DIR's bench/ may predate what is used here (`service_in_process`,
    `asgi_post`)."""
    spec = importlib.util.spec_from_file_location("_hot_cpu_harness", Path(__file__).with_name("harness.py"))
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


harness = _load_harness()


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--concurrency", type=int, default=16, help="requests in flight (default 16)")
    parser.add_argument(
        "--requests", type=int, default=200, help="measured requests per client (default 200)"
    )
    parser.add_argument("--sizes", default="", help="parameter counts of sized policies, e.g. 100000")
    parser.add_argument("--rounds", type=int, default=3, help="rounds, the trees in turn (default 3)")
    parser.add_argument("--old-tree", type=Path, help="also run the checkout in DIR (its own .venv)")
    parser.add_argument("--one", action="store_true", help=argparse.SUPPRESS)  # a child: one run, JSON
    parser.add_argument(
        "--profile",
        type=Path,
        help="one run of this tree, its measured requests in a cProfile (CPU time) here",
    )
    args = parser.parse_args(argv)
    if args.one or args.profile:
        workdir = Path(tempfile.mkdtemp(prefix="pgs-hot-cpu-"))
        os.environ["PGS_DATABASE_URL"] = f"sqlite:///{workdir / 'pgs.db'}"
        os.environ["PGS_LOG_LEVEL"] = "warning"
        print(json.dumps(asyncio.run(_run(args))))
        return
    trees = {"new": HERE, **({"old": args.old_tree.resolve()} if args.old_tree else {})}
    results: dict[str, list[dict[str, float]]] = {name: [] for name in trees}
    for round_ in range(args.rounds):
        # Each round the other tree first: a tree run first must not carry the cost of going first.
        for name, tree in list(trees.items()) if round_ % 2 == 0 else list(trees.items())[::-1]:
            child = [
                str(tree / ".venv/bin/python"),
                str(Path(__file__).resolve()),
                "--one",
                "--concurrency",
                str(args.concurrency),
                "--requests",
                str(args.requests),
                "--sizes",
                args.sizes,
            ]
            env = {**os.environ, "PYTHONPATH": str(tree)}
            out = subprocess.run(child, cwd=tree, env=env, check=True, capture_output=True, text=True).stdout
            results[name].append(json.loads(out.strip().splitlines()[-1]))
            figures = ", ".join(f"{k} {v:.0f}" for k, v in results[name][-1].items())
            print(
                f"round {round_ + 1} {name}: {figures} (load {os.getloadavg()[0]:.1f})",
                file=sys.stderr,
                flush=True,
            )
    print(f"us of CPU per request, medians of {args.rounds} rounds")
    for key in results["new"][0]:
        new = statistics.median(r[key] for r in results["new"])
        line = f"  {key:24s} new {new:7.0f}"
        if "old" in results:
            old = statistics.median(r[key] for r in results["old"])
            line += f"  old {old:7.0f}  new/old {new / old:.3f}"
        print(line)


async def _run(args: argparse.Namespace) -> dict[str, float]:
    async with harness.service_in_process() as app:
        figures: dict[str, float] = {}
        _, created = await harness.asgi_post(app, "/v1/policies", {"template": "hello_world"})
        await _measure(app, args, orjson.loads(created)["id"], {"state": [1.0]}, "hello", figures)
        for size in filter(None, args.sizes.split(",")):
            features = int(size) // 100 - 1
            actions = [f"a{i}" for i in range(100)]
            spec = {"name": f"bench-{features}", "features": features, "feature_map": "identity",
                    "bias": True, "heads": [{"name": "action", "actions": actions}],
                    "init": {"seed": 1}}  # fmt: skip
            _, created = await harness.asgi_post(app, "/v1/policies", spec)
            state = {"state": [round(0.5 + 0.4 * math.sin(i), 3) for i in range(features)]}
            await _measure(app, args, orjson.loads(created)["id"], state, size, figures)
    return figures


async def _measure(app: Any, args: argparse.Namespace, policy: str, state: Any, label: str,
                   figures: dict[str, float]) -> None:  # fmt: skip
    path = f"/v1/policies/{policy}/decisions"
    decided: list[str] = []

    async def decide(requests: int) -> None:
        for _ in range(requests):
            status, answer = await harness.asgi_post(app, path, state)
            if status != 201:
                sys.exit(f"decision answered {status}: {answer[:300]!r}")
            decided.append(orjson.loads(answer)["id"])

    async def reward(ids: list[str]) -> None:
        for decision in ids:
            status, answer = await harness.asgi_post(app, f"/v1/decisions/{decision}/reward", {"reward": 1.0})
            if status != 200:
                sys.exit(f"reward answered {status}: {answer[:300]!r}")

    c, n = args.concurrency, args.requests
    await asyncio.gather(*(decide(5) for _ in range(c)))  # warm-up
    await asyncio.gather(*(reward(decided[i::c]) for i in range(c)))
    decided.clear()
    profile = cProfile.Profile(time.process_time) if args.profile else None
    if profile is not None:
        profile.enable()
    cpu, times = time.process_time(), os.times()
    await asyncio.gather(*(decide(n) for _ in range(c)))
    figures[f"decision@{label}"] = (time.process_time() - cpu) / (c * n) * 1e6
    figures[f"decision@{label} system"] = (os.times().system - times.system) / (c * n) * 1e6
    cpu, times = time.process_time(), os.times()
    await asyncio.gather(*(reward(decided[i::c]) for i in range(c)))
    figures[f"reward@{label}"] = (time.process_time() - cpu) / len(decided) * 1e6
    figures[f"reward@{label} system"] = (os.times().system - times.system) / len(decided) * 1e6
    if profile is not None:
        profile.disable()
        profile.dump_stats(f"{args.profile}.{label}")


if __name__ == "__main__":
    main()
