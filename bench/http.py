"""HTTP benchmark: decisions and rewards of the service, against a bare FastAPI endpoint.

What it measures
----------------
Throughput (req/s) and latency (p50, p99) of

* ``bare``      - ``POST /echo`` on a tiny FastAPI app defined in this file: a pydantic body of the
                  same size as a decision request, a response shaped like a decision. It is the
                  ceiling: what uvicorn + FastAPI cost on this machine with nothing behind them.
* ``decisions`` - ``POST /v1/policies/{id}/decisions`` ``{"state": [1.0]}`` on a ``hello_world``
                  policy: one sampled, recorded (committed before the response) decision each.
* ``rewards``   - ``POST /v1/decisions/{id}/reward`` ``{"reward": 1.0}``: one online update each. A
                  decision takes one reward, so a pool of fresh decision ids is made beforehand
                  (through the decisions endpoint, untimed) and each request uses the next one.

* ``batch-N``   - ``POST /v1/policies/{id}/decisions/batch`` with N states ``[1.0]`` (N in
                  ``--batch-sizes``, by default 1, 16, 256 and 1,024): N recorded decisions a request,
                  committed together. Reported as requests/s and decisions/s.

and the service's figures as ratios to the bare endpoint (targets, reported and not enforced:
decisions >= 95 % of the bare req/s, rewards >= 80 %); the batch phases' decisions/s also as a
ratio to the single decisions' req/s of the same round (target, reported and not enforced: 50,000
decisions/s at batch 256, what Vowpal Wabbit's daemon serves in predictions, unlogged).

Both servers are started by this script on free ports on 127.0.0.1, with the same uvicorn settings
(one process, log level warning, so no access log): the service as ``python -m service.cli serve``
on a fresh SQLite file in a temporary directory (``PGS_DATABASE_URL``, ``PGS_LOG_LEVEL=warning``),
the bare app as ``python -m bench.harness serve-bare`` (bench/harness.py, the part the HTTP
benchmarks share). They are stopped by PID at the end, also on
Ctrl-C, SIGTERM or an error.

The load comes from another process at a fixed concurrency (16 connections by default): ``wrk``
with a small Lua script where it is installed (``apt-get install wrk``; cheap per request), else
a minimal asyncio HTTP/1.1 client in this process. Each phase is a warm-up (not counted) and then a fixed
duration. Every response's status is counted; non-2xx responses and transport errors are
reported for each phase, and the exit status is 1 if a measured phase had any. The client's and
the server's CPU use during each phase are printed: a client near 100 % of a core (per wrk thread)
is the bottleneck, not the server.

Latency percentiles: the Python client reports the raw distribution of response times. wrk applies
its coordinated-omission correction (for a response slower than the mean interval between requests
it adds the samples that a client sending at a constant rate would have seen), so one stall of
100 ms weighs like the requests it held up: wrk's p99 is higher than a raw p99 whenever the server
stalls now and then. Compare percentiles measured with the same client only.

* ``sequential`` - one client, one keep-alive connection: a decision, then its reward, for
                  ``--sequential`` seconds on each server (on the bare endpoint two ``/echo``); the
                  p50 of its requests beside the bare endpoint's (target: <= 2.0 ms).
* ``decisions@N``, ``rewards@N`` - the sweep (``--sizes``): the same two phases on a policy of N
                  parameters (12, 1,000, 10,000, 100,000: (features + bias) x actions, a dense state
                  of the same numbers each request, the service's default learner). Reported as rates
                  (target: 2,000 rewards/s at 100,000).

How to run
----------
    .venv/bin/python bench/http.py [--rounds 3] [--duration 10] [--concurrency 16] [--json]
        [--database sqlite|postgresql] [--sizes 12,1000,10000,100000] [--old-tree DIR]

``--database postgresql``: each service on a fresh database of the server ``--postgres``
(default 127.0.0.1:5432, as the tests), dropped at the end. ``--old-tree DIR``: a second service
from another checkout (its own ``.venv``, ``make setup`` there), measured in the same rounds
(phases ``old-...``), and a before/after table of medians at the end; issue 24's table is

    .venv/bin/python bench/http.py --old-tree DIR --sizes 12,1000,10000,100000 [--database postgresql]

Rounds: the three phases run in turn (bare, decisions, rewards), ``--rounds`` times, both servers
staying up; each round is reported, then the median of the rounds' ratios with the lowest and
highest. On a shared machine the load drifts over a minute; alternating short rounds lets every
phase see the same drift, and the median is not moved by one disturbed round.

Other options: ``--warmup S``, ``--client {auto,wrk,python}``, ``--wrk-threads N``,
``--pool-factor F`` (size of the reward pool relative to the decision rate), ``--profile DIR``
(record the service with py-spy during its measured phases, into DIR/*.txt; py-spy pauses the
process for each sample so that every stack is whole, which perturbs the figures),
``--keep`` (keep the temporary directory with the database and server logs).
"""

