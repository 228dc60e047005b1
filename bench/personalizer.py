"""Personalizer benchmark: rank calls per second against the bare endpoint (bench/harness.py), same run.

Each rank offers 10 actions of 20 numeric features each and 20 context features (no eventId: the
service generates one), at concurrency 16 (`--concurrency`), from `wrk` where it is installed, as
bench/harness.py chooses (`--client auto`, the default: wrk costs far less CPU a request than a Python
client, and on a machine of two cores the client's CPU is taken from the servers'), else from
bench/harness.py's asyncio client (one process, keep-alive connections). The bare endpoint is
bench/harness.py's `POST /echo` on a tiny FastAPI app: what uvicorn + FastAPI cost with nothing behind
them. Both servers run on this machine, on free ports of 127.0.0.1, and are stopped by PID at the
end. The figure printed is rank req/s as a ratio of the bare req/s (Personalizer documented about
2,000 events/s per resource).
After the run, the events logged in the database are counted against the 201 answers: every
answered rank must be durably there.

    PYTHONPATH=$PWD .venv/bin/python -m bench.personalizer --duration 10

`--slots 3` adds a phase of multi-slot ranks (`POST /personalizer/v1.1-preview.1/multislot/rank`,
the same 10 actions and context, 3 slots each with a feature of its own and its own baseline),
reported beside single-slot rank, its events counted as well (personalizer_slot_events).

`--old-tree DIR` measures another checkout's service too (its own .venv, a fresh SQLite file of its
own), its rank phase right after this checkout's in each of `--rounds` rounds, the first of the
two alternating by round, after the round's bare phase; every phase prints the server's CPU, as a
share of a core and per request (robust to the machine's load where rates are not). `--spy DIR`
records each measured rank phase with py-spy (raw collapsed stacks, every thread).

`--in-process` measures the service's own work instead: the ASGI application called directly by
`--concurrency` tasks in this process (no HTTP, no client), printing ranks/s and the process's CPU
time a rank; with `--profile FILE` under cProfile (stats written to FILE, the top printed).
"""

from __future__ import annotations

import os
import sys

# As bench/harness.py: run as a script, this folder is sys.path[0] and bench/http.py would shadow
# the standard library's `http`. Put the repository there instead, where bench.harness is found.
if sys.path and os.path.realpath(sys.path[0] or os.curdir) == os.path.dirname(os.path.realpath(__file__)):
    sys.path[0] = os.path.dirname(os.path.dirname(os.path.realpath(__file__)))

import argparse
import asyncio
import cProfile
import json
import pstats
import shutil
import sqlite3
import tempfile
import time
from pathlib import Path

import numpy as np
from starlette.types import Message

from bench.harness import (
    DECISION_BODY,
    WRK_MISSING,
    Phase,
    Server,
    Target,
    load_generator,
    log,
    run_phase,
    service_trees,
    start_bare,
    tree_service,
)


def rank_body(
    actions: int = 10, action_features: int = 20, context_features: int = 20, slots: int = 0
) -> bytes:
    """A rank's body; with `slots`, a multi-slot rank's (slot k: a feature of its own, baseline a<k>)."""
    rng = np.random.default_rng(0)
    body: dict[str, object] = {
        "contextFeatures": [
            {"user": {f"c{j}": round(float(rng.random()), 4) for j in range(context_features)}}
        ],
        "actions": [
            {
                "id": f"a{i}",
                "features": [
                    {"item": {f"f{j}": round(float(rng.random()), 4) for j in range(action_features)}}
                ],
            }
            for i in range(actions)
        ],
    }
    if slots:
        body["slots"] = [
            {"id": f"s{k}", "features": [{"slot": {"position": float(k + 1)}}], "baselineAction": f"a{k}"}
            for k in range(slots)
        ]
    return json.dumps(body).encode()


