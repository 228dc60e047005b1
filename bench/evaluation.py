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

``--personalizer [--sizes 100000,300000,1000000] [--old-tree PATH]``: Personalizer evaluations on
SQLite through the real code path. A loop is made through the service (its first ranks and rewards
go through service/personalizer/service.py), then the window's rank events are inserted in bulk
into its table, copies of a row the service wrote, each with a context of its own (a fresh
number: no cache of contexts helps), a served ranking of its own, an action drawn from it and a
reward. For each size, an evaluation of the first N events is created as the API creates it
(service/personalizer/evaluations.py: the online policy, the baseline, random and the current
model) and run by the real worker loop in a fresh subprocess, which reports its wall time, CPU
time and peak memory (VmHWM); the same subprocess with nothing to do is the memory baseline. With
``--old-tree`` (a checkout of the commit before: ``git worktree add --detach /tmp/old main``; its
workers put it first on sys.path), the old tree's worker runs the same evaluation just before the
new one, at each size, on the same database.

``--personalizer --slots 3 [--sizes 100000,1000000]``: the same with multi-slot events of 3 slots
(personalizer_slot_events: copies of a row the service wrote, each with its own context and, per
slot, its own distribution, action and reward), reported under the evaluation's `multiSlot`; with
``--old-tree``, the largest relative difference of the two trees' `multiSlot` at each size the old
tree evaluated whole. ``--old-sizes 100000``: the old tree at those sizes only (an old tree that
stops at 100,000 events measures the same 100,000 in a larger window).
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
import math
import resource
import sqlite3
import subprocess
import tempfile
import time
import uuid
from datetime import UTC, datetime, timedelta
from typing import Any

import numpy as np
import orjson
from sqlalchemy import create_engine, text, update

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


def _event_times(at: datetime) -> dict[str, str]:
    """A bulk-inserted event's times, ranked at `at`: activated then, its reward window 10 minutes,
    rewarded and applied a second later (both logs' columns)."""
    rewarded = _text(at + timedelta(seconds=1))
    return {"created_at": _text(at), "activated_at": _text(at), "due_at": _text(at + timedelta(minutes=10)),
            "rewarded_at": rewarded, "applied_at": rewarded}  # fmt: skip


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


PERSONALIZER_SIZES = (100_000, 300_000, 1_000_000)
PERSONALIZER_ACTIONS = 5
PERSONALIZER_DAYS = 10
SEED_RANKS = 200