from __future__ import annotations

import os
import sys

# Run as `python bench/http.py`, this file's folder is sys.path[0] and the file itself would shadow
# the standard library's `http` package (which httpx, uvicorn and starlette import): put the
# repository there instead, where bench.harness is found.
if sys.path and os.path.realpath(sys.path[0] or os.curdir) == os.path.dirname(os.path.realpath(__file__)):
    sys.path[0] = os.path.dirname(os.path.dirname(os.path.realpath(__file__)))

import argparse
import asyncio
import json
import math
import shutil
import signal
import statistics
import tempfile
import time
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path
from types import FrameType
from typing import Any

from bench.harness import (
    DECISION_BODY,
    REWARD_BODY,
    WRK_MISSING,
    Connection,
    LoadGen,
    Phase,
    Sequential,
    Server,
    Target,
    WrkLoad,
    host_port,
    load_generator,
    log,
    make_policy,
    make_sized_policy,
    run_phase,
    run_sequential,
    service_trees,
    sized_state,
    start_bare,
    tree_service,
)

TARGETS = {"decisions": 0.95, "rewards": 0.80}
PG_TARGETS = {"decisions": 0.80, "rewards": 0.60}  # issue 24: a round trip per batch is not free
BATCH_TARGET = (256, 50_000)  # decisions/s at this batch size
SEQUENTIAL_TARGET_MS = 2.0  # issue 24: one client's p50, decision and reward
LARGE_REWARDS_TARGET = (100_000, 2_000)  # rewards/s at this many parameters
SIZES = {12: (5, 2), 1_000: (99, 10), 10_000: (99, 100), 100_000: (999, 100)}
"""Parameters of the sweep's policies -> (features, actions): (features + bias) x actions."""
POSTGRES = "postgresql+psycopg://postgres@127.0.0.1:5432"


def batch_body(size: int) -> bytes:
    return json.dumps({"states": [[1.0]] * size}).encode()


# --------------------------------------------------------------------------------------------------
# Set-up of the service: a pool of fresh decisions for the reward phase


def make_pool(
    base: str, policy_id: str, count: int, concurrency: int, body: bytes = DECISION_BODY
) -> list[str]:
    """`count` fresh decision ids, made through the decisions endpoint."""
    host, port = host_port(base)
    request = Connection.request("POST", host, port, f"/v1/policies/{policy_id}/decisions", body)

    async def run() -> list[str]:
        ids: list[str] = []
        left = count

        async def worker() -> None:
            nonlocal left
            conn = Connection(host, port)
            try:
                while left > 0:
                    left -= 1
                    status, body = await conn.send(request)
                    if status != 201:
                        raise RuntimeError(f"making the reward pool: {status} {body[:500]!r}")
                    ids.append(json.loads(body)["id"])
            finally:
                await conn.close()

        await asyncio.gather(*(worker() for _ in range(concurrency)))
        return ids

    return asyncio.run(run())


# --------------------------------------------------------------------------------------------------
# Profiles