MULTI_SLOT_PATH = "/personalizer/v1.1-preview.1/multislot/rank"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Rank calls per second against the bare endpoint.")
    parser.add_argument("--concurrency", type=int, default=16)
    parser.add_argument("--duration", type=float, default=10.0)
    parser.add_argument("--warmup", type=float, default=2.0)
    parser.add_argument(
        "--client",
        choices=("auto", "wrk", "python"),
        default="auto",
        help="load generator: wrk if installed (auto), or bench/harness.py's asyncio client",
    )
    parser.add_argument(
        "--slots", type=int, default=0,
        help="also measure multi-slot ranks of this many slots (same actions and context), after single-slot",
    )  # fmt: skip
    parser.add_argument(
        "--old-tree", type=Path, metavar="DIR",
        help="also measure the service of another checkout (its .venv), in turn with this one's, every round",
    )  # fmt: skip
    parser.add_argument("--rounds", type=int, default=1, help="rounds (bare, then each tree's rank)")
    parser.add_argument("--spy", type=Path, metavar="DIR", help="py-spy each measured rank phase into DIR")
    parser.add_argument("--in-process", action="store_true", help="call the ASGI app in this process")
    parser.add_argument("--profile", type=Path, help="with --in-process: cProfile stats to this file")
    args = parser.parse_args(argv)
    if args.in_process:
        return in_process(args.concurrency, args.duration, args.profile, args.slots)
    if args.old_tree is not None and not (args.old_tree / ".venv" / "bin" / "python").exists():
        parser.error(f"--old-tree: no {args.old_tree}/.venv/bin/python (run make setup there)")
    if args.client == "wrk" and shutil.which("wrk") is None:
        print(WRK_MISSING, file=sys.stderr)
        return 2
    if args.spy is not None:
        args.spy.mkdir(parents=True, exist_ok=True)
    workdir = Path(tempfile.mkdtemp(prefix="pgs-bench-personalizer-"))
    trees = service_trees(args.old_tree)
    gen = load_generator(args.client, args.concurrency, 1, workdir)
    servers: list[Server] = []
    services: dict[str, Server] = {}
    rounds: list[dict[str, Phase]] = []
    loads: list[float] = []  # the load average at each round's end
    try:
        for label, (python, tree) in trees.items():
            url = f"sqlite:///{workdir / f'pgs-{label}.db'}"
            services[label] = tree_service(label, python, tree, url, workdir)
            servers.append(services[label])
        bare = start_bare(workdir)
        servers.append(bare)
        for server in servers:
            server.wait_ready()
        for number in range(args.rounds):
            if args.rounds > 1:
                log(f"round {number + 1} of {args.rounds} (load average {os.getloadavg()[0]:.1f})")
            phases = {"bare": run_phase(
                "bare", gen, Target(bare.base, "/echo", DECISION_BODY), bare, args.warmup, args.duration
            )}  # fmt: skip
            # The trees in turn, the first one alternating between rounds: neither always runs first.
            order = list(services) if number % 2 == 0 else list(reversed(services))
            for label in order:
                server = services[label]
                kinds = [("rank", "/personalizer/v1.0/rank", rank_body())]
                if args.slots:
                    kinds.append(("multi-slot", MULTI_SLOT_PATH, rank_body(slots=args.slots)))
                for kind, path, body in kinds:
                    name = kind if label == "new" else f"old-{kind}"
                    phases[name] = run_phase(
                        name, gen, Target(server.base, path, body), server, args.warmup, args.duration,
                        args.spy if kind == "rank" else None,
                    )  # fmt: skip
            rounds.append(phases)
            loads.append(os.getloadavg()[0])
    finally:
        for server in reversed(servers):
            server.stop()
    logged = {label: count_events(workdir / f"pgs-{label}.db") for label in services}
    shutil.rmtree(workdir, ignore_errors=True)
    print(f"client: {gen.name}, concurrency {args.concurrency}, {os.cpu_count()} CPUs")
    ok = True
    for number, phases in enumerate(rounds):
        bare_phase = phases["bare"]
        print(f"round {number + 1}, load average {loads[number]:.1f} at its end")
        print(f"  bare: {bare_phase.rps:.0f} req/s (p50 {bare_phase.p50_ms:.1f} ms, "
              f"p99 {bare_phase.p99_ms:.1f} ms){cpu_note(bare_phase)}")  # fmt: skip
        ok = ok and bare_phase.non_2xx == 0
        for name, phase in phases.items():
            if name == "bare":
                continue
            label = "old" if name.startswith("old-") else "new"
            which = f" ({label} tree)" if len(services) > 1 else ""
            kind = name.removeprefix("old-")
            kind = kind if kind == "rank" else f"multi-slot rank, {args.slots} slots"
            print(
                f"  {kind}{which}: {phase.rps:.0f} req/s (p50 {phase.p50_ms:.1f} ms, "
                f"p99 {phase.p99_ms:.1f} ms), {phase.rps / bare_phase.rps:.1%} of bare{cpu_note(phase)}; "
                f"statuses {phase.statuses}"
            )
            ok = ok and phase.non_2xx == 0
    for label in services:
        for kind, table in (("rank", "events"), ("multi-slot", "slot_events")):
            name = kind if label == "new" else f"old-{kind}"
            answered = sum(n for p in rounds if name in p for c, n in p[name].statuses.items() if c == "201")
            if kind == "multi-slot" and not args.slots:
                continue
            which = f" ({label} tree)" if len(services) > 1 else ""
            print(f"{kind} events logged{which}: {logged[label][table]} (the measured phases answered "
                  f"{answered} with 201, plus the warm-ups')")  # fmt: skip
            ok = ok and logged[label][table] >= answered
    if args.spy is not None:
        print(f"py-spy profiles (raw collapsed stacks) in {args.spy}")
    return 0 if ok else 1


