"""Overload benchmark: decisions at 4x the sustainable rate for 30 s, and the recovery after.

What it measures
----------------
1. The sustainable rate: a closed loop (``--concurrency`` connections, 16 by default, each sending
   its next decision when the last one is answered) for ``--calibrate`` seconds: decisions answered
   per second.
2. Overload: an open loop at ``--factor`` (4) times that rate for ``--duration`` (30) seconds.
   Arrivals are scheduled at a fixed rate whatever the answers do, as independent users would
   send them (k6's constant-arrival-rate): each is sent on an idle keep-alive connection or a new
   one, at most ``--max-connections`` (2,000) at a time; an arrival that finds them all waiting is
   dropped (counted, and not answered), and a request not answered within ``--timeout`` (10 s) is
   given up. Latency counts from the scheduled time. Printed: the share of arrivals answered
   within 1 s, the share answered 201 within 1 s, the share shed (503 with Retry-After:
   PGS_MAX_PENDING_WRITES), timed out and dropped, p50/p99 of the 201s, the arrival rate the
   client achieved, and reads (one GET of the policy every 0.1 s) during the overload.
3. Recovery: from the moment the overload stops, closed-loop windows of 0.5 s; the time until a
   window reaches 90 % of the sustainable rate (target: within 5 s).

The service runs as ``python -m service.cli serve --workers 0`` on a fresh SQLite file in a
temporary directory, on a free port of 127.0.0.1, stopped by its PID at the end. The client is an
asyncio HTTP/1.1 client in this process (bench/harness.py's ``Connection``), on uvloop when installed.
On a 2-core machine the client and the server share the cores: the arrival rate the client achieved
is printed beside the one asked for.

How to run
----------
    .venv/bin/python bench/overload.py [--factor 4] [--duration 30] [--calibrate 5] [--json]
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
import contextlib
import json
import shutil
import tempfile
import time
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path

from bench.harness import DECISION_BODY, HOST, Connection, Server, free_port, make_policy

ANSWERED_WITHIN_S = 1.0
RECOVERED_AT = 0.9  # a window at 90 % of the sustainable rate is full speed again
WINDOW_S = 0.5


@dataclass
class Overload:
    offered_rate: float
    achieved_rate: float
    arrivals: int
    within_1s: float
    ok_within_1s: float
    shed: float
    other: float
    unanswered: float
    ok_p50_ms: float
    ok_p99_ms: float
    dropped: float
    statuses: dict[str, int]
    read_p50_ms: float
    read_max_ms: float
    connections: int


@dataclass
class Result:
    sustainable_rate: float
    overload: Overload
    recovery_s: float | None
    windows: list[float] = field(default_factory=list)


class Pool:
    """The load's users: keep-alive connections, an idle one reused, else a new one opened, up to
    `most` at a time (like k6's constant-arrival-rate with its most VUs)."""

    def __init__(self, port: int, most: int) -> None:
        self.port, self.most = port, most
        self.idle: list[Connection] = []
        self.busy = 0
        self.opened = 0

    def take(self) -> Connection | None:
        """A connection, or None when all `most` are waiting for an answer (the arrival is dropped)."""
        if self.idle:
            self.busy += 1
            return self.idle.pop()
        if self.busy >= self.most:
            return None
        self.busy += 1
        self.opened += 1
        return Connection(HOST, self.port)

    def give(self, conn: Connection | None) -> None:
        """Back to the idle ones; None: the connection was closed (a timeout, an error)."""
        self.busy -= 1
        if conn is not None:
            self.idle.append(conn)


async def closed_loop(port: int, request: bytes, seconds: float, concurrency: int) -> float:
    """Answers per second with `concurrency` connections, each waiting for its answer."""
    answered = 0
    deadline = time.perf_counter() + seconds

    async def one() -> None:
        nonlocal answered
        conn = Connection(HOST, port)
        try:
            while time.perf_counter() < deadline:
                status, _ = await conn.send(request)
                answered += status == 201
        finally:
            await conn.close()

    start = time.perf_counter()
    await asyncio.gather(*(one() for _ in range(concurrency)))
    return answered / (time.perf_counter() - start)


@dataclass
class OpenLoop:
    answers: list[tuple[float, int]]  # (seconds from the scheduled time, status); 0: timeout or error
    dropped: int  # arrivals that found every connection waiting
    achieved_rate: float
    reads: list[float]
    connections: int
    last_arrival: float  # perf_counter time


async def open_loop(
    port: int, request: bytes, read: bytes, rate: float, seconds: float, timeout: float, most: int
) -> OpenLoop:
    """`rate` arrivals per second for `seconds`, each given up after `timeout` s (see the module)."""
    pool = Pool(port, most)
    answers: list[tuple[float, int]] = []
    reads: list[float] = []
    total = int(rate * seconds)
    start = time.perf_counter()
    end = start + seconds
    dropped = 0

    async def arrival(scheduled: float, conn: Connection) -> None:
        kept: Connection | None = conn
        try:
            status, _ = await asyncio.wait_for(conn.send(request), timeout)
        except (OSError, asyncio.IncompleteReadError, ValueError, TimeoutError):
            status, kept = 0, None  # its answer may still come: the connection is of no further use
            await conn.close()
        answers.append((time.perf_counter() - scheduled, status))
        pool.give(kept)

    async def reader() -> None:
        conn = Connection(HOST, port)
        try:
            while time.perf_counter() < end:
                t = time.perf_counter()
                await conn.send(read)
                reads.append(time.perf_counter() - t)
                await asyncio.sleep(0.1)
        finally:
            await conn.close()

    reading = asyncio.ensure_future(reader())
    tasks = []
    for i in range(total):
        scheduled = start + i / rate
        delay = scheduled - time.perf_counter()
        if delay > 0:
            await asyncio.sleep(delay)
        conn = pool.take()
        if conn is None:
            dropped += 1
        else:
            tasks.append(asyncio.ensure_future(arrival(scheduled, conn)))
    achieved = total / (time.perf_counter() - start)
    last = start + (total - 1) / rate
    await asyncio.gather(*tasks)  # each ends within `timeout`
    await reading
    for idle in pool.idle:
        await idle.close()
    return OpenLoop(answers, dropped, achieved, reads, pool.opened, last)


async def recovery(
    port: int, request: bytes, sustainable: float, concurrency: int, limit: float
) -> list[float]:
    """Closed-loop windows of WINDOW_S from now, until one reaches RECOVERED_AT of `sustainable`."""
    windows: list[float] = []
    start = time.perf_counter()
    while time.perf_counter() - start < limit:
        rate = await closed_loop(port, request, WINDOW_S, concurrency)
        windows.append(rate)
        if rate >= RECOVERED_AT * sustainable:
            break
    return windows


def percentile(values: list[float], q: float) -> float:
    if not values:
        return float("nan")
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(q * len(ordered)))]