def summarize_profile(path: Path, top: int = 12) -> list[str]:
    """Where the samples of a py-spy raw profile fall: per thread, and the heaviest leaf functions."""
    threads: Counter[str] = Counter()
    leaves: Counter[str] = Counter()
    total = 0
    for line in path.read_text(errors="replace").splitlines():
        stack, _, count = line.rpartition(" ")
        if not stack or not count.isdigit():
            continue
        frames = stack.split(";")
        n = int(count)
        total += n
        thread = next((f for f in frames if f.startswith("thread ")), "?")
        threads[thread] += n
        leaves[frames[-1]] += n
    if not total:
        return [f"{path}: no samples"]
    lines = [f"{path}: {total} samples"]
    lines += [f"  {100 * n / total:5.1f}%  {t}" for t, n in threads.most_common()]
    lines += ["  heaviest leaf frames:"]
    lines += [f"  {100 * n / total:5.1f}%  {f}" for f, n in leaves.most_common(top)]
    return lines


# --------------------------------------------------------------------------------------------------
# Report


def report(phases: dict[str, Phase], config: dict[str, Any]) -> dict[str, Any]:
    bare = phases.get("bare")
    ratios: dict[str, dict[str, float | bool]] = {}
    targets = PG_TARGETS if config["database"] == "postgresql" else TARGETS
    for name, phase in phases.items():
        target = None if "@" in name else targets.get(_kind(name))  # the sweep: rates, not shares
        if target is None or bare is None or bare.rps <= 0:
            continue
        ratio = phase.rps / bare.rps
        ratios[name] = {
            "rps_ratio": ratio,
            "target": target,
            "meets_target": ratio >= target,
            "p50_ratio": phase.p50_ms / bare.p50_ms,
            "p99_ratio": phase.p99_ms / bare.p99_ms,
        }
    return {
        "config": config,
        "phases": {k: asdict(v) for k, v in phases.items()},
        "ratios": ratios,
        "errors": sum(p.non_2xx + p.transport_errors for p in phases.values()),
        "batches": batch_figures(phases),
    }


def _kind(phase: str) -> str:
    """decisions or rewards (or another phase's name) of "old-rewards@1000" and the like."""
    return phase.removeprefix("old-").partition("@")[0]


def batch_figures(phases: dict[str, Phase]) -> list[dict[str, Any]]:
    """Each batch phase's requests/s and decisions/s, the latter also as a ratio to the single
    decisions' req/s of the same round."""
    single = phases.get("decisions")
    out = []
    for phase in phases.values():
        if not phase.name.startswith("batch-"):
            continue
        per_second = phase.rps * phase.decisions_per_request
        out.append({
            "size": phase.decisions_per_request, "requests_per_s": phase.rps, "decisions_per_s": per_second,
            "ratio_to_single": per_second / single.rps if single is not None and single.rps > 0 else None,
            "p50_ms": phase.p50_ms, "p99_ms": phase.p99_ms,
        })  # fmt: skip
    return out


