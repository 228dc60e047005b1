"""Benchmark of offline evaluation through the real code path, on SQLite and on PostgreSQL.

For each database: a policy of 20 features and one head of 10 actions (floor 0.01) logs
1,000,000 rewarded decisions (inserted straight into the table: executemany on SQLite, COPY on
PostgreSQL; actions sampled from the policy's own distribution, rewards linear in the state plus
noise, so each candidate's true value is known). Then, for windows of the first 100,000 and of
all 1,000,000 decisions, an evaluation of 3 candidates (current, current greedy, uniform) with
every estimator is created as the API creates it (service.evaluation.service) and run by the real
worker loop (`Worker(settings, WORKER_TASKS).run(burst=True)`, the task `pgs worker` runs) in a
fresh subprocess, which reports its wall time and its peak memory (VmHWM). The baselines
measured in the same run: the same subprocess with nothing to do (memory), and the window read
twice by the reader alone (service/evaluation/reader.py, the two passes the estimators make).

Usage: ``python bench/evaluation.py [--sizes 100000,1000000] [--backends sqlite,postgresql]
[--postgres URL]``.

``--personalizer [--old-tree PATH]``: a Personalizer evaluation (service/personalizer/offline.py,
the engine of service/evaluation behind Personalizer's shapes) of 250,000, 500,000 and 1,000,000
rank events with the four candidates every evaluation scores (the online policy, the baseline,
random, the current model), each in a fresh subprocess that reports its wall time and peak memory
(VmHWM). The events are made as they are read (five actions, a fresh numeric context each, so no
cache helps), by a generator whose own time is measured alone as a baseline; the database read is
not in it (its reader is service/personalizer/evaluations.py's). With ``--old-tree`` (a checkout of
the commit before, e.g. ``git worktree add /tmp/old-eval main``; the children put it first on
sys.path), the old engine and the new one over the first 50,000 events, back to back, are the
baseline measured in the same run: their CPU time per event and their peak memory.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

# Run as a script, this file's directory comes first on sys.path, and bench/http.py would hide
# the standard library's `http`: put the repository there instead (as bench/queue.py does).
if sys.path and Path(sys.path[0]).resolve() == Path(__file__).resolve().parent:
    sys.path[0] = str(Path(__file__).resolve().parents[1])
if "PGS_BENCH_TREE" in os.environ:  # --personalizer's children: the tree to measure comes first
    sys.path.insert(0, os.environ["PGS_BENCH_TREE"])

import argparse
import json
import resource
import subprocess
import tempfile
import time
import uuid
from datetime import UTC, datetime, timedelta
from typing import Any

import numpy as np
import orjson
from sqlalchemy import create_engine, text

ROOT = Path(__file__).resolve().parents[1]
FEATURES, ACTIONS, FLOOR = 20, 10, 0.01
START = datetime(2026, 1, 1, tzinfo=UTC)
CANDIDATES: list[dict[str, Any]] = [
    {"kind": "current"},
    {"kind": "current", "mode": "greedy"},
    {"kind": "uniform"},
]


def created(i: int) -> datetime:
    return START + timedelta(milliseconds=i)


def make_policy(url: str) -> tuple[str, np.ndarray]:
    from service.auth.identity import ANONYMOUS
    from service.db import make_engine, make_sessionmaker, transaction
    from service.policies import service as policies
    from service.policies.schemas import PolicyCreate

    engine = make_engine(url)
    body = PolicyCreate.model_validate(
        {
            "name": "bench-evaluation",
            "features": FEATURES,
            "heads": [{"name": "item", "actions": [f"a{i}" for i in range(ACTIONS)]}],
            "feature_map": "identity",
            "init": {"seed": 1, "low": -1.0, "high": 1.0},
            "min_probability": FLOOR,
        }
    )
    with transaction(make_sessionmaker(engine)) as session:
        policy = policies.create_policy(
            session, body, policies.Limits(max_parameters=10**6), caller=ANONYMOUS
        )
        out = policy.id, policies.theta_of(policy)
    engine.dispose()
    return out


def distribution(theta: np.ndarray, states: np.ndarray) -> np.ndarray:
    """The policy's floored softmax (what its decisions sample from): (1 - K m) softmax + m."""
    z = states @ theta
    z -= z.max(axis=1, keepdims=True)
    pr = np.exp(z)
    pr /= pr.sum(axis=1, keepdims=True)
    floored: np.ndarray = (1 - ACTIONS * FLOOR) * pr + FLOOR
    return floored


