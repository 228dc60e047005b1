"""Personalizer benchmark: rank calls per second against bench/http.py's bare endpoint, same run.

Each rank offers 10 actions of 20 numeric features each and 20 context features (no eventId: the
service generates one), at concurrency 16 (`--concurrency`), from bench/http.py's asyncio client
(one process, keep-alive connections). The bare endpoint is bench/http.py's `POST /echo` on a tiny
FastAPI app: what uvicorn + FastAPI cost with nothing behind them. Both servers run on this
machine, on free ports of 127.0.0.1, and are stopped by PID at the end. The figure printed is rank
req/s as a ratio of the bare req/s (Personalizer documented about 2,000 events/s per resource).
After the run, the events logged in the database are counted against the 201 answers: every
answered rank must be durably there.

    PYTHONPATH=$PWD .venv/bin/python -m bench.personalizer --duration 10
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sqlite3
import sys
import tempfile
from pathlib import Path

import numpy as np

from bench.http import DECISION_BODY, PythonLoad, Server, Target, free_port, run_phase


def rank_body(actions: int = 10, action_features: int = 20, context_features: int = 20) -> bytes:
    rng = np.random.default_rng(0)
    body = {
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
    return json.dumps(body).encode()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Rank calls per second against the bare endpoint.")
    parser.add_argument("--concurrency", type=int, default=16)
    parser.add_argument("--duration", type=float, default=10.0)
    parser.add_argument("--warmup", type=float, default=2.0)
    args = parser.parse_args(argv)
    workdir = Path(tempfile.mkdtemp(prefix="pgs-bench-personalizer-"))
    database = workdir / "pgs.db"
    env = {**os.environ, "PGS_DATABASE_URL": f"sqlite:///{database}", "PGS_LOG_LEVEL": "warning"}
    bench_http = str(Path(__file__).resolve().parent / "http.py")
    servers: list[Server] = []
    gen = PythonLoad(args.concurrency)
    try:
        port, bare_port = free_port(), free_port()
        service = Server(
            "service", [sys.executable, "-m", "service.cli", "serve", "--port", str(port)], env, port, workdir
        )
        servers.append(service)
        bare = Server(
            "bare",
            [sys.executable, bench_http, "--serve-bare", "--port", str(bare_port)],
            {**os.environ},
            bare_port,
            workdir,
        )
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
    finally:
        for server in reversed(servers):
            server.stop()
    with sqlite3.connect(database) as conn:
        logged = int(conn.execute("SELECT count(*) FROM personalizer_events").fetchone()[0])
    shutil.rmtree(workdir, ignore_errors=True)
    answered = sum(n for code, n in rank_phase.statuses.items() if code == "201")  # warm-up's not counted
    print(
        f"bare: {bare_phase.rps:.0f} req/s (p50 {bare_phase.p50_ms:.1f} ms, p99 {bare_phase.p99_ms:.1f} ms)"
    )
    print(
        f"rank: {rank_phase.rps:.0f} req/s (p50 {rank_phase.p50_ms:.1f} ms, p99 {rank_phase.p99_ms:.1f} ms), "
        f"{rank_phase.rps / bare_phase.rps:.1%} of bare; statuses {rank_phase.statuses}"
    )
    print(f"events logged: {logged} (the measured phase answered {answered} with 201, plus the warm-up's)")
    return 0 if rank_phase.non_2xx == 0 and bare_phase.non_2xx == 0 and logged >= answered else 1


if __name__ == "__main__":
    raise SystemExit(main())