def print_report(result: dict[str, Any]) -> None:
    cfg = result["config"]
    print(
        f"\nclient {cfg['client']}, concurrency {cfg['concurrency']}, {cfg['duration']:g} s per phase "
        f"(after {cfg['warmup']:g} s warm-up), {cfg['cpus']} CPUs; "
        + ", ".join(f"{name}: loop={s['loop']} http={s['http']}" for name, s in cfg["servers"].items())
    )
    head = (
        f"{'phase':<10} {'req/s':>8} {'p50 ms':>8} {'p99 ms':>8} {'max ms':>8} {'requests':>9} "
        f"{'non-2xx':>8} {'net err':>8} {'client cpu':>11} {'server cpu':>11}  statuses"
    )
    print(head)
    print("-" * len(head))
    if cfg["client"] == "wrk":
        print("(wrk latency percentiles include its coordinated-omission correction; see the docstring)")
    for p in result["phases"].values():
        server = "n/a" if p["server_cpu_pct"] is None else f"{p['server_cpu_pct']:.0f}%"
        client = f"{p['client_cpu_pct']:.0f}%/{p['client_cores']}c"
        print(
            f"{p['name']:<10} {p['rps']:>8.0f} {p['p50_ms']:>8.2f} {p['p99_ms']:>8.2f} {p['max_ms']:>8.1f} "
            f"{p['requests']:>9} {p['non_2xx']:>8} {p['transport_errors']:>8} {client:>11} {server:>11}  "
            f"{json.dumps(p['statuses'])}"
        )
        for note in p["notes"]:
            print(f"  ! {p['name']}: {note}")
    print()
    for name, r in result["ratios"].items():
        verdict = "meets" if r["meets_target"] else "BELOW"
        print(
            f"{name:<10} {100 * r['rps_ratio']:5.1f}% of bare req/s "
            f"({verdict} the {100 * r['target']:.0f}% target); "
            f"p50 x{r['p50_ratio']:.2f}, p99 x{r['p99_ratio']:.2f} of bare"
        )
    if result["batches"]:
        print(f"\n{'batch':>6} {'req/s':>8} {'decisions/s':>12} {'x single':>9} {'p50 ms':>8} {'p99 ms':>8}")
        for b in result["batches"]:
            ratio = "n/a" if b["ratio_to_single"] is None else f"x{b['ratio_to_single']:.1f}"
            print(
                f"{b['size']:>6} {b['requests_per_s']:>8.0f} {b['decisions_per_s']:>12.0f} {ratio:>9} "
                f"{b['p50_ms']:>8.2f} {b['p99_ms']:>8.2f}"
            )
    for p in result["phases"].values():
        cores = p["client_cores"]
        if p["client_cpu_pct"] >= 85 * cores:
            print(
                f"  ! {p['name']}: the client used {p['client_cpu_pct']:.0f}% CPU on {cores} core(s): "
                "it is likely the bottleneck (try --client wrk)"
            )
    if result["errors"]:
        print(
            f"\n{result['errors']} non-2xx responses or transport errors in the measured phases (see above)"
        )
    for p in result["phases"].values():
        if p["profile"] and Path(p["profile"]).exists():
            print()
            print("\n".join(summarize_profile(Path(p["profile"]))))


# --------------------------------------------------------------------------------------------------
# Main


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0] if __doc__ else None)
    parser.add_argument(
        "--duration", type=float, default=10.0, help="measured seconds per phase (default 10)"
    )
    parser.add_argument(
        "--rounds",
        type=int,
        default=3,
        help="repeat bare, decisions, rewards this many times in turn; report the median (default 3)",
    )
    parser.add_argument("--warmup", type=float, default=3.0, help="warm-up seconds per phase (default 3)")
    parser.add_argument("--concurrency", type=int, default=16, help="connections in flight (default 16)")
    parser.add_argument(
        "--client",
        choices=["auto", "wrk", "python"],
        default="auto",
        help="load generator: wrk if installed (auto), or the asyncio client",
    )
    parser.add_argument("--wrk-threads", type=int, default=1, help="wrk threads (default 1)")
    parser.add_argument(
        "--pool-factor",
        type=float,
        default=1.5,
        help="reward pool = factor x decision rate x (warm-up + duration) (default 1.5)",
    )
    parser.add_argument(
        "--profile",
        type=Path,
        metavar="DIR",
        help="py-spy record the service's measured phases into DIR (perturbs the figures)",
    )
    parser.add_argument(
        "--batch-sizes",
        default="1,16,256,1024",
        help="states per batch decision request, one phase each; empty: none (default 1,16,256,1024)",
    )
    parser.add_argument(
        "--only-batches", action="store_true", help="skip the bare, decisions and rewards phases"
    )
    parser.add_argument(
        "--database", choices=["sqlite", "postgresql"], default="sqlite",
        help="the service's database: a fresh SQLite file, or a fresh PostgreSQL database (--postgres)",
    )  # fmt: skip
    parser.add_argument(
        "--postgres", default=POSTGRES, help=f"PostgreSQL server URL, without a database (default {POSTGRES})"
    )
    parser.add_argument(
        "--sizes", default="",
        help="policy sizes in parameters for the sweep (decisions and rewards each), e.g. "
        f"{','.join(map(str, SIZES))}; empty: none (default)",
    )  # fmt: skip
    parser.add_argument(
        "--sequential", type=float, default=5.0,
        help="seconds of one sequential client (decision then reward) on each server; 0: none (default 5)",
    )  # fmt: skip
    parser.add_argument(
        "--old-tree", type=Path, metavar="DIR",
        help="also serve the checkout in DIR (its own .venv) and measure it in the same rounds: before/after",
    )  # fmt: skip
    parser.add_argument("--json", action="store_true", help="print the result as JSON on stdout")
    parser.add_argument("--keep", action="store_true", help="keep the temporary directory (database, logs)")
    args = parser.parse_args(argv)
    try:
        args.batch_sizes = [int(x) for x in args.batch_sizes.split(",") if x.strip()]
        args.sizes = [int(x) for x in args.sizes.split(",") if x.strip()]
    except ValueError:
        parser.error("--batch-sizes and --sizes take numbers separated by commas, e.g. 1,16,256,1024")
    unknown = [n for n in args.sizes if n not in SIZES]
    if unknown:
        parser.error(f"--sizes: {unknown} not among {sorted(SIZES)}")
    if args.duration <= 0 or args.warmup < 0 or args.concurrency < 1 or args.sequential < 0:
        parser.error("--duration must be > 0, --warmup >= 0, --concurrency >= 1, --sequential >= 0")
    if args.old_tree is not None and not (args.old_tree / ".venv" / "bin" / "python").exists():
        parser.error(f"--old-tree: no {args.old_tree}/.venv/bin/python (run make setup there)")
    return args