def personalizer_fill(url: str, n: int) -> tuple[datetime, float]:
    """A loop with `n` learned-from rank events over PERSONALIZER_DAYS days: the window's start and
    the seconds the fill took.

    SEED_RANKS ranks and rewards go through the service (service/personalizer/service.py), which
    creates the loop, learns its theta and writes the rows as it writes them; the `n` events of the
    window are copies of such a row inserted in bulk (executemany), each with its own context (a
    fresh number, so no cache of contexts helps), its own served ranking (so none of rankings
    either), an action drawn from it and a reward with a hidden preference of each user kind."""
    from service.db import make_engine
    from service.migrate import upgrade
    from service.personalizer.ranks import RankRequest
    from service.personalizer.service import Personalizer

    upgrade(url)
    engine = make_engine(url)
    loops = Personalizer(engine)
    ids = [f"article-{k}" for k in range(PERSONALIZER_ACTIONS)]
    actions = [{"id": i, "features": [{"topic": {"name": i, "length": 1.0 + k}}]} for k, i in enumerate(ids)]
    rng = np.random.default_rng(11)
    for t in range(SEED_RANKS):
        kind = "ab"[t % 2]
        ranked = loops.rank("", RankRequest([{"user": {"age": float(rng.random()), "kind": kind}}],
                                            actions, [], f"seed-{t}", False))  # fmt: skip
        loops.reward("", f"seed-{t}", float(ranked.reward_action_id == ids[3 * (kind == "b")]))
    engine.dispose()
    start = datetime.now(UTC).replace(microsecond=0) - timedelta(days=PERSONALIZER_DAYS + 1)
    raw = sqlite3.connect(url.removeprefix("sqlite:///"))
    raw.row_factory = sqlite3.Row
    template = dict(raw.execute("SELECT * FROM personalizer_events LIMIT 1").fetchone())
    columns = list(template)
    marks = ", ".join("?" * len(columns))
    insert = f"INSERT INTO personalizer_events ({', '.join(columns)}) VALUES ({marks})"
    t0 = time.perf_counter()
    raw.execute("PRAGMA synchronous=OFF")  # the fill only: it is not what is measured
    for lo in range(0, n, 50_000):
        m = min(50_000, n - lo)
        ages, kinds = rng.random(m), rng.integers(0, 2, m)
        z = rng.normal(size=(m, PERSONALIZER_ACTIONS))
        served = 0.8 * np.exp(z) / np.exp(z).sum(axis=1, keepdims=True) + 0.2 / PERSONALIZER_ACTIONS
        chosen = (served.cumsum(axis=1) < rng.random((m, 1))).sum(axis=1).clip(0, PERSONALIZER_ACTIONS - 1)
        rewards = (chosen == 3 * kinds).astype(float) + 0.1 * rng.normal(size=m)
        rows = []
        for j in range(m):
            at = start + timedelta(seconds=(lo + j) * PERSONALIZER_DAYS * 86_400 / n)
            context = [{"user": {"age": float(ages[j]), "kind": "ab"[int(kinds[j])]}}]
            ranking = [{"id": i, "probability": float(p)} for i, p in zip(ids, served[j], strict=True)]
            row = {
                **template,
                "event_id": f"bench-{lo + j:08d}",
                "context": orjson.dumps(context).decode(),
                "ranking": orjson.dumps(ranking).decode(),
                "chosen": int(chosen[j]),
                "probability": float(served[j, chosen[j]]),
                "reward": float(rewards[j]),
                "applied_reward": float(rewards[j]),
                **_event_times(at),
            }  # fmt: skip
            rows.append([row[c] for c in columns])
        raw.executemany(insert, rows)
        raw.commit()
    raw.execute("ANALYZE")
    raw.close()
    return start, time.perf_counter() - t0