def fill(url: str, policy_id: str, theta: np.ndarray, n: int, weights: np.ndarray) -> float:
    """Insert `n` logged, rewarded decisions; returns the seconds it took."""
    rng = np.random.default_rng(7)
    engine = create_engine(url)
    postgres = engine.dialect.name == "postgresql"
    columns = (
        "id, policy_id, policy_version, state, actions, allowed, probability, activated_at, created_at, "
        "reward, reward_source, rewarded_at, update_version"
    )
    t0 = time.perf_counter()
    raw = engine.raw_connection()
    cursor = raw.cursor()
    if not postgres:
        cursor.execute("PRAGMA synchronous=OFF")  # the fill only: it is not what is measured
        cursor.execute("BEGIN IMMEDIATE")
    batch = 50_000
    for lo in range(0, n, batch):
        m = min(batch, n - lo)
        states = rng.normal(size=(m, FEATURES))
        pr = distribution(theta, states)
        actions = (pr.cumsum(axis=1) < rng.random((m, 1))).sum(axis=1).clip(0, ACTIONS - 1)
        rewards = (states * weights[:, actions].T).sum(axis=1) + rng.normal(0, 0.1, size=m)
        rows = []
        for j in range(m):
            t = created(lo + j)
            rows.append(
                (
                    str(uuid.UUID(int=lo + j, version=4)), policy_id, 0,
                    orjson.dumps(states[j].tolist()).decode(), f"[{int(actions[j])}]", None,
                    float(pr[j, actions[j]]), t, t, float(rewards[j]), "client", t + timedelta(seconds=1), 1,
                )
            )  # fmt: skip
        if postgres:
            with cursor.copy(f"COPY decisions ({columns}) FROM STDIN") as copy:
                for row in rows:
                    copy.write_row(row)
        else:
            sqlite_rows = [(*r[:7], *(_text(x) for x in r[7:9]), *r[9:11], _text(r[11]), r[12]) for r in rows]
            cursor.executemany(
                f"INSERT INTO decisions ({columns}) VALUES ({', '.join('?' * 13)})", sqlite_rows
            )
    raw.commit()
    raw.close()
    with engine.begin() as conn:
        conn.execute(text("ANALYZE decisions"))
    engine.dispose()
    return time.perf_counter() - t0


def _text(t: datetime) -> str:
    return t.strftime("%Y-%m-%d %H:%M:%S.%f")  # as SQLAlchemy stores SQLite datetimes


def true_values(theta: np.ndarray, weights: np.ndarray) -> list[float]:
    """Each candidate's value under the known reward model, on fresh states (Monte Carlo, 200k)."""
    states = np.random.default_rng(99).normal(size=(200_000, FEATURES))
    means = states @ weights  # expected reward of each action
    sample = distribution(theta, states)
    greedy = np.full_like(sample, FLOOR)
    greedy[np.arange(len(states)), (states @ theta).argmax(axis=1)] += 1 - ACTIONS * FLOOR
    uniform = np.full_like(sample, 1 / ACTIONS)
    return [float((p * means).sum(axis=1).mean()) for p in (sample, greedy, uniform)]


def queue_evaluation(url: str, policy_id: str, n: int) -> str:
    from service.auth.identity import ANONYMOUS
    from service.db import make_engine, make_sessionmaker, transaction
    from service.evaluation import service
    from service.evaluation.schemas import EvaluationCreate

    engine = make_engine(url)
    body = EvaluationCreate.model_validate(
        {"candidates": CANDIDATES, "until": created(n).isoformat(), "seed": 1}
    )
    with transaction(make_sessionmaker(engine)) as session:
        evaluation, _ = service.create_evaluation(
            session, policy_id, body, caller=ANONYMOUS, active_limit=100
        )
        evaluation_id = evaluation.id
    engine.dispose()
    return evaluation_id


def subprocess_figures(*args: str) -> dict[str, Any]:
    out = subprocess.run(
        [sys.executable, __file__, *args], capture_output=True, text=True, check=True, cwd=ROOT,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )  # fmt: skip
    return json.loads(out.stdout.strip().splitlines()[-1])  # type: ignore[no-any-return]