def _raise_interrupt(signum: int, _frame: FrameType | None) -> None:
    raise KeyboardInterrupt(f"signal {signum}")


@dataclass
class Service:
    """One service under test: this checkout's (label "new") or --old-tree's ("old")."""

    label: str
    server: Server
    policy_id: str = ""
    sized: dict[int, str] = field(default_factory=dict)  # parameters -> policy id

    def phase(self, name: str) -> str:
        """Its phases' names: this checkout's unprefixed (as before), the old tree's "old-..."."""
        return name if self.label == "new" else f"{self.label}-{name}"


def database_urls(
    args: argparse.Namespace, workdir: Path, labels: list[str]
) -> tuple[dict[str, str], list[str]]:
    """Each service's fresh database (SQLite files in `workdir`, or PostgreSQL databases made here:
    the second list, dropped at the end)."""
    if args.database == "sqlite":
        return {label: f"sqlite:///{workdir / f'pgs-{label}.db'}" for label in labels}, []
    from sqlalchemy import create_engine, text

    names = [f"pgs_bench_{os.getpid()}_{label}" for label in labels]
    admin = create_engine(f"{args.postgres}/postgres", isolation_level="AUTOCOMMIT")
    with admin.connect() as conn:
        for name in names:
            conn.execute(text(f'DROP DATABASE IF EXISTS "{name}"'))
            conn.execute(text(f'CREATE DATABASE "{name}"'))
    admin.dispose()
    return {label: f"{args.postgres}/{name}" for label, name in zip(labels, names, strict=True)}, names