def personalizer_slot_fill(url: str, n: int, slots: int) -> tuple[datetime, float]:
    """A loop with `n` learned-from multi-slot events of `slots` slots over PERSONALIZER_DAYS days:
    the window's start and the seconds the fill took.

    SEED_RANKS multi-slot ranks and rewards go through the service (multislot/events.py), which
    creates the loop, learns its theta and writes the rows as it writes them; the `n` events of the
    window are copies of such a row inserted in bulk, each with its own context (a fresh number),
    and per slot its own served distribution over the actions it was sampled among (not excluded
    for it, not taken by the slots before it), an action drawn from it and a reward with a hidden
    preference of each user kind and slot."""
    from service.db import make_engine
    from service.migrate import upgrade
    from service.personalizer.multislot import events
    from service.personalizer.multislot.requests import MultiSlotRequest, SlotRequest
    from service.personalizer.service import Personalizer

    upgrade(url)
    engine = make_engine(url)
    loops = Personalizer(engine)
    k = PERSONALIZER_ACTIONS
    ids = [f"article-{j}" for j in range(k)]
    actions = [{"id": i, "features": [{"topic": {"name": i, "length": 1.0 + j}}]} for j, i in enumerate(ids)]
    slot_requests = [
        SlotRequest(f"slot-{p}", [{"place": {"rank": float(p + 1)}}], [ids[(p + 1) % k]] if p else [],
                    ids[p % k])
        for p in range(slots)
    ]  # fmt: skip
    rng = np.random.default_rng(11)
    for t in range(SEED_RANKS):
        kind = "ab"[t % 2]
        context = [{"user": {"age": float(rng.random()), "kind": kind}}]
        answer = events.rank_alone(
            loops, "", MultiSlotRequest(context, actions, slot_requests, f"seed-{t}", False)
        )
        served = [s["rewardActionId"] for s in answer.slots]
        rewards = [(f"slot-{p}", float(served[p] == ids[(p + 3 * (kind == "b")) % k])) for p in range(slots)]
        events.reward(loops, "", f"seed-{t}", rewards)
    engine.dispose()
    start = datetime.now(UTC).replace(microsecond=0) - timedelta(days=PERSONALIZER_DAYS + 1)
    raw = sqlite3.connect(url.removeprefix("sqlite:///"))
    raw.row_factory = sqlite3.Row
    template = dict(raw.execute("SELECT * FROM personalizer_slot_events LIMIT 1").fetchone())
    stored = orjson.loads(template["slots"])
    columns = list(template)
    marks = ", ".join("?" * len(columns))
    insert = f"INSERT INTO personalizer_slot_events ({', '.join(columns)}) VALUES ({marks})"
    t0 = time.perf_counter()
    raw.execute("PRAGMA synchronous=OFF")  # the fill only: it is not what is measured
    for lo in range(0, n, 20_000):
        m = min(20_000, n - lo)
        ages, kinds = rng.random(m), rng.integers(0, 2, m)
        # per slot, every event at once: its distribution over the actions it may take, a draw, a reward
        taken = np.zeros((m, k), dtype=np.bool_)
        drawn = []
        for p, slot in enumerate(stored):
            allowed = ~taken & ~np.isin(np.array(ids), slot["excluded"])[None, :]
            z = np.where(allowed, np.exp(rng.normal(size=(m, k))), 0.0)
            count = allowed.sum(axis=1, keepdims=True)
            shares = np.where(allowed, 0.8 * z / z.sum(axis=1, keepdims=True) + 0.2 / count, 0.0)
            chosen = (shares.cumsum(axis=1) < rng.random((m, 1))).sum(axis=1).clip(0, k - 1)
            chosen = np.where(allowed[np.arange(m), chosen], chosen, allowed.argmax(axis=1))  # rounding
            taken[np.arange(m), chosen] = True
            reward = (chosen == (p + 3 * kinds) % k) + 0.1 * rng.normal(size=m)
            drawn.append((allowed, shares, chosen, reward))
        rows = []
        for j in range(m):
            at = start + timedelta(seconds=(lo + j) * PERSONALIZER_DAYS * 86_400 / n)
            logged, states = [], []
            for slot, (allowed, shares, chosen, reward) in zip(stored, drawn, strict=True):
                a, r = int(chosen[j]), float(reward[j])
                probabilities = shares[j].tolist()
                logged.append({
                    **slot, "chosen": a, "probability": probabilities[a], "probabilities": probabilities,
                    "allowed": np.flatnonzero(allowed[j]).tolist(), "policyChoice": a,
                })  # fmt: skip
                states.append({"reward": r, "count": 1, "applied": r, "source": "client"})
            row = {
                **template,
                "event_id": f"bench-{lo + j:08d}",
                "context": orjson.dumps([{"user": {"age": float(ages[j]), "kind": "ab"[kinds[j]]}}]).decode(),
                "slots": orjson.dumps(logged).decode(),
                "rewards": orjson.dumps(states).decode(),
                "reward_count": slots,
                **_event_times(at),
            }  # fmt: skip
            rows.append([row[c] for c in columns])
        raw.executemany(insert, rows)
        raw.commit()
    raw.execute("ANALYZE")
    raw.close()
    return start, time.perf_counter() - t0


def personalizer_evaluation(url: str, start: datetime, n: int, largest: int) -> str:
    """An evaluation of the window of the first `n` of the `largest` events, created as the API
    creates it (the four candidates every evaluation scores: online, baseline, random, the current
    model)."""
    from service.db import make_engine
    from service.personalizer.evaluation_models import PersonalizerEvaluation
    from service.personalizer.evaluations import create_evaluation
    from service.personalizer.service import Personalizer

    engine = make_engine(url)
    end = start + timedelta(seconds=n * PERSONALIZER_DAYS * 86_400 / largest)
    evaluation = create_evaluation(
        Personalizer(engine), "", name=f"bench {n}", start=start, end=end, policies=[], experiment=False
    )
    with engine.begin() as conn:  # one seed for every run, so that the old and new trees' results compare
        conn.execute(
            update(PersonalizerEvaluation)
            .where(PersonalizerEvaluation.id == evaluation.id)
            .values(request={**evaluation.request, "seed": 1})
        )
    engine.dispose()
    return evaluation.id


