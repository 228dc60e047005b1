"""Benchmark of the job queue, on SQLite and on PostgreSQL.

Measures:

1. empty jobs per second through the queue (claim + complete, nothing trained) with 1 and 4
   worker processes: the jobs are inserted first, then the real worker loop
   (service/queue/worker.py, burst mode) runs in each process with a task that only ends its job
   (in the final transaction, which claims the next); the clock runs from their common start
   signal to the last completion, so neither process start-up nor the loop's exit is counted;
2. a 2,000-epoch Puck World job through the service (`pgs serve` with its one worker, default
   settings, so checkpoints every <= 1 s) against the same training called directly, several
   times, alternating, reported as medians: queued-to-finished time on the server, the client's
   wall time, and the job's own training time (checkpoints included).

With ``--baseline DIR`` (another checkout, e.g. ``git worktree add /tmp/old-queue main``), every
figure is measured for that tree and for this one in the same run, alternately (``--rounds``
times each, medians), each by its own copy of this script in a process of its own, and printed
side by side with the ratio this / baseline: the machine may be shared, so the ratio is the figure
to compare across runs.

Usage: ``python bench/queue.py [--jobs 2000] [--epochs 2000] [--runs 5] [--workers 1,4]
[--postgres URL] [--backends B1,B2] [--baseline DIR [--rounds 3]]``.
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
import re
import subprocess
import tempfile
import time
import uuid
from datetime import datetime
from multiprocessing.synchronize import Event
from statistics import median

import httpx
from sqlalchemy import create_engine, text

from service.auth.caller import ANONYMOUS
from service.config import Settings
from service.db import make_engine, make_sessionmaker, transaction
from service.jobs import service
from service.jobs.repository import release_policy
from service.jobs.schemas import JobCreate
from service.migrate import upgrade
from service.queue.models import JobStatus
from service.queue.worker import Execution, Task, Worker
from service.rl.reinforce import Trainer, TrainingConfig

PG_SERVER = "postgresql+psycopg://postgres@127.0.0.1:5432"


_last_completion = 0.0


def _empty_task(execution: Execution) -> None:
    """A job that does nothing: it only ends, in the worker's final transaction (which claims the next)."""
    global _last_completion
    with execution.final_transaction() as conn:
        execution.end(conn, JobStatus.SUCCEEDED)
    _last_completion = time.perf_counter()


EMPTY = Task(run=_empty_task, on_end=release_policy)  # the job's end as `pgs worker` writes it


def _empty_worker(url: str, go: Event, done: multiprocessing.Queue) -> None:  # type: ignore[type-arg]
    """The real worker loop (service/queue/worker.py) with an empty task, in burst mode."""
    worker = Worker(Settings(database_url=url), {"training": EMPTY}, name=f"bench:{os.getpid()}")
    with worker.engine.connect():
        pass  # connected before the start signal
    go.wait()
    count = worker.run(burst=True)
    # The last completion, not the loop's exit (which waits for its heartbeat thread).
    done.put((count, _last_completion))


def empty_jobs_per_second(url: str, jobs: int, workers: int) -> float:
    settings = Settings(database_url=url)
    engine = make_engine(url)
    with transaction(make_sessionmaker(engine)) as s:
        for i in range(jobs):
            service.create_job(
                s, JobCreate(environment="hello_world", epochs=1, seed=i), settings, caller=ANONYMOUS
            )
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


def _direct(epochs: int) -> float:
    t0 = time.perf_counter()
    for _ in Trainer(TrainingConfig(environment="puck_world", epochs=epochs), seed=1).run():
        pass
    return time.perf_counter() - t0


def service_vs_direct(url: str, epochs: int, runs: int) -> list[tuple[float, float, float, float]]:
    """Per run: (direct s, client wall s, queued-to-finished s, the job's own training s).

    One `pgs serve` (API + its one worker, default settings: checkpoints every <= 1 s, idle poll
    0.5 s) serves every run; each run trains directly in this process, then the same job (same
    seed and config) through the service, so both see the same machine load as near in time as
    possible. Queued-to-finished is the server's `finished_at - created_at`: the job's time in
    the queue, its claim, its training with its checkpoints and its end, without the client's
    poll granularity; the client wall time (POST to seeing the end, polling every 200 ms) is
    reported too.
    """
    port = int(os.environ.get("PGS_BENCH_PORT", 18000 + os.getpid() % 1000))
    env = {**os.environ, "PGS_DATABASE_URL": url, "PGS_LOG_LEVEL": "warning", "PGS_PORT": str(port)}
    proc = subprocess.Popen([sys.executable, "-m", "service.cli", "serve"], env=env)
    results = []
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
            for _ in range(runs):
                direct = _direct(epochs)
                time.sleep(0.5)  # the worker is idle, as it would be when a job arrives
                t0 = time.perf_counter()
                job = c.post(
                    "/v1/jobs", json={"environment": "puck_world", "epochs": epochs, "seed": 1}
                ).json()
                while (state := c.get(f"/v1/jobs/{job['id']}").json())["status"] not in (
                    "succeeded",
                    "failed",
                ):
                    time.sleep(0.2)  # a light poll: the API and the database share the CPU with the worker
                wall = time.perf_counter() - t0
                assert state["status"] == "succeeded", state
                created, finished = (datetime.fromisoformat(state[k]) for k in ("created_at", "finished_at"))
                served = (finished - created).total_seconds()
                results.append((direct, wall, served, float(state["elapsed_seconds"])))
        return results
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


