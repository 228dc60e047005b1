"""Benchmark of the job queue, on SQLite and on PostgreSQL.

Measures:

1. empty jobs per second through the queue (claim + complete, nothing trained) with 1 and 4
   worker processes: the jobs are inserted first, the workers start together, and the clock runs
   from their start signal to the last completion;
2. the wall time of a 2,000-epoch Puck World job through the service (`pgs serve` with its one
   worker; POST, then poll until it succeeded) against the same training called directly in one
   process, as a ratio; and the job's own training time (checkpoints included) against direct.

Usage: ``python bench/queue.py [--jobs 2000] [--epochs 2000] [--postgres URL] [--backends B1,B2]``.
"""

from __future__ import annotations

import sys
from pathlib import Path

# Run as a script, this file's directory comes first on sys.path, and its name (and http.py
# beside it) would hide the standard library's `queue` and `http`: put the repository there instead.
if sys.path and Path(sys.path[0]).resolve() == Path(__file__).resolve().parent:
    sys.path[0] = str(Path(__file__).resolve().parents[1])

import argparse
import multiprocessing
import os
import subprocess
import tempfile
import time
import uuid
from multiprocessing.synchronize import Event

import httpx
from sqlalchemy import create_engine, text

from service.config import Settings
from service.db import make_engine, make_sessionmaker, transaction
from service.jobs import service
from service.jobs.models import JobStatus
from service.jobs.schemas import JobCreate
from service.migrate import upgrade
from service.queue import finish
from service.queue.claim import claim
from service.rl.reinforce import Trainer, TrainingConfig

PG_SERVER = "postgresql+psycopg://postgres@127.0.0.1:5432"


def _empty_worker(url: str, go: Event, done: multiprocessing.Queue) -> None:  # type: ignore[type-arg]
    engine = make_engine(url)
    name = f"bench:{os.getpid()}"
    go.wait()
    count = 0
    while True:
        with engine.begin() as conn:
            claimed = claim(conn, worker=name, lease_seconds=30)
        if claimed is None:
            break
        with engine.begin() as conn:
            finish.end(conn, claimed.lease, JobStatus.SUCCEEDED)
        count += 1
    done.put((count, time.perf_counter()))
    engine.dispose()


def empty_jobs_per_second(url: str, jobs: int, workers: int) -> float:
    settings = Settings(database_url=url)
    engine = make_engine(url)
    with transaction(make_sessionmaker(engine)) as s:
        for i in range(jobs):
            service.create_job(s, JobCreate(environment="hello_world", epochs=1, seed=i), settings)
    engine.dispose()
    ctx = multiprocessing.get_context("spawn")
    go, done = ctx.Event(), ctx.Queue()
    procs = [ctx.Process(target=_empty_worker, args=(url, go, done)) for _ in range(workers)]
    for p in procs:
        p.start()
    time.sleep(2.0)  # let every process import and connect
    start = time.perf_counter()
    go.set()
    results = [done.get() for _ in procs]
    for p in procs:
        p.join()
    total = sum(c for c, _ in results)
    assert total == jobs, f"{total} of {jobs} jobs completed"
    return float(jobs / (max(t for _, t in results) - start))


def service_vs_direct(url: str, epochs: int) -> tuple[float, float, float]:
    """(direct seconds, through-the-service seconds, the job's own training seconds)."""
    t0 = time.perf_counter()
    for _ in Trainer(TrainingConfig(environment="puck_world", epochs=epochs), seed=1).run():
        pass
    direct = time.perf_counter() - t0
    port = 18000 + os.getpid() % 1000
    env = {**os.environ, "PGS_DATABASE_URL": url, "PGS_LOG_LEVEL": "warning", "PGS_PORT": str(port)}
    proc = subprocess.Popen([sys.executable, "-m", "service.cli", "serve"], env=env)
    try:
        base = f"http://127.0.0.1:{port}"
        deadline = time.monotonic() + 30
        while True:
            try:
                if httpx.get(f"{base}/readyz", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if time.monotonic() > deadline:
                raise RuntimeError("pgs serve did not start")
            time.sleep(0.1)
        time.sleep(2.0)  # the worker process is up and polling
        with httpx.Client(base_url=base, timeout=30) as c:
            t0 = time.perf_counter()
            job = c.post("/v1/jobs", json={"environment": "puck_world", "epochs": epochs, "seed": 1}).json()
            while (state := c.get(f"/v1/jobs/{job['id']}").json())["status"] not in ("succeeded", "failed"):
                time.sleep(0.1)  # a light poll: the API and the database share the CPU with the worker
            through = time.perf_counter() - t0
        assert state["status"] == "succeeded", state
        return direct, through, float(state["elapsed_seconds"])
    finally:
        proc.terminate()
        proc.wait(30)


def _fresh(backend: str, postgres: str, tmp: Path) -> tuple[str, str | None]:
    if backend == "sqlite":
        url = f"sqlite:///{tmp / f'{uuid.uuid4().hex[:8]}.db'}"
        upgrade(url)
        return url, None
    name = f"pgs_bench_{uuid.uuid4().hex[:8]}"
    admin = create_engine(f"{postgres}/postgres", isolation_level="AUTOCOMMIT")
    with admin.connect() as conn:
        conn.execute(text(f'CREATE DATABASE "{name}"'))
    admin.dispose()
    upgrade(f"{postgres}/{name}")
    return f"{postgres}/{name}", name


def _drop(postgres: str, name: str | None) -> None:
    if name:
        admin = create_engine(f"{postgres}/postgres", isolation_level="AUTOCOMMIT")
        with admin.connect() as conn:
            conn.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        admin.dispose()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument("--jobs", type=int, default=2000)
    parser.add_argument("--epochs", type=int, default=2000)
    parser.add_argument("--postgres", default=PG_SERVER, help="server URL without a database name")
    parser.add_argument("--backends", default="sqlite,postgresql")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        for backend in args.backends.split(","):
            for workers in (1, 4):
                url, name = _fresh(backend, args.postgres, Path(tmp))
                try:
                    rate = empty_jobs_per_second(url, args.jobs, workers)
                finally:
                    _drop(args.postgres, name)
                print(f"{backend:10s} empty jobs, {workers} worker(s): {rate:8,.0f} jobs/s", flush=True)
            url, name = _fresh(backend, args.postgres, Path(tmp))
            try:
                direct, through, inside = service_vs_direct(url, args.epochs)
            finally:
                _drop(args.postgres, name)
            print(
                f"{backend:10s} {args.epochs}-epoch Puck World: direct {direct:.2f} s, through the service "
                f"{through:.2f} s ({through / direct:.3f} x), the job's training time {inside:.2f} s "
                f"({inside / direct:.3f} x)",
                flush=True,
            )


if __name__ == "__main__":
    main()