def child_personalizer_work(url: str) -> None:
    """In a fresh process (the tree to measure first on sys.path): the real worker loop until the
    queue is empty, with its wall time, CPU time and peak memory."""
    from service.config import Settings
    from service.queue.worker import Worker
    from service.tasks import WORKER_TASKS

    t0, c0 = time.perf_counter(), time.process_time()
    done = Worker(Settings(database_url=url), WORKER_TASKS).run(burst=True)
    seconds, cpu = time.perf_counter() - t0, time.process_time() - c0
    print(json.dumps({"jobs": done, "seconds": seconds, "cpu": cpu, "maxrss_mb": _maxrss_mb()}))


def personalizer_work(tree: Path, url: str) -> dict[str, Any]:
    out = subprocess.run(
        [sys.executable, __file__, "--personalizer-work", url], capture_output=True, text=True,
        check=True, cwd=ROOT, env={**os.environ, "PGS_BENCH_TREE": str(tree), "OPENBLAS_NUM_THREADS": "1"},
    )  # fmt: skip
    return json.loads(out.stdout.strip().splitlines()[-1])  # type: ignore[no-any-return]


def personalizer_result(url: str, evaluation_id: str) -> dict[str, Any]:
    engine = create_engine(url)
    with engine.connect() as conn:
        status, result, error = conn.execute(
            text("SELECT status, result, error FROM jobs WHERE id = :id"), {"id": evaluation_id}
        ).one()
    engine.dispose()
    if status != "succeeded":
        raise SystemExit(f"evaluation {evaluation_id} {status}: {error}")
    return result if isinstance(result, dict) else json.loads(result)


def bench_personalizer(
    sizes: list[int], old_tree: Path | None, slots: int = 0, old_sizes: list[int] | None = None
) -> None:
    """Each evaluation run by a worker in a fresh process, the old tree's (if given) and this one's
    in turn at each size (this machine is shared: ratios of runs minutes apart measure the load).
    With `slots`, the window's events are multi-slot ones of that many slots (`multiSlot`); the old
    tree runs at `old_sizes` only (default: every size)."""
    with tempfile.TemporaryDirectory() as tmp:
        url = f"sqlite:///{tmp}/bench.db"
        if slots:
            start, seconds = personalizer_slot_fill(url, max(sizes), slots)
            what = f"multi-slot events of {slots} slots"
        else:
            start, seconds = personalizer_fill(url, max(sizes))
            what = "events"
        print(
            f"\n## Personalizer evaluations, SQLite: {max(sizes):,} {what} ({PERSONALIZER_ACTIONS} actions, "
            f"{PERSONALIZER_DAYS} days) inserted in {seconds:.1f} s; 4 candidates; the real worker"
        )
        idle = personalizer_work(ROOT, url)
        print(f"baseline: the worker process with nothing to do peaks at {idle['maxrss_mb']:.0f} MB")
        print(
            "| tree | events in the window | events evaluated | wall (s) | CPU (s) | CPU us/event | peak MB "
            "| above idle MB |"
        )
        print("|---|---:|---:|---:|---:|---:|---:|---:|")
        trees = [("old", old_tree)] if old_tree else []
        trees.append(("new", ROOT))
        figures: dict[tuple[str, int], dict[str, Any]] = {}
        estimates: dict[tuple[str, int], dict[str, Any]] = {}
        for n in sizes:
            for name, tree in trees:
                if name == "old" and old_sizes is not None and n not in old_sizes:
                    continue
                evaluation_id = personalizer_evaluation(url, start, n, max(sizes))
                work = personalizer_work(tree, url)
                assert work["jobs"] == 1, work
                result = personalizer_result(url, evaluation_id)
                figures[(name, n)], estimates[(name, n)] = work, result
                evaluated = result["multiSlot"]["events"] if slots else result["events"]
                cut = " (cut)" if result.get("truncated") or evaluated < n else ""
                print(
                    f"| {name} | {n:,} | {evaluated:,}{cut} | {work['seconds']:.1f} | {work['cpu']:.1f} | "
                    f"{work['cpu'] / evaluated * 1e6:.1f} | {work['maxrss_mb']:.0f} | "
                    f"{work['maxrss_mb'] - idle['maxrss_mb']:.0f} |"
                )
        first, last = figures[("new", sizes[0])], figures[("new", sizes[-1])]
        print(
            f"new tree, {sizes[-1] // sizes[0]}x the events: "
            f"{last['seconds'] / first['seconds']:.1f}x the time, "
            f"{last['maxrss_mb'] / first['maxrss_mb']:.2f}x the peak memory"
        )
        for n in sizes:
            old, new = estimates.get(("old", n)), estimates[("new", n)]
            if old is None:
                continue
            if slots and old["multiSlot"]["events"] == n:
                difference = _largest_difference(old["multiSlot"], new["multiSlot"])
                print(
                    f"{n:,} events: the old and the new tree's multiSlot differ by {difference:.1e} at most"
                )
            elif not slots and old["events"] == n:
                print(f"{n:,} events: the old and the new tree's results are "
                      f"{'identical' if old == new else 'DIFFERENT'}")  # fmt: skip
        for n in sizes:
            for name, _ in trees:
                if (name, n) not in estimates:
                    continue
                result = estimates[(name, n)]
                if slots:
                    every = result["multiSlot"]["allSlots"]
                    print(f"    {name} {every['events']:,} events, all slots: " + ", ".join(
                        f"{p['name']} ips {p['estimates']['ips']['estimate']:+.6f}"
                        for p in every["policyResults"]
                    ))  # fmt: skip
                else:
                    print(f"    {name} {result['events']:,} events: " + ", ".join(
                        f"{p['name']} dr {p['estimates']['dr']['estimate']:+.6f}"
                        for p in result["policyResults"]
                    ))  # fmt: skip