def child_work(url: str) -> None:
    """In a fresh process: the real worker loop, until the queue is empty."""
    from service.config import Settings
    from service.queue.worker import Worker
    from service.tasks import WORKER_TASKS

    t0 = time.perf_counter()
    done = Worker(Settings(database_url=url), WORKER_TASKS).run(burst=True)
    seconds = time.perf_counter() - t0
    print(json.dumps({"jobs": done, "seconds": seconds, "maxrss_mb": _maxrss_mb()}))


def child_read(url: str, policy_id: str, n: int) -> None:
    """In a fresh process: the window read twice by the reader alone (the estimators' two passes)."""
    from service.db import make_engine
    from service.evaluation.reader import LogReader, Window

    engine = make_engine(url, pre_ping=False)
    reader = LogReader(engine, Window(policy_id, None, created(n), datetime.now(UTC)))
    t0 = time.perf_counter()
    rows = sum(len(c.rewards) for _ in range(2) for c in reader.chunks())
    print(json.dumps({"rows": rows, "seconds": time.perf_counter() - t0, "maxrss_mb": _maxrss_mb()}))


def _maxrss_mb() -> float:
    """This process's peak resident memory. VmHWM, not getrusage's ru_maxrss: Linux carries
    ru_maxrss over fork and exec, so a child started by this (large) bench process would report
    the parent's size instead of its own."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024  # kB
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def result_of(url: str, evaluation_id: str) -> dict[str, Any]:
    engine = create_engine(url)
    with engine.connect() as conn:
        row = conn.execute(
            text(
                "SELECT e.result, j.status, j.error FROM evaluations e JOIN jobs j ON j.id = e.id "
                "WHERE e.id = :id"
            ),
            {"id": evaluation_id},
        ).one()
    engine.dispose()
    result = row[0] if isinstance(row[0], dict) else json.loads(row[0]) if row[0] else None
    if row[1] != "succeeded" or result is None:
        raise SystemExit(f"evaluation {evaluation_id} {row[1]}: {row[2]}")
    return result


def bench_backend(name: str, url: str, sizes: list[int]) -> None:
    from service.migrate import upgrade

    upgrade(url)
    policy_id, theta = make_policy(url)
    weights = np.random.default_rng(3).normal(0, 0.3, size=(FEATURES, ACTIONS))
    seconds = fill(url, policy_id, theta, max(sizes), weights)
    print(
        f"\n## {name}: {max(sizes):,} decisions inserted in {seconds:.1f} s ({max(sizes) / seconds:,.0f}/s)"
    )
    truth = true_values(theta, weights)
    idle = subprocess_figures("--work", url)
    print(f"baseline: the worker process with nothing to do peaks at {idle['maxrss_mb']:.0f} MB")
    print(
        "| decisions | evaluation (s) | per 100k (s) | database read twice (s) | ratio | peak MB | "
        "above idle MB |"
    )
    print("|---:|---:|---:|---:|---:|---:|---:|")
    figures = []
    for n in sizes:
        evaluation_id = queue_evaluation(url, policy_id, n)
        work = subprocess_figures("--work", url)
        assert work["jobs"] == 1, work
        read = subprocess_figures("--read", url, policy_id, str(n))
        result = result_of(url, evaluation_id)
        assert result["decisions"] == n == read["rows"] // 2, (result["decisions"], n, read)
        figures.append((n, work, read))
        print(
            f"| {n:,} | {work['seconds']:.1f} | {work['seconds'] / n * 1e5:.2f} | {read['seconds']:.1f} | "
            f"{read['seconds'] / work['seconds']:.0%} | {work['maxrss_mb']:.0f} | "
            f"{work['maxrss_mb'] - idle['maxrss_mb']:.0f} |"
        )
        for c, value in zip(result["candidates"], truth, strict=True):
            est = {k: v["estimate"] for k, v in c["estimates"].items()}
            print(
                f"    {c['kind']} ({c['mode']}): true {value:+.4f}, ips {est['ips']:+.4f}, snips "
                f"{est['snips']:+.4f}, dr {est['dr']:+.4f} [{c['estimates']['dr']['low']:+.4f}, "
                f"{c['estimates']['dr']['high']:+.4f}], ESS {c['effective_sample_size']:,.0f}"
            )
    (n0, w0, _), (n1, w1, _) = figures[0], figures[-1]
    print(
        f"{n1 // n0}x the decisions: {w1['seconds'] / w0['seconds']:.1f}x the time, "
        f"{w1['maxrss_mb'] / w0['maxrss_mb']:.2f}x the peak memory "
        f"({w1['maxrss_mb'] - idle['maxrss_mb']:.0f} MB above the idle worker, against "
        f"{w0['maxrss_mb'] - idle['maxrss_mb']:.0f} MB)"
    )


PERSONALIZER_SIZES = (250_000, 500_000, 1_000_000)
PERSONALIZER_OLD_SIZE = 50_000
PERSONALIZER_ACTIONS = 5


def personalizer_events(n: int) -> Any:
    """n rank events, made as they are read: a fresh numeric context each, five actions with a topic
    each, served uniformly, rewards with a hidden preference of each user kind (over ten days)."""
    from service.personalizer.offline import LoggedEvent

    rng = np.random.default_rng(11)
    ids = [f"article-{k}" for k in range(PERSONALIZER_ACTIONS)]
    actions = [{"id": i, "features": [{"topic": {"name": i, "length": 1.0 + k}}]} for k, i in enumerate(ids)]
    ranking = [{"id": i, "probability": 1 / PERSONALIZER_ACTIONS} for i in ids]
    block = 10_000
    for lo in range(0, n, block):
        m = min(block, n - lo)
        ages, kinds = rng.random(m), rng.integers(0, 2, m)
        chosen = rng.integers(0, PERSONALIZER_ACTIONS, m)
        rewards = (chosen == 3 * kinds).astype(float) + 0.1 * rng.normal(size=m)
        for j in range(m):
            yield LoggedEvent(
                created_at=START + timedelta(seconds=(lo + j) * 864_000 / n),
                context=[{"user": {"age": float(ages[j]), "kind": "ab"[int(kinds[j])]}}],
                actions=actions, excluded=[], ranking=ranking, chosen=int(chosen[j]),
                probability=1 / PERSONALIZER_ACTIONS, reward=float(rewards[j]),
            )  # fmt: skip


def child_personalizer(n: int, generate_only: bool) -> None:
    """In a fresh process (the tree on PYTHONPATH): one evaluation of n events, or only their making."""
    from service.personalizer.offline import CandidateSpec, evaluate_events

    settings = {"bits": 18, "interactions": [["*", "*"]], "epsilon": 0.2}
    weights = np.random.default_rng(12).normal(0, 0.5, 1 << 18)  # a model that prefers some articles
    theta: dict[str, list[Any]] = {"indices": list(range(1 << 18)), "values": weights.tolist()}
    specs = [
        CandidateSpec("Online policy", "", "Online", "logging"),
        CandidateSpec("Baseline", "", "Baseline", "baseline"),
        CandidateSpec("Random", "", "Random", "uniform"),
        CandidateSpec("Current model", "", "CurrentModel", "theta", settings=settings, theta=theta),
    ]
    t0 = time.perf_counter()
    if generate_only:
        events = sum(1 for _ in personalizer_events(n))
        result: dict[str, Any] = {}
    else:
        end = START + timedelta(days=10)
        result = evaluate_events(personalizer_events(n), specs, seed=1, start=START, end=end) if n else {}
        events = result.get("events", 0)
    seconds, cpu = time.perf_counter() - t0, time.process_time()
    dr = {p["name"]: p["estimates"]["dr"] for p in result.get("policyResults", [])}
    figures = {"events": events, "seconds": seconds, "cpu": cpu, "maxrss_mb": _maxrss_mb(), "dr": dr}
    print(json.dumps(figures))


def personalizer_figures(tree: Path, n: int, generate_only: bool = False) -> dict[str, Any]:
    args = [str(n), *(["--generate-only"] if generate_only else [])]
    out = subprocess.run(
        [sys.executable, __file__, "--personalizer-child", *args], capture_output=True, text=True,
        check=True, cwd=ROOT, env={**os.environ, "PGS_BENCH_TREE": str(tree)},
    )  # fmt: skip
    return json.loads(out.stdout.strip().splitlines()[-1])  # type: ignore[no-any-return]


def bench_personalizer(old_tree: Path | None) -> None:
    """Each size in its own process; with an old tree, both engines over the first 50,000 events
    back to back (this machine is shared: a ratio of runs minutes apart measures the load)."""
    idle = personalizer_figures(ROOT, 0)
    print(f"\n## Personalizer evaluations ({PERSONALIZER_ACTIONS} actions, 4 candidates, engine only)")
    print(f"baseline: the process with nothing to do peaks at {idle['maxrss_mb']:.0f} MB")
    print(
        "| tree | events | wall (s) | CPU (s) | making the events alone, CPU (s) | CPU us/event | peak MB "
        "| above idle MB |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    runs = [(old_tree, PERSONALIZER_OLD_SIZE)] if old_tree else []
    runs += [(ROOT, PERSONALIZER_OLD_SIZE)] if old_tree else []
    runs += [(ROOT, n) for n in PERSONALIZER_SIZES]
    figures = {}
    for tree, n in runs:
        made = personalizer_figures(tree, n, generate_only=True)
        work = personalizer_figures(tree, n)
        assert work["events"] == n, work
        figures[(tree, n)] = work
        print(
            f"| {'old' if tree == old_tree else 'new'} | {n:,} | {work['seconds']:.1f} | {work['cpu']:.1f} | "
            f"{made['cpu']:.1f} | {work['cpu'] / n * 1e6:.1f} | {work['maxrss_mb']:.0f} | "
            f"{work['maxrss_mb'] - idle['maxrss_mb']:.0f} |"
        )
    if old_tree:
        old, new = figures[(old_tree, PERSONALIZER_OLD_SIZE)], figures[(ROOT, PERSONALIZER_OLD_SIZE)]
        print(
            f"{PERSONALIZER_OLD_SIZE:,} events: the new engine takes {new['cpu'] / old['cpu']:.2f}x the old "
            f"one's CPU time and {new['seconds'] / old['seconds']:.2f}x its wall time"
        )
    first, last = figures[(ROOT, PERSONALIZER_SIZES[0])], figures[(ROOT, PERSONALIZER_SIZES[-1])]
    print(
        f"{PERSONALIZER_SIZES[-1] // PERSONALIZER_SIZES[0]}x the events: "
        f"{last['seconds'] / first['seconds']:.1f}x the time, "
        f"{last['maxrss_mb'] / first['maxrss_mb']:.2f}x the peak memory; DR at 1,000,000: "
        + ", ".join(f"{k} {v['estimate']:+.4f}" for k, v in last["dr"].items())
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--personalizer", action="store_true", help="the Personalizer evaluation instead")
    parser.add_argument("--old-tree", type=Path, help="--personalizer: a checkout of the old engine")
    parser.add_argument("--personalizer-child", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--generate-only", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--sizes", default="100000,1000000")
    parser.add_argument("--backends", default="sqlite,postgresql")
    parser.add_argument("--postgres", default="postgresql+psycopg://postgres@127.0.0.1:5432")
    parser.add_argument("--work", metavar="URL", help=argparse.SUPPRESS)
    parser.add_argument("--read", nargs=3, metavar=("URL", "POLICY", "N"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.personalizer_child is not None:
        child_personalizer(args.personalizer_child, args.generate_only)
        return
    if args.work:
        child_work(args.work)
        return
    if args.read:
        child_read(args.read[0], args.read[1], int(args.read[2]))
        return
    sizes = sorted(int(s) for s in args.sizes.split(","))
    print(
        f"bench/evaluation.py: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f}, "
        f"{datetime.now(UTC):%Y-%m-%d %H:%M} UTC"
    )
    if args.personalizer:
        bench_personalizer(args.old_tree)
        return
    for backend in args.backends.split(","):
        if backend == "sqlite":
            with tempfile.TemporaryDirectory() as tmp:
                bench_backend("SQLite", f"sqlite:///{tmp}/bench.db", sizes)
        else:
            name = f"pgs_bench_eval_{uuid.uuid4().hex[:8]}"
            admin = create_engine(f"{args.postgres}/postgres", isolation_level="AUTOCOMMIT")
            with admin.connect() as conn:
                conn.execute(text(f'CREATE DATABASE "{name}"'))
            try:
                bench_backend("PostgreSQL", f"{args.postgres}/{name}", sizes)
            finally:
                with admin.connect() as conn:
                    conn.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
                admin.dispose()


if __name__ == "__main__":
    main()