def drop_databases(args: argparse.Namespace, names: list[str]) -> None:
    if not names:
        return
    from sqlalchemy import create_engine, text

    admin = create_engine(f"{args.postgres}/postgres", isolation_level="AUTOCOMMIT")
    with admin.connect() as conn:
        for name in names:
            conn.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
    admin.dispose()


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    signal.signal(signal.SIGTERM, _raise_interrupt)  # stop the servers on SIGTERM too
    signal.signal(signal.SIGINT, signal.default_int_handler)  # and on Ctrl-C, even if started ignoring it

    if args.client == "wrk" and shutil.which("wrk") is None:
        log(WRK_MISSING)
        return 2
    workdir = Path(tempfile.mkdtemp(prefix="pgs-bench-"))
    gen = load_generator(args.client, args.concurrency, args.wrk_threads, workdir)
    if args.profile is not None:
        args.profile.mkdir(parents=True, exist_ok=True)
    servers: list[Server] = []
    rounds: list[dict[str, Phase]] = []
    sequential: list[dict[str, Sequential]] = []
    databases: list[str] = []
    trees = service_trees(args.old_tree)
    try:
        urls, databases = database_urls(args, workdir, list(trees))
        services = []
        for label, (python, tree) in trees.items():
            server = tree_service(label, python, tree, urls[label], workdir)
            servers.append(server)
            services.append(Service(label, server))
        bare = start_bare(workdir)
        servers.append(bare)
        log(
            ", ".join(f"{s.label} service pid {s.server.pid} on {s.server.base}" for s in services)
            + f" ({args.database}); bare pid {bare.pid} on {bare.base}; load generator {gen.name}"
        )
        for s in services:
            s.server.wait_ready()
        bare.wait_ready()
        stacks = {server.name: server_stack(server.pid) for server in servers}
        log(f"event loop and HTTP parser of each server: {stacks}")
        for s in services:
            s.policy_id = make_policy(s.server.base)
            s.sized = {n: make_sized_policy(s.server.base, *SIZES[n]) for n in args.sizes}
        for number in range(1, args.rounds + 1):
            log(f"round {number} of {args.rounds}")
            rounds.append(measure_round(gen, services, bare, args))
            if args.sequential > 0 and not args.only_batches:
                sequential.append(measure_sequential(services, bare, args.sequential))
    except KeyboardInterrupt:
        log("interrupted: stopping the servers")
        return 130
    finally:
        for server in reversed(servers):
            server.stop()
        drop_databases(args, databases)
        if args.keep:
            log(f"kept {workdir}")
        else:
            shutil.rmtree(workdir, ignore_errors=True)

    config = {
        "client": gen.name,
        "concurrency": args.concurrency,
        "duration": args.duration,
        "warmup": args.warmup,
        "wrk_threads": gen.threads if isinstance(gen, WrkLoad) else None,
        "servers": stacks,
        "cpus": os.cpu_count(),
        "database": args.database,
        "python": sys.version.split()[0],
        "old_tree": None if args.old_tree is None else str(args.old_tree),
    }
    results = [report(phases, config) for phases in rounds]
    summary = median_ratios(results)
    table = before_after(results, sequential, args.sizes)
    if args.json:
        print(json.dumps({
            "rounds": results, "median_ratios": summary, "sequential": [
                {k: {**asdict(v), "rounds_per_s": v.rounds_per_s} for k, v in r.items()} for r in sequential
            ], "table": table,
        }, indent=2))  # fmt: skip
    else:
        for number, result in enumerate(results, 1):
            print(f"\n=== round {number} of {len(results)}")
            print_report(result)
        print_summary(summary, len(results))
        print_table(table, config)
    return 1 if any(r["errors"] for r in results) else 0


def server_stack(pid: int) -> dict[str, str]:
    """The event loop and HTTP parser a running uvicorn process uses, read from the shared objects
    it has loaded (uvicorn's `auto` imports uvloop and httptools only to use them)."""
    try:
        maps = Path(f"/proc/{pid}/maps").read_text()
    except OSError:
        return {"loop": "unknown", "http": "unknown"}
    return {
        "loop": "uvloop" if "/uvloop/" in maps else "asyncio",
        "http": "httptools" if "/httptools/" in maps else "h11",
    }


def measure_round(
    gen: LoadGen, services: list[Service], bare: Server, args: argparse.Namespace
) -> dict[str, Phase]:
    """The phases once, back to back, so that they share the machine's load of the moment: bare,
    then each service's decisions and rewards, its sized policies', and (this checkout's) batches."""
    phases: dict[str, Phase] = {}
    if not args.only_batches:
        phases["bare"] = run_phase(
            "bare", gen, Target(bare.base, "/echo", DECISION_BODY), bare, args.warmup, args.duration
        )
        for s in services:
            measure_policy(phases, gen, s, s.policy_id, DECISION_BODY, "", args)
        for size in args.sizes:
            for s in services:
                measure_policy(phases, gen, s, s.sized[size], sized_state(SIZES[size][0]), f"@{size}", args)
    measure_batches(phases, gen, services[0], args)
    return phases