def cpu_note(phase: Phase) -> str:
    """The server's CPU in the phase, as a share of a core and per request."""
    if phase.server_cpu_pct is None or phase.rps <= 0:
        return ""
    per_request_us = 1e4 * phase.server_cpu_pct / phase.rps  # % of a core: 1e-2 s a second
    return f", server CPU {phase.server_cpu_pct:.0f} % of a core, {per_request_us:.0f} us a request"


def count_events(database: Path) -> dict[str, int]:
    with sqlite3.connect(database) as conn:
        return {
            table: int(conn.execute(f"SELECT count(*) FROM personalizer_{table}").fetchone()[0])
            for table in ("events", "slot_events")
        }


def in_process(concurrency: int, duration: float, profile: Path | None, slots: int = 0) -> int:
    """Ranks/s and CPU a rank with the app called as ASGI (see the module), on a fresh SQLite file."""
    from service.app import create_app
    from service.config import Settings
    from service.migrate import upgrade

    workdir = Path(tempfile.mkdtemp(prefix="pgs-bench-personalizer-"))
    url = f"sqlite:///{workdir / 'pgs.db'}"
    upgrade(url)
    app = create_app(Settings(database_url=url, log_level="warning"))
    body = rank_body(slots=slots)
    path = MULTI_SLOT_PATH if slots else "/personalizer/v1.0/rank"
    scope = {
        "type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1", "method": "POST", "scheme": "http",
        "path": path, "raw_path": path.encode(), "query_string": b"",
        "root_path": "", "headers": [(b"host", b"bench"), (b"content-type", b"application/json")],
        "client": ("127.0.0.1", 1), "server": ("127.0.0.1", 80),
    }  # fmt: skip

    async def rank() -> int:
        status, received = 0, False

        async def receive() -> Message:
            nonlocal received
            if received:  # the app asks again only when waiting for a disconnect
                await asyncio.Event().wait()
            received = True
            return {"type": "http.request", "body": body, "more_body": False}

        async def send(message: Message) -> None:
            nonlocal status
            status = message.get("status", status)

        await app({**scope, "headers": list(scope["headers"]), "state": {}}, receive, send)
        return status

    async def run() -> tuple[int, float, float]:
        done = 0
        async with app.router.lifespan_context(app):
            assert await rank() == 201
            stop = time.monotonic() + duration

            async def client() -> None:
                nonlocal done
                while time.monotonic() < stop:
                    if await rank() != 201:
                        raise RuntimeError("a rank was not answered 201")
                    done += 1

            cpu, wall = time.process_time(), time.monotonic()
            await asyncio.gather(*(client() for _ in range(concurrency)))
            return done, time.monotonic() - wall, time.process_time() - cpu

    profiler = cProfile.Profile()
    if profile is not None:
        profiler.enable()
    done, wall, cpu = asyncio.run(run())
    if profile is not None:
        profiler.disable()
        profiler.dump_stats(profile)
        pstats.Stats(str(profile)).sort_stats("tottime").print_stats(25)
    shutil.rmtree(workdir, ignore_errors=True)
    kind = f"multi-slot ({slots} slots) " if slots else ""
    print(
        f"in process: {done / wall:.0f} {kind}rank/s, {1e3 * cpu / done:.2f} ms of CPU a rank ({done} ranks)"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