def _measure(tree: Path, args: argparse.Namespace, backend: str, *, workers: str, runs: int) -> str:
    """One figure, measured by `tree`'s own bench/queue.py in a process of its own: its output."""
    command = [
        sys.executable, str(tree / "bench" / "queue.py"), "--backends", backend, "--workers", workers,
        "--runs", str(runs), "--jobs", str(args.jobs), "--epochs", str(args.epochs),
        "--postgres", args.postgres,
    ]  # fmt: skip
    return subprocess.run(command, cwd=tree, check=True, capture_output=True, text=True).stdout


def _figure(output: str, pattern: str) -> float:
    found = re.search(pattern, output)
    if found is None:
        raise RuntimeError(f"no figure matching {pattern!r} in:\n{output}")
    return float(found.group(1).replace(",", ""))


def compare(args: argparse.Namespace) -> None:
    """Every figure for the baseline tree and this one, alternately, medians of `rounds`."""
    trees = {"baseline": Path(args.baseline).resolve(), "this": Path(__file__).resolve().parents[1]}
    print(f"baseline: {trees['baseline']} ({_commit(trees['baseline'])}); this: {_commit(trees['this'])}")
    for backend in args.backends.split(","):
        cases = [
            (f"empty jobs, {w} worker(s), jobs/s", w, 0, r"([\d,]+) jobs/s")
            for w in args.workers.split(",")
            if w
        ]
        if args.runs:
            cases.append(
                (
                    f"{args.epochs}-epoch job, service / direct",
                    "",
                    args.runs,
                    r"queued-to-finished \(([\d.]+) x",
                )
            )
        for label, workers, runs, pattern in cases:
            figures: dict[str, list[float]] = {name: [] for name in trees}
            for _ in range(args.rounds):
                for name, tree in trees.items():
                    figures[name].append(
                        _figure(_measure(tree, args, backend, workers=workers, runs=runs), pattern)
                    )
            old, new = median(figures["baseline"]), median(figures["this"])
            print(
                f"{backend:10s} {label:38s} baseline {old:8.3f}  this {new:8.3f}  "
                f"this/baseline {new / old:6.3f}"
                f"  (rounds: baseline {figures['baseline']}, this {figures['this']})",
                flush=True,
            )


def _commit(tree: Path) -> str:
    return subprocess.run(
        ["git", "log", "-1", "--format=%h %s"], cwd=tree, capture_output=True, text=True
    ).stdout.strip()[:72]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument("--jobs", type=int, default=2000)
    parser.add_argument("--epochs", type=int, default=2000)
    parser.add_argument("--postgres", default=PG_SERVER, help="server URL without a database name")
    parser.add_argument("--backends", default="sqlite,postgresql")
    parser.add_argument("--workers", default="1,4", help="worker counts of the empty-jobs runs ('' for none)")
    parser.add_argument("--runs", type=int, default=5, help="2,000-epoch runs per backend (0 for none)")
    parser.add_argument("--baseline", help="another checkout: measure it and this tree in the same run")
    parser.add_argument(
        "--rounds", type=int, default=3, help="with --baseline: measurements per tree and figure"
    )
    args = parser.parse_args()
    if args.baseline:
        compare(args)
        return
    with tempfile.TemporaryDirectory() as tmp:
        for backend in args.backends.split(","):
            for workers in [int(w) for w in args.workers.split(",") if w]:
                url, name = _fresh(backend, args.postgres, Path(tmp))
                try:
                    rate = empty_jobs_per_second(url, args.jobs, workers)
                finally:
                    _drop(args.postgres, name)
                print(f"{backend:10s} empty jobs, {workers} worker(s): {rate:8,.0f} jobs/s", flush=True)
            if args.runs == 0:
                continue
            url, name = _fresh(backend, args.postgres, Path(tmp))
            try:
                runs = service_vs_direct(url, args.epochs, args.runs)
            finally:
                _drop(args.postgres, name)
            direct, wall, served, inside = (median(r[i] for r in runs) for i in range(4))
            ratios = sorted(r[2] / r[0] for r in runs)
            print(
                f"{backend:10s} {args.epochs}-epoch Puck World, median of {len(runs)} runs: "
                f"direct {direct:.2f} s, "
                f"through the service {served:.2f} s queued-to-finished ({served / direct:.3f} x; per-run "
                f"ratios {', '.join(f'{r:.2f}' for r in ratios)}), client wall {wall:.2f} s "
                f"({wall / direct:.3f} x), the job's training time {inside:.2f} s ({inside / direct:.3f} x)",
                flush=True,
            )


if __name__ == "__main__":
    main()