def measure_policy(
    phases: dict[str, Phase], gen: LoadGen, service: Service, policy_id: str, body: bytes, suffix: str,
    args: argparse.Namespace,
) -> None:  # fmt: skip
    """Decisions, then rewards (of a pool of fresh decisions made untimed in between), on one policy."""
    server = service.server
    decisions = Target(server.base, f"/v1/policies/{policy_id}/decisions", body)
    name = service.phase(f"decisions{suffix}")
    phases[name] = run_phase(name, gen, decisions, server, args.warmup, args.duration, args.profile)
    seconds = args.warmup + args.duration
    count = max(1000, math.ceil(args.pool_factor * phases[name].rps * seconds))
    name = service.phase(f"rewards{suffix}")
    log(f"[{name}] making a pool of {count} fresh decisions (untimed) ...")
    started = time.perf_counter()
    pool = make_pool(server.base, policy_id, count, max(args.concurrency, 32), body)
    log(f"[{name}] pool made in {time.perf_counter() - started:.1f} s")
    rewards = Target(server.base, "/", REWARD_BODY, pool=pool)
    phases[name] = run_phase(name, gen, rewards, server, args.warmup, args.duration, args.profile)


def measure_batches(
    phases: dict[str, Phase], gen: LoadGen, service: Service, args: argparse.Namespace
) -> None:
    for size in args.batch_sizes:
        name = f"batch-{size}"
        target = Target(
            service.server.base, f"/v1/policies/{service.policy_id}/decisions/batch", batch_body(size)
        )
        phases[name] = run_phase(name, gen, target, service.server, args.warmup, args.duration, args.profile)
        phases[name].decisions_per_request = size


def measure_sequential(services: list[Service], bare: Server, seconds: float) -> dict[str, Sequential]:
    """One client alone on each server, in turn: the latency of a request when nothing else waits."""
    out = {"bare": run_sequential("bare", bare.base, seconds, None)}
    for s in services:
        name = s.phase("sequential")
        out[name] = run_sequential(name, s.server.base, seconds, s.policy_id)
    log("[sequential] " + ", ".join(f"{k}: p50 {v.p50_ms:.2f} ms" for k, v in out.items()))
    return out