async def measure(port: int, policy_id: str, args: argparse.Namespace) -> Result:
    request = Connection.request("POST", HOST, port, f"/v1/policies/{policy_id}/decisions", DECISION_BODY)
    read = Connection.request("GET", HOST, port, f"/v1/policies/{policy_id}", b"")
    await closed_loop(port, request, 2.0, args.concurrency)  # warm-up
    sustainable = await closed_loop(port, request, args.calibrate, args.concurrency)
    log(f"sustainable: {sustainable:,.0f} decisions/s; overload at {args.factor:g}x for {args.duration:g} s")
    offered = args.factor * sustainable
    run = await open_loop(port, request, read, offered, args.duration, args.timeout, args.max_connections)
    # The overload stopped at the last arrival; the wait for its last answers (or timeouts) counts.
    windows = await recovery(port, request, sustainable, args.concurrency, args.recovery_limit)
    since_stop = time.perf_counter() - run.last_arrival
    recovered = since_stop if windows and windows[-1] >= RECOVERED_AT * sustainable else None
    arrivals = len(run.answers) + run.dropped
    statuses = Counter(str(s) for _, s in run.answers)
    answered = [lat for lat, s in run.answers if s]
    ok = [lat for lat, s in run.answers if s == 201]
    overload = Overload(
        offered_rate=offered,
        achieved_rate=run.achieved_rate,
        arrivals=arrivals,
        within_1s=sum(lat <= ANSWERED_WITHIN_S for lat in answered) / arrivals,
        ok_within_1s=sum(lat <= ANSWERED_WITHIN_S for lat in ok) / arrivals,
        shed=statuses["503"] / arrivals,
        other=sum(n for s, n in statuses.items() if s not in ("0", "201", "503")) / arrivals,
        unanswered=statuses["0"] / arrivals,
        dropped=run.dropped / arrivals,
        ok_p50_ms=percentile(ok, 0.5) * 1e3,
        ok_p99_ms=percentile(ok, 0.99) * 1e3,
        statuses=dict(statuses),
        read_p50_ms=percentile(run.reads, 0.5) * 1e3,
        read_max_ms=max(run.reads, default=float("nan")) * 1e3,
        connections=run.connections,
    )
    return Result(sustainable_rate=sustainable, overload=overload, recovery_s=recovered, windows=windows)