def _largest_difference(old: Any, new: Any) -> float:
    """The largest relative difference of two answers' numbers (inf where anything else differs)."""
    if isinstance(old, dict) and isinstance(new, dict) and old.keys() == new.keys():
        return max((_largest_difference(old[k], new[k]) for k in old), default=0.0)
    if isinstance(old, list) and isinstance(new, list) and len(old) == len(new):
        return max((_largest_difference(a, b) for a, b in zip(old, new, strict=True)), default=0.0)
    if isinstance(old, float) and isinstance(new, float):
        return 0.0 if old == new else abs(old - new) / max(abs(old), abs(new))
    return 0.0 if old == new else math.inf


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--personalizer", action="store_true", help="the Personalizer evaluation instead")
    parser.add_argument("--old-tree", type=Path, help="--personalizer: a checkout of the old engine")
    parser.add_argument(
        "--slots", type=int, default=0, help="--personalizer: multi-slot events of this many slots instead"
    )
    parser.add_argument(
        "--old-sizes", help="--personalizer: the sizes the old tree runs at (default: --sizes)"
    )
    parser.add_argument("--personalizer-work", metavar="URL", help=argparse.SUPPRESS)
    parser.add_argument("--sizes", help="100000,1000000 (--personalizer: 100000,300000,1000000)")
    parser.add_argument("--backends", default="sqlite,postgresql")
    parser.add_argument("--postgres", default="postgresql+psycopg://postgres@127.0.0.1:5432")
    parser.add_argument("--work", metavar="URL", help=argparse.SUPPRESS)
    parser.add_argument("--read", nargs=3, metavar=("URL", "POLICY", "N"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.personalizer_work:
        child_personalizer_work(args.personalizer_work)
        return
    if args.work:
        child_work(args.work)
        return
    if args.read:
        child_read(args.read[0], args.read[1], int(args.read[2]))
        return
    default = PERSONALIZER_SIZES if args.personalizer else (100_000, 1_000_000)
    sizes = sorted(int(s) for s in args.sizes.split(",")) if args.sizes else list(default)
    print(
        f"bench/evaluation.py: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f}, "
        f"{datetime.now(UTC):%Y-%m-%d %H:%M} UTC"
    )
    if args.personalizer:
        old_sizes = [int(x) for x in args.old_sizes.split(",")] if args.old_sizes else None
        bench_personalizer(sizes, args.old_tree, args.slots, old_sizes)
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