def median_ratios(results: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Per target: the median of the rounds' req/s ratios, and the lowest and highest."""
    out: dict[str, dict[str, Any]] = {}
    names = list(dict.fromkeys(name for r in results for name in r["ratios"]))
    for name in names:
        target = next(r["ratios"][name]["target"] for r in results if name in r["ratios"])
        ratios = sorted(r["ratios"][name]["rps_ratio"] for r in results if name in r["ratios"])
        if ratios:
            median = statistics.median(ratios)
            out[name] = {
                "median": median,
                "min": ratios[0],
                "max": ratios[-1],
                "target": target,
                "meets_target": median >= target,
                "rounds": len(ratios),
            }
    return out


def print_summary(summary: dict[str, dict[str, Any]], rounds: int) -> None:
    print(f"\n=== over {rounds} round(s): median req/s ratio to bare (lowest-highest)")
    for name, s in summary.items():
        verdict = "meets" if s["meets_target"] else "BELOW"
        print(
            f"{name:<18} {100 * s['median']:5.1f}% ({100 * s['min']:.1f}-{100 * s['max']:.1f}%), "
            f"{verdict} the {100 * s['target']:.0f}% target"
        )


def _median(values: list[float]) -> float | None:
    return statistics.median(values) if values else None


def before_after(
    results: list[dict[str, Any]], sequential: list[dict[str, Sequential]], sizes: list[int]
) -> list[dict[str, Any]]:
    """The issue's figures, the median over the rounds, this checkout's ("new") and the old tree's
    side by side (None where a figure was not measured): req/s ratios to the bare endpoint of the
    same round, rates for the sweep and the batches, the sequential client's p50 in ms."""

    def ratio(name: str) -> float | None:
        return _median([r["ratios"][name]["rps_ratio"] for r in results if name in r["ratios"]])

    def rate(name: str) -> float | None:
        return _median([r["phases"][name]["rps"] for r in results if name in r["phases"]])

    def cpu(name: str) -> float | None:
        return _median([
            1e6 * r["phases"][name]["server_cpu_pct"] / 100 * r["phases"][name]["seconds"]
            / r["phases"][name]["requests"]
            for r in results
            if name in r["phases"] and r["phases"][name]["server_cpu_pct"] is not None
            and r["phases"][name]["requests"]
        ])  # fmt: skip

    def seq(name: str) -> float | None:
        return _median([r[name].p50_ms for r in sequential if name in r])

    rows = [
        {"figure": "decisions, share of bare", "unit": "%", "new": ratio("decisions"),
         "old": ratio("old-decisions"), "bare": None},
        {"figure": "rewards, share of bare", "unit": "%", "new": ratio("rewards"),
         "old": ratio("old-rewards"), "bare": None},
        {"figure": "decisions req/s", "unit": "/s", "new": rate("decisions"), "old": rate("old-decisions"),
         "bare": rate("bare")},
        {"figure": "rewards req/s", "unit": "/s", "new": rate("rewards"), "old": rate("old-rewards"),
         "bare": rate("bare")},
        {"figure": "server CPU per decision (all its threads)", "unit": "us", "new": cpu("decisions"),
         "old": cpu("old-decisions"), "bare": cpu("bare")},
        {"figure": "server CPU per reward", "unit": "us", "new": cpu("rewards"), "old": cpu("old-rewards"),
         "bare": cpu("bare")},
        {"figure": "sequential p50 (decision, reward)", "unit": "ms", "new": seq("sequential"),
         "old": seq("old-sequential"), "bare": seq("bare")},
        {"figure": "sequential rounds/s", "unit": "/s",
         "new": _median([r["sequential"].rounds_per_s for r in sequential if "sequential" in r]),
         "old": _median([r["old-sequential"].rounds_per_s for r in sequential if "old-sequential" in r]),
         "bare": _median([r["bare"].rounds_per_s for r in sequential if "bare" in r])},
    ]  # fmt: skip
    for size in sizes:
        for kind in ("decisions", "rewards"):
            name = f"{kind}@{size}"
            rows.append({"figure": f"{kind}/s, {size:,} parameters", "unit": "/s", "new": rate(name),
                         "old": rate(f"old-{name}"), "bare": rate("bare")})  # fmt: skip
    batches = [b for r in results for b in r["batches"]]
    for size in sorted({b["size"] for b in batches}):
        per_second = _median([b["decisions_per_s"] for b in batches if b["size"] == size])
        rows.append({"figure": f"batch-{size} decisions/s", "unit": "/s", "new": per_second, "old": None,
                     "bare": None})  # fmt: skip
    return rows


def print_table(rows: list[dict[str, Any]], config: dict[str, Any]) -> None:
    old = config.get("old_tree")
    print(f"\n=== before/after, medians over the rounds ({config['database']}; old tree: {old or 'not run'})")
    print("| figure | new | old | bare |\n|---|---|---|---|")

    def cell(value: float | None, unit: str) -> str:
        if value is None:
            return "-"
        if unit == "%":
            return f"{100 * value:.1f} %"
        if unit == "ms":
            return f"{value:.2f} ms"
        if unit == "us":
            return f"{value:.0f} us"
        return f"{value:,.0f}"

    for row in rows:
        print(f"| {row['figure']} | {cell(row['new'], row['unit'])} | {cell(row['old'], row['unit'])} | "
              f"{cell(row['bare'], row['unit'])} |")  # fmt: skip


if __name__ == "__main__":
    sys.exit(main())