def log(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def print_result(result: Result, env: dict[str, str], timeout: float) -> None:
    o = result.overload
    print(f"settings: {' '.join(f'{k}={v}' for k, v in env.items()) or 'defaults'}")
    print(f"sustainable rate       {result.sustainable_rate:,.0f} decisions/s (closed loop)")
    print(f"overload               {o.offered_rate:,.0f}/s asked, {o.achieved_rate:,.0f}/s sent, "
          f"{o.arrivals:,} arrivals, {o.connections} connections")  # fmt: skip
    print(f"answered within 1 s    {o.within_1s:.1%} (201 within 1 s: {o.ok_within_1s:.1%})")
    print(f"accepted (201)         {o.statuses.get('201', 0) / o.arrivals:.1%}")
    print(f"shed (503)             {o.shed:.1%}")
    print(f"other / timed out      {o.other:.1%} / {o.unanswered:.1%} (after {timeout:g} s)")
    print(f"dropped by the client  {o.dropped:.1%} (every connection was waiting)")
    print(f"201 latency            p50 {o.ok_p50_ms:,.0f} ms, p99 {o.ok_p99_ms:,.0f} ms (from schedule)")
    print(f"reads during overload  p50 {o.read_p50_ms:,.1f} ms, max {o.read_max_ms:,.0f} ms")
    recovered = f"{result.recovery_s:.1f} s" if result.recovery_s is not None else "not within the limit"
    print(f"back to full speed     {recovered} after the overload stopped "
          f"(windows: {', '.join(f'{w:,.0f}' for w in result.windows)} /s; target 5 s)")  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--factor", type=float, default=4.0)
    parser.add_argument("--duration", type=float, default=30.0)
    parser.add_argument("--calibrate", type=float, default=5.0)
    parser.add_argument("--concurrency", type=int, default=16)
    parser.add_argument("--max-connections", type=int, default=2000)
    parser.add_argument("--timeout", type=float, default=10.0, help="seconds a request waits for its answer")
    parser.add_argument("--recovery-limit", type=float, default=30.0)
    parser.add_argument(
        "--max-pending-writes", help="PGS_MAX_PENDING_WRITES for the service (default: its own)"
    )
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    with contextlib.suppress(ImportError):
        import uvloop

        asyncio.set_event_loop_policy(uvloop.EventLoopPolicy())
    workdir = Path(tempfile.mkdtemp(prefix="pgs-overload-"))
    extra = {"PGS_MAX_PENDING_WRITES": args.max_pending_writes} if args.max_pending_writes else {}
    env = {
        **os.environ,
        "PGS_DATABASE_URL": f"sqlite:///{workdir / 'pgs.db'}",
        "PGS_LOG_LEVEL": "warning",
        **extra,
    }
    port = free_port()
    argv_ = [sys.executable, "-m", "service.cli", "serve", "--workers", "0", "--port", str(port)]
    server = Server("service", argv_, env, port, workdir)
    try:
        server.wait_ready()
        policy_id = make_policy(server.base)
        result = asyncio.run(measure(port, policy_id, args))
    finally:
        server.stop()
        shutil.rmtree(workdir, ignore_errors=True)
    if args.json:
        print(json.dumps(asdict(result), indent=2))
    else:
        print_result(result, extra, args.timeout)
    return 0 if result.recovery_s is not None and result.recovery_s <= 5 else 1


if __name__ == "__main__":
    sys.exit(main())
