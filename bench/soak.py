"""Soak benchmark: mixed traffic for 10 minutes, and the API process's memory every 30 s.

What it measures
----------------
The resident memory (``VmRSS`` of ``/proc/PID/status``, with its ``RssAnon`` part: the heap, as
opposed to mapped files) of the API process of a ``pgs serve`` under steady mixed traffic, sampled
every ``--sample`` (30) seconds for ``--minutes`` (10) minutes. The figure is the growth after
the warm-up: ``(last sample - sample at the end of the warm-up) / sample at the end of the
warm-up``, with the warm-up the first ``--warmup`` (2) minutes, in which the caches, the
allocator's arenas and SQLite's page cache fill. Target: under 5 % (a flat line). The largest
sample after the warm-up is printed too, so that a peak in the middle is not hidden.

The traffic, all at once from this process (an asyncio client; bench/harness.py's ``Connection``
for the hot paths, httpx for the rest):

* ``--concurrency`` (4) loops of decisions, spread over two Hello World policies and one Puck
  World policy; each decision is then rewarded alone (half of them), in a batch of 16 by
  ``POST /v1/policies/{id}/rewards`` (three in eight), or left unrewarded (one in eight);
* one loop of training jobs: create one (Hello World, 200 epochs, or Puck World, 20 epochs, in
  turn), poll it every 0.25 s until it ends, read its history (per epoch and per 10 epochs), its
  event stream (which ends at once: the job has ended), and one decision of the trained policy;
  every job makes a policy, so the number of policies grows through the run, as in production;
* one loop of reads, one every 0.2 s in turn: a policy, the reward history (``window=1000``), the
  list of jobs, the list of policies.

Every answer's status is counted by kind; any answer outside 2xx is reported, and the exit status
is 1 if there was one or if the growth reached the target.

Which process is the API
------------------------
``pgs serve`` runs uvicorn in its own process (``--api-processes 1``) and spawns the job worker
as a child. The API process is the one holding the listening socket: the script reads the
socket's inode from ``/proc/net/tcp`` (the LISTEN entry of the port) and looks for
``socket:[inode]`` among the file descriptors of the server's process and its children; it
checks that exactly one holds it. The worker's memory is printed beside it, for contrast.

Where the memory goes (``--tracemalloc``)
-----------------------------------------
With ``--tracemalloc``, the server (``serve_traced``) counts its live objects by type at the
warm-up's end and starts ``tracemalloc`` there (8 frames; tracing from the start would slow the
start-up by minutes); at the run's end it counts them again and takes a snapshot, which holds
exactly the Python memory allocated after the warm-up and still alive (both on SIGUSR1, sent by
this script). The script prints that memory by allocation site, and the types whose live objects
grew. Some of it is steady state (the requests in flight, caches that replace their entries); a
leak is a site that keeps growing with the traffic. Memory that RSS shows and tracemalloc does not
is outside Python's objects: the C heap (SQLite's page cache, the drivers' buffers, numpy's
arrays), which glibc's ``mallinfo2`` counts at both points (in use, and freed but kept), and
SQLite's part of it (``sqlite3_memory_used``).

The service runs on a fresh SQLite file in a temporary directory (or ``--database-url``, e.g. a
PostgreSQL URL: the database must exist and is migrated), on a free port of 127.0.0.1, with
``PGS_LOG_LEVEL=warning``; it is stopped by its PID at the end.

How to run
----------
    .venv/bin/python bench/soak.py [--minutes 10] [--sample 30] [--warmup 2] [--concurrency 4]
                                   [--database-url postgresql+psycopg://...] [--json]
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
import gc
import itertools
import json
import shutil
import signal
import tempfile
import time
import tracemalloc
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path

import httpx

from bench.harness import HOST, Connection, Server, free_port

TARGET_GROWTH = 0.05
BATCH_SIZE = 16
JOB_POLL_S = 0.25
READ_EVERY_S = 0.2
ENDED = ("succeeded", "failed", "cancelled")
TEMPLATES = ("hello_world", "hello_world", "puck_world")  # the policies decisions are spread over
STATES = (b"[1.0]", b"[1.0]", b"[10, 20, 250, 250]")  # a state of each


# --------------------------------------------------------------------------------------------------
# Processes and their memory


def children(pid: int) -> list[int]:
    """The processes whose parent is `pid` (from /proc/*/stat)."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        if int(stat.rpartition(")")[2].split()[1]) == pid:
            found.append(int(entry.name))
    return found


def listening_inode(port: int) -> str:
    """The inode of the socket listening on 127.0.0.1:`port`, from /proc/net/tcp."""
    local = f"0100007F:{port:04X}"
    for line in Path("/proc/net/tcp").read_text().splitlines()[1:]:
        fields = line.split()
        if fields[1] == local and fields[3] == "0A":  # 0A: TCP_LISTEN
            return fields[9]
    raise RuntimeError(f"no socket listens on 127.0.0.1:{port}")


def holds_socket(pid: int, inode: str) -> bool:
    wanted = f"socket:[{inode}]"
    with contextlib.suppress(OSError):
        for fd in Path(f"/proc/{pid}/fd").iterdir():
            with contextlib.suppress(OSError):
                if os.readlink(fd) == wanted:
                    return True
    return False


def api_process(server_pid: int, port: int) -> tuple[int, list[int]]:
    """The API process (the one holding the listening socket) and the server's other processes."""
    inode = listening_inode(port)
    tree = [server_pid, *children(server_pid)]
    holders = [pid for pid in tree if holds_socket(pid, inode)]
    if len(holders) != 1:
        raise RuntimeError(f"expected one process holding the listening socket, found {holders} in {tree}")
    return holders[0], [pid for pid in tree if pid != holders[0]]


def memory_kib(pid: int) -> dict[str, int]:
    """VmRSS, RssAnon, RssFile and VmHWM of a process, in KiB."""
    values = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        name, _, rest = line.partition(":")
        if name in ("VmRSS", "RssAnon", "RssFile", "VmHWM"):
            values[name] = int(rest.split()[0])
    return values


def command_line(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode().strip()
    except OSError:
        return "?"


# --------------------------------------------------------------------------------------------------
# The traced server (--tracemalloc)

TRACE_FRAMES = 8
MALLINFO_FIELDS: tuple[str, ...] = (
    *("arena", "ordblks", "smblks", "hblks", "hblkhd"),
    *("usmblks", "fsmblks", "uordblks", "fordblks", "keepcost"),
)


def c_heap() -> dict[str, int] | None:
    """glibc's malloc statistics over all its arenas (mallinfo2, glibc 2.33+), or None elsewhere:
    `uordblks` bytes in use, `fordblks` free bytes kept, `hblkhd` bytes in mmap'ed blocks."""
    import ctypes

    class MallInfo2(ctypes.Structure):
        _fields_ = [(name, ctypes.c_size_t) for name in MALLINFO_FIELDS]

    try:
        mallinfo2 = ctypes.CDLL("libc.so.6").mallinfo2
    except (OSError, AttributeError):
        return None
    mallinfo2.restype = MallInfo2
    info = mallinfo2()
    return {name: int(getattr(info, name)) for name in MALLINFO_FIELDS}


def sqlite_memory() -> int | None:
    """Bytes SQLite holds in this process (page caches, statements), by `sqlite3_memory_used`
    of the shared library the sqlite3 module is linked to; None where it cannot be loaded."""
    import ctypes

    try:
        used = ctypes.CDLL("libsqlite3.so.0").sqlite3_memory_used
    except (OSError, AttributeError):
        return None
    used.restype = ctypes.c_int64
    return int(used())


def serve_traced(snapshots: Path, serve_argv: list[str]) -> None:
    """Run `pgs serve` in this process. At each SIGUSR1, count the live objects by type
    (`N.types.json` in `snapshots`); at the first, start tracemalloc; at the second, dump what it
    traced (`1.snapshot`)."""
    from service.cli import main as pgs

    dumped = itertools.count()

    def dump(_signum: int, _frame: object) -> None:
        n = next(dumped)
        gc.collect()
        types = Counter(type(o).__qualname__ for o in gc.get_objects())
        (snapshots / f"{n}.types.json").write_text(json.dumps(types))
        (snapshots / f"{n}.malloc.json").write_text(
            json.dumps({**(c_heap() or {}), "sqlite": sqlite_memory()})
        )
        if n == 0:
            tracemalloc.start(TRACE_FRAMES)
        else:
            snapshot = tracemalloc.take_snapshot()
            ours = tracemalloc.Filter(False, tracemalloc.__file__)
            snapshot.filter_traces([ours]).dump(str(snapshots / f"{n}.snapshot"))
        (snapshots / f"{n}.done").touch()

    signal.signal(signal.SIGUSR1, dump)
    pgs(serve_argv)


def request_dump(pid: int, snapshots: Path, n: int, timeout: float = 120.0) -> None:
    """Ask the traced server for dump number `n` and wait until it is written."""
    os.kill(pid, signal.SIGUSR1)
    deadline = time.monotonic() + timeout
    while not (snapshots / f"{n}.done").exists():
        if time.monotonic() > deadline:
            raise RuntimeError(f"the traced server wrote no dump {n} within {timeout:.0f} s")
        time.sleep(0.2)


def heap_report(snapshots: Path, top: int = 12) -> list[str]:
    """The Python memory allocated after the warm-up and still alive at the end, by allocation
    site, and the types whose live objects grew between the two dumps."""
    stats = tracemalloc.Snapshot.load(str(snapshots / "1.snapshot")).statistics("traceback")
    total = sum(stat.size for stat in stats) / 2**20
    lines = [f"Python memory allocated after the warm-up and alive at the end (tracemalloc): {total:.2f} MiB"]
    lines.append("by allocation site (size, blocks; the service's frames, else the libraries'):")
    for stat in stats[:top]:
        recent_first = list(reversed(stat.traceback))  # a Traceback lists the oldest frame first
        frames = [f for f in recent_first if "site-packages" not in f.filename] or recent_first
        where = " <- ".join(f"{Path(f.filename).name}:{f.lineno}" for f in frames[:3])
        lines.append(f"  {stat.size / 1024:9.1f} KiB {stat.count:8,}  {where}")
    heaps = [json.loads((snapshots / f"{n}.malloc.json").read_text()) for n in (0, 1)]
    if all("uordblks" in h for h in heaps):
        mib = [{k: (v or 0) / 2**20 for k, v in h.items()} for h in heaps]
        span = {
            key: f"{mib[0][key]:.1f} -> {mib[1][key]:.1f} MiB" for key in ("uordblks", "fordblks", "hblkhd")
        }
        lines.append(
            f"C heap (glibc malloc, all arenas): in use {span['uordblks']}, "
            f"free but kept {span['fordblks']}, mmap'ed blocks {span['hblkhd']}"
        )
    if all(h.get("sqlite") is not None for h in heaps):
        sqlite = [h["sqlite"] / 2**20 for h in heaps]
        lines.append(f"of which SQLite's (sqlite3_memory_used): {sqlite[0]:.1f} -> {sqlite[1]:.1f} MiB")
    types = [json.loads((snapshots / f"{n}.types.json").read_text()) for n in (0, 1)]
    grown = sorted(((n - types[0].get(t, 0), t) for t, n in types[1].items()), reverse=True)[:top]
    lines.append("live objects by type that grew most:")
    lines += [f"  {diff:+9,}  {name}" for diff, name in grown if diff > 0]
    return lines


# --------------------------------------------------------------------------------------------------
# Traffic


@dataclass
class Sample:
    seconds: float
    rss_mib: float
    anon_mib: float
    file_mib: float
    worker_rss_mib: float | None
    requests: int
    policies: int


@dataclass
class Traffic:
    statuses: Counter[str] = field(default_factory=Counter)  # "kind status" -> count
    unexpected: list[str] = field(default_factory=list)  # the first few answers outside 2xx
    policies: int = 0
    jobs: int = 0

    def count(self, kind: str, status: int, body: bytes | str = b"") -> None:
        self.statuses[f"{kind} {status}"] += 1
        if not 200 <= status < 300 and len(self.unexpected) < 20:
            text = body.decode(errors="replace") if isinstance(body, bytes) else body
            self.unexpected.append(f"{kind} {status}: {text[:300]}")

    def total(self) -> int:
        return sum(self.statuses.values())


class Load:
    def __init__(self, port: int, policy_ids: list[str], deadline: float, traffic: Traffic) -> None:
        self.port = port
        self.base = f"http://{HOST}:{port}"
        self.policy_ids = policy_ids
        self.states = {pid: state for pid, state in zip(policy_ids, STATES, strict=True)}
        self.deadline = deadline
        self.traffic = traffic
        self.pending: dict[str, list[str]] = {pid: [] for pid in policy_ids}  # decisions for a batch

    def running(self) -> bool:
        return time.monotonic() < self.deadline

    def post(self, path: str, body: bytes) -> bytes:
        return Connection.request("POST", HOST, self.port, path, body)

    async def decisions(self, number: int) -> None:
        """Decide, then reward alone (4/8), in a batch (3/8) or not at all (1/8)."""
        conn = Connection(HOST, self.port)
        choice = itertools.cycle("aabacaba")  # a: alone, b: batch, c: never rewarded
        try:
            for i in itertools.count(number):
                if not self.running():
                    return
                policy_id = self.policy_ids[i % len(self.policy_ids)]
                state = self.states[policy_id]
                path = f"/v1/policies/{policy_id}/decisions"
                status, body = await conn.send(self.post(path, b'{"state": ' + state + b"}"))
                self.traffic.count("decision", status, body)
                if status != 201:
                    continue
                decision_id = json.loads(body)["id"]
                how = next(choice)
                if how == "a":
                    reward = f'{{"reward": {(i % 3) - 1}}}'.encode()
                    status, body = await conn.send(self.post(f"/v1/decisions/{decision_id}/reward", reward))
                    self.traffic.count("reward", status, body)
                elif how == "b":
                    batch = self.pending[policy_id]
                    batch.append(decision_id)
                    if len(batch) >= BATCH_SIZE:
                        self.pending[policy_id] = []
                        items = [{"decision_id": d, "reward": (k % 3) - 1.0} for k, d in enumerate(batch)]
                        payload = json.dumps({"rewards": items}).encode()
                        status, body = await conn.send(
                            self.post(f"/v1/policies/{policy_id}/rewards", payload)
                        )
                        self.traffic.count("batch reward", status, body)
        finally:
            await conn.close()

    async def jobs(self, client: httpx.AsyncClient) -> None:
        for i in itertools.count():
            if not self.running():
                return
            spec = (
                {"environment": "hello_world", "epochs": 200, "seed": i}
                if i % 2 == 0
                else {"environment": "puck_world", "epochs": 20, "seed": i}
            )
            created = await client.post("/v1/jobs", json=spec)
            self.traffic.count("job create", created.status_code, created.text)
            if created.status_code != 202:
                await asyncio.sleep(1)
                continue
            self.traffic.jobs += 1
            self.traffic.policies += 1
            job = created.json()
            while job["status"] not in ENDED and self.running():
                await asyncio.sleep(JOB_POLL_S)
                read = await client.get(f"/v1/jobs/{job['id']}")
                self.traffic.count("job read", read.status_code, read.text)
                job = read.json() if read.status_code == 200 else job
            if job["status"] not in ENDED:
                return  # the run's end came first
            for params in ({}, {"window": 10}):
                history = await client.get(f"/v1/jobs/{job['id']}/history", params=params)
                self.traffic.count("job history", history.status_code, history.text)
            events = await client.get(f"/v1/jobs/{job['id']}/events")
            self.traffic.count("job events", events.status_code, events.text)
            state = [1.0] if spec["environment"] == "hello_world" else [10, 20, 250, 250]
            decided = await client.post(f"/v1/policies/{job['policy_id']}/decisions", json={"state": state})
            self.traffic.count("decision", decided.status_code, decided.text)

    async def reads(self, client: httpx.AsyncClient) -> None:
        policy_id = self.policy_ids[0]
        paths = itertools.cycle(
            [
                ("read policy", f"/v1/policies/{policy_id}"),
                ("read reward history", f"/v1/policies/{policy_id}/rewards?window=1000"),
                ("read jobs", "/v1/jobs?limit=20"),
                ("read policies", "/v1/policies?limit=20"),
            ]
        )
        while self.running():
            kind, path = next(paths)
            read = await client.get(path)
            self.traffic.count(kind, read.status_code, read.text)
            await asyncio.sleep(READ_EVERY_S)


async def sample_memory(
    api_pid: int, worker_pid: int | None, load: Load, every: float, start: float, args: argparse.Namespace
) -> list[Sample]:
    samples: list[Sample] = []
    dumped = 0
    while True:
        if args.tracemalloc is not None and dumped == 0 and time.monotonic() - start >= args.warmup * 60 - 1:
            await asyncio.to_thread(request_dump, api_pid, args.tracemalloc, 0)
            dumped = 1
        mem = memory_kib(api_pid)
        worker = memory_kib(worker_pid)["VmRSS"] / 1024 if worker_pid is not None else None
        sample = Sample(
            seconds=time.monotonic() - start,
            rss_mib=mem["VmRSS"] / 1024,
            anon_mib=mem["RssAnon"] / 1024,
            file_mib=mem["RssFile"] / 1024,
            worker_rss_mib=worker,
            requests=load.traffic.total(),
            policies=load.traffic.policies,
        )
        samples.append(sample)
        log(
            f"{sample.seconds:6.0f} s  RSS {sample.rss_mib:7.1f} MiB (anon {sample.anon_mib:7.1f})  "
            f"{sample.requests:,} requests"
        )
        if not load.running():
            if args.tracemalloc is not None and dumped == 1:
                await asyncio.to_thread(request_dump, api_pid, args.tracemalloc, 1)
            return samples
        await asyncio.sleep(min(every, max(0.0, load.deadline - time.monotonic())))


async def soak(port: int, api_pid: int, worker_pid: int | None, args: argparse.Namespace) -> Result:
    traffic = Traffic()
    async with httpx.AsyncClient(base_url=f"http://{HOST}:{port}", timeout=60.0) as client:
        policy_ids = []
        for template in TEMPLATES:
            made = await client.post("/v1/policies", json={"template": template})
            if made.status_code != 201:
                raise RuntimeError(f"POST /v1/policies: {made.status_code} {made.text}")
            policy_ids.append(made.json()["id"])
        traffic.policies = len(policy_ids)
        start = time.monotonic()
        load = Load(port, policy_ids, start + args.minutes * 60, traffic)
        sampler = asyncio.ensure_future(sample_memory(api_pid, worker_pid, load, args.sample, start, args))
        await asyncio.gather(
            *(load.decisions(n) for n in range(args.concurrency)), load.jobs(client), load.reads(client)
        )
        samples = await sampler
    return summarize(samples, traffic, args)


# --------------------------------------------------------------------------------------------------
# Results


@dataclass
class Result:
    samples: list[Sample]
    warmup_s: float
    at_warmup_mib: float
    last_mib: float
    max_after_warmup_mib: float
    growth: float
    growth_anon: float
    statuses: dict[str, int]
    unexpected: list[str]
    jobs: int
    policies: int
    requests_per_s: float


def summarize(samples: list[Sample], traffic: Traffic, args: argparse.Namespace) -> Result:
    warmup_s = args.warmup * 60
    # The first sample at or after the warm-up's end (the last one if the run was shorter).
    base = next((s for s in samples if s.seconds >= warmup_s - 1), samples[-1])
    after = [s for s in samples if s.seconds >= base.seconds]
    last = samples[-1]
    return Result(
        samples=samples,
        warmup_s=base.seconds,
        at_warmup_mib=base.rss_mib,
        last_mib=last.rss_mib,
        max_after_warmup_mib=max(s.rss_mib for s in after),
        growth=(last.rss_mib - base.rss_mib) / base.rss_mib,
        growth_anon=(last.anon_mib - base.anon_mib) / base.anon_mib,
        statuses=dict(sorted(traffic.statuses.items())),
        unexpected=traffic.unexpected,
        jobs=traffic.jobs,
        policies=traffic.policies,
        requests_per_s=traffic.total() / max(last.seconds, 1e-9),
    )


def print_result(result: Result, database: str) -> None:
    print(f"database: {database}")
    print(
        f"{'time':>7} {'API RSS':>9} {'anon':>8} {'file':>7} {'worker':>8} {'requests':>10} {'policies':>9}"
    )
    for s in result.samples:
        worker = f"{s.worker_rss_mib:8.1f}" if s.worker_rss_mib is not None else f"{'-':>8}"
        print(
            f"{s.seconds:6.0f}s {s.rss_mib:9.1f} {s.anon_mib:8.1f} {s.file_mib:7.1f} {worker} "
            f"{s.requests:>10,} {s.policies:>9,}"
        )
    print("(MiB; API RSS = VmRSS of the API process, anon = RssAnon, file = RssFile; worker = its VmRSS)")
    print(f"requests               {result.samples[-1].requests:,} ({result.requests_per_s:,.0f}/s), "
          f"{result.jobs} jobs")  # fmt: skip
    for kind, n in result.statuses.items():
        print(f"  {kind:<28} {n:>10,}")
    verdict = "met" if result.growth < TARGET_GROWTH else "NOT met"
    print(
        f"growth after warm-up   {result.growth:+.1%} of RSS (anon {result.growth_anon:+.1%}): "
        f"{result.at_warmup_mib:.1f} MiB at {result.warmup_s:.0f} s -> {result.last_mib:.1f} MiB at the end, "
        f"largest after warm-up {result.max_after_warmup_mib:.1f} MiB; "
        f"target < {TARGET_GROWTH:.0%}: {verdict}"
    )
    if result.unexpected:
        print("answers outside 2xx (first ones):")
        for line in result.unexpected:
            print(f"  {line}")


def log(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--minutes", type=float, default=10.0)
    parser.add_argument("--sample", type=float, default=30.0, help="seconds between memory samples")
    parser.add_argument("--warmup", type=float, default=2.0, help="minutes before the baseline sample")
    parser.add_argument("--concurrency", type=int, default=4, help="loops of decisions and rewards")
    parser.add_argument("--database-url", help="default: a fresh SQLite file in a temporary directory")
    parser.add_argument("--tracemalloc", action="store_true", help="trace the server's Python heap (slower)")
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--serve-traced", type=Path, help=argparse.SUPPRESS)  # the traced server itself
    args, rest = parser.parse_known_args(argv)
    if args.serve_traced is not None:
        serve_traced(args.serve_traced, rest)
        return 0
    if rest:
        parser.error(f"unrecognized arguments: {' '.join(rest)}")
    with contextlib.suppress(ImportError):
        import uvloop

        asyncio.set_event_loop_policy(uvloop.EventLoopPolicy())
    workdir = Path(tempfile.mkdtemp(prefix="pgs-soak-"))
    database = args.database_url or f"sqlite:///{workdir / 'pgs.db'}"
    env = {**os.environ, "PGS_DATABASE_URL": database, "PGS_LOG_LEVEL": "warning"}
    port = free_port()
    serve = ["serve", "--workers", "1", "--port", str(port)]
    argv_ = [sys.executable, "-m", "service.cli", *serve]
    if args.tracemalloc:
        args.tracemalloc = workdir / "heap"
        args.tracemalloc.mkdir()
        argv_ = [
            sys.executable,
            str(Path(__file__).resolve()),
            "--serve-traced",
            str(args.tracemalloc),
            *serve,
        ]
    else:
        args.tracemalloc = None
    server = Server("service", argv_, env, port, workdir)
    try:
        server.wait_ready()
        api_pid, others = api_process(server.pid, port)
        # The job worker is a multiprocessing "spawn" child (the other one, if any, is its resource tracker).
        workers = [pid for pid in others if "spawn_main" in command_line(pid)]
        log(f"API process {api_pid} (holds the listening socket); others: "
            f"{ {pid: command_line(pid)[-60:] for pid in others} }")  # fmt: skip
        result = asyncio.run(soak(port, api_pid, workers[0] if workers else None, args))
        heap = heap_report(args.tracemalloc) if args.tracemalloc is not None else []
    finally:
        server.stop()
        shutil.rmtree(workdir, ignore_errors=True)
    if args.json:
        print(json.dumps(asdict(result), indent=2))
    else:
        print_result(result, "sqlite (temporary file)" if args.database_url is None else "--database-url")
        print("\n".join(heap))
    return 0 if result.growth < TARGET_GROWTH and not result.unexpected else 1


if __name__ == "__main__":
    sys.exit(main())
