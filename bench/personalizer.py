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
    Server,
    Target,
    free_port,
    load_generator,
    run_phase,
    start_bare,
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
    parser.add_argument("--in-process", action="store_true", help="call the ASGI app in this process")
    parser.add_argument("--profile", type=Path, help="with --in-process: cProfile stats to this file")
    args = parser.parse_args(argv)
    if args.in_process:
        return in_process(args.concurrency, args.duration, args.profile, args.slots)
    workdir = Path(tempfile.mkdtemp(prefix="pgs-bench-personalizer-"))
    database = workdir / "pgs.db"
    env = {**os.environ, "PGS_DATABASE_URL": f"sqlite:///{database}", "PGS_LOG_LEVEL": "warning"}
    servers: list[Server] = []
    if args.client == "wrk" and shutil.which("wrk") is None:
        print(WRK_MISSING, file=sys.stderr)
        return 2
    gen = load_generator(args.client, args.concurrency, 1, workdir)
    try:
        port = free_port()
        service = Server(
            "service", [sys.executable, "-m", "service.cli", "serve", "--port", str(port)], env, port, workdir
        )
        servers.append(service)
        bare = start_bare(workdir)
        servers.append(bare)
        service.wait_ready()
        bare.wait_ready()
        bare_phase = run_phase(
            "bare", gen, Target(bare.base, "/echo", DECISION_BODY), bare, args.warmup, args.duration
        )
        rank_phase = run_phase(
            "rank",
            gen,
            Target(service.base, "/personalizer/v1.0/rank", rank_body()),
            service,
            args.warmup,
            args.duration,
        )
        slot_phase = None
        if args.slots:
            slot_phase = run_phase(
                f"multi-slot rank ({args.slots} slots)",
                gen,
                Target(service.base, MULTI_SLOT_PATH, rank_body(slots=args.slots)),
                service,
                args.warmup,
                args.duration,
            )
    finally:
        for server in reversed(servers):
            server.stop()
    with sqlite3.connect(database) as conn:
        logged = int(conn.execute("SELECT count(*) FROM personalizer_events").fetchone()[0])
        slots_logged = int(conn.execute("SELECT count(*) FROM personalizer_slot_events").fetchone()[0])
    shutil.rmtree(workdir, ignore_errors=True)
    answered = sum(n for code, n in rank_phase.statuses.items() if code == "201")  # warm-up's not counted
    print(f"client: {gen.name}, concurrency {args.concurrency}, {os.cpu_count()} CPUs")
    print(
        f"bare: {bare_phase.rps:.0f} req/s (p50 {bare_phase.p50_ms:.1f} ms, p99 {bare_phase.p99_ms:.1f} ms)"
    )
    print(
        f"rank: {rank_phase.rps:.0f} req/s (p50 {rank_phase.p50_ms:.1f} ms, p99 {rank_phase.p99_ms:.1f} ms), "
        f"{rank_phase.rps / bare_phase.rps:.1%} of bare; statuses {rank_phase.statuses}"
    )
    print(f"events logged: {logged} (the measured phase answered {answered} with 201, plus the warm-up's)")
    ok = rank_phase.non_2xx == 0 and bare_phase.non_2xx == 0 and logged >= answered
    if slot_phase is not None:
        slot_answered = sum(n for code, n in slot_phase.statuses.items() if code == "201")
        print(
            f"multi-slot rank, {args.slots} slots: {slot_phase.rps:.0f} req/s "
            f"(p50 {slot_phase.p50_ms:.1f} ms, p99 {slot_phase.p99_ms:.1f} ms), "
            f"{slot_phase.rps / bare_phase.rps:.1%} of bare, "
            f"{slot_phase.rps / rank_phase.rps:.1%} of single-slot; statuses {slot_phase.statuses}"
        )
        print(
            f"multi-slot events logged: {slots_logged} (the measured phase answered {slot_answered} with 201)"
        )
        ok = ok and slot_phase.non_2xx == 0 and slots_logged >= slot_answered
    return 0 if ok else 1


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
