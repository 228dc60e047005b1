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
the bare app as this file run with ``--serve-bare``. They are stopped by PID at the end, also on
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

How to run
----------
    .venv/bin/python bench/http.py [--rounds 3] [--duration 10] [--concurrency 16] [--json]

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
# the standard library's `http` package (which httpx, uvicorn and starlette import). Drop it first.
if sys.path and os.path.realpath(sys.path[0] or os.curdir) == os.path.dirname(os.path.realpath(__file__)):
    sys.path.pop(0)

import argparse
import asyncio
import contextlib
import json
import math
import resource
import shutil
import signal
import socket
import statistics
import subprocess
import tempfile
import time
import uuid
from collections import Counter
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from types import FrameType
from typing import Any

from pydantic import BaseModel

REPO = Path(__file__).resolve().parent.parent
HOST = "127.0.0.1"
DECISION_BODY = b'{"state": [1.0]}'
REWARD_BODY = b'{"reward": 1.0}'
JSON_HEADERS = {"content-type": "application/json"}
TARGETS = {"decisions": 0.95, "rewards": 0.80}
BATCH_TARGET = (256, 50_000)  # decisions/s at this batch size
UVICORN_SETTINGS: dict[str, Any] = {"log_level": "warning", "workers": 1, "timeout_graceful_shutdown": 10}
"""The settings `pgs serve` passes to uvicorn.run (PGS_LOG_LEVEL=warning), used for the bare app too."""


# --------------------------------------------------------------------------------------------------
# The bare endpoint


class EchoIn(BaseModel):
    state: list[float]


class EchoHead(BaseModel):
    name: str
    index: int
    label: str
    probabilities: list[float]


class EchoOut(BaseModel):
    """Shaped like the service's DecisionOut."""

    id: str | None
    policy_id: str
    policy_version: int
    recorded: bool
    heads: list[EchoHead]
    probability: float


def serve_bare(port: int) -> None:
    """Run the bare app (in the subprocess started with --serve-bare)."""
    import uvicorn
    from fastapi import FastAPI

    app = FastAPI(docs_url=None, redoc_url=None)
    policy_id = str(uuid.uuid4())

    @app.get("/healthz")
    async def healthz() -> dict[str, str]:
        return {"status": "ok"}

    @app.post("/echo", status_code=201, response_model=EchoOut)
    async def echo(body: EchoIn) -> EchoOut:
        probs = [0.3, 0.4, 0.3]
        return EchoOut(
            id=str(uuid.uuid4()),
            policy_id=policy_id,
            policy_version=len(body.state),
            recorded=True,
            probability=probs[1],
            heads=[EchoHead(name="action", index=1, label="middle", probabilities=probs)],
        )

    uvicorn.run(app, host=HOST, port=port, **UVICORN_SETTINGS)


# --------------------------------------------------------------------------------------------------
# Servers


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind((HOST, 0))
        port: int = sock.getsockname()[1]
        return port


def cpu_seconds(pid: int) -> float | None:
    """User + system CPU time of a process (all its threads), from /proc; None where there is none."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = stat.rpartition(")")[2].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


class Server:
    """A server subprocess, stopped by its PID."""

    def __init__(self, name: str, argv: list[str], env: dict[str, str], port: int, logdir: Path) -> None:
        self.name = name
        self.port = port
        self.base = f"http://{HOST}:{port}"
        self.log_path = logdir / f"{name}.log"
        self._log = self.log_path.open("wb")
        self.proc = subprocess.Popen(
            argv,
            cwd=REPO,
            env=env,
            stdin=subprocess.DEVNULL,
            stdout=self._log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )  # no stray Ctrl-C
        self.pid = self.proc.pid

    def wait_ready(self, path: str = "/healthz", timeout: float = 120.0) -> None:
        import httpx

        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                code = self.proc.returncode
                raise RuntimeError(f"{self.name} server exited with {code}:\n{self.log_tail()}")
            try:
                if httpx.get(self.base + path, timeout=2.0).status_code == 200:
                    return
            except httpx.HTTPError:
                pass
            time.sleep(0.2)
        raise RuntimeError(f"{self.name} server not ready after {timeout:.0f} s:\n{self.log_tail()}")

    def log_tail(self, lines: int = 30) -> str:
        self._log.flush()
        text = self.log_path.read_text(errors="replace").splitlines()
        return "\n".join(text[-lines:])

    def stop(self) -> None:
        if self.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                # uvicorn's graceful shutdown (SIGTERM: SIGINT may be ignored in a background job)
                os.kill(self.pid, signal.SIGTERM)
            try:
                self.proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(self.pid, signal.SIGKILL)
                self.proc.wait()
        self._log.close()


# --------------------------------------------------------------------------------------------------
# Load generators


@dataclass
class Target:
    """What a phase sends: one static path, or one reward path per id of a pool."""

    base: str
    path: str
    body: bytes
    pool: list[str] | None = None
    next_index: int = 0  # the first unused id of the pool

    def reward_path(self, decision_id: str) -> str:
        return f"/v1/decisions/{decision_id}/reward"


@dataclass
class Raw:
    requests: int
    seconds: float
    p50_ms: float
    p99_ms: float
    mean_ms: float
    max_ms: float
    statuses: dict[str, int]
    transport_errors: int
    client_cpu_s: float
    pool_exhausted: bool = False


@dataclass
class Phase:
    name: str
    client: str
    requests: int
    seconds: float
    rps: float
    p50_ms: float
    p99_ms: float
    mean_ms: float
    max_ms: float
    statuses: dict[str, int]
    non_2xx: int
    transport_errors: int
    client_cpu_pct: float
    client_cores: int
    server_cpu_pct: float | None
    pool_exhausted: bool
    profile: str | None = None
    notes: list[str] = field(default_factory=list)
    decisions_per_request: int = 1


WRK_LUA = r"""
-- Written by bench/http.py. Counts every status, reports JSON on one line prefixed WRK_RESULT.
wrk.method = "POST"
wrk.body = __BODY__
wrk.headers["Content-Type"] = "application/json"

local threads = {}
local nthreads = 0
function setup(thread)
  thread:set("tid", nthreads)
  nthreads = nthreads + 1
  table.insert(threads, thread)
end

codes = {}
taken = 0
exhausted = false
local ids = nil
local pos = 1

function init(args)
  if args[1] == nil then return end
  -- a pool of decision ids: this thread takes every nthreads-th one from `start` on
  local path, step, start = args[1], tonumber(args[2]), tonumber(args[3])
  ids = {}
  local i = 0
  for line in io.lines(path) do
    if i >= start and (i - start) % step == tid then ids[#ids + 1] = line end
    i = i + 1
  end
  request = function()
    if pos > #ids then
      -- out of ids: stop; the request still asked for is a GET, answered 405 and not counted
      exhausted = true
      wrk.thread:stop()
      return wrk.format("GET", "/v1/decisions/pool-exhausted/reward", {}, "")
    end
    local id = ids[pos]
    pos = pos + 1
    taken = taken + 1
    return wrk.format(nil, "/v1/decisions/" .. id .. "/reward")
  end
end

extra = 0
function response(status, headers, body)
  if exhausted and status == 405 then
    extra = extra + 1
  else
    codes[status] = (codes[status] or 0) + 1
  end
end

function done(summary, latency, requests)
  local all, most, empty, skipped = {}, 0, 0, 0
  for _, t in ipairs(threads) do
    for k, v in pairs(t:get("codes") or {}) do all[k] = (all[k] or 0) + v end
    local n = t:get("taken") or 0
    if n > most then most = n end
    if t:get("exhausted") then empty = empty + 1 end
    skipped = skipped + (t:get("extra") or 0)
  end
  local parts = {}
  for k, v in pairs(all) do parts[#parts + 1] = string.format('"%d": %.0f', k, v) end
  local e = summary.errors
  io.write(string.format(
    'WRK_RESULT {"requests": %.0f, "duration_us": %.0f, "p50_us": %.0f, "p99_us": %.0f, "mean_us": %.1f, '
    .. '"max_us": %.0f, "connect": %.0f, "read": %.0f, "write": %.0f, "timeout": %.0f, "codes": {%s}, '
    .. '"most_taken": %.0f, "exhausted_threads": %.0f}\n',
    summary.requests - skipped, summary.duration, latency:percentile(50), latency:percentile(99),
    latency.mean, latency.max, e.connect, e.read, e.write, e.timeout, table.concat(parts, ", "), most, empty))
end
"""


class WrkLoad:
    name = "wrk"

    def __init__(self, wrk: str, concurrency: int, threads: int, workdir: Path) -> None:
        self.wrk = wrk
        self.concurrency = concurrency
        self.threads = max(1, min(threads, concurrency))
        self.workdir = workdir
        self._scripts: dict[bytes, Path] = {}
        self._pools: dict[int, Path] = {}

    def cores(self) -> int:
        return self.threads

    def _script(self, body: bytes) -> Path:
        if body not in self._scripts:
            path = self.workdir / f"wrk-{len(self._scripts)}.lua"
            path.write_text(WRK_LUA.replace("__BODY__", json.dumps(body.decode())))
            self._scripts[body] = path
        return self._scripts[body]

    def _pool_file(self, pool: list[str]) -> Path:
        if id(pool) not in self._pools:
            path = self.workdir / f"pool-{len(self._pools)}.txt"
            path.write_text("\n".join(pool) + "\n")
            self._pools[id(pool)] = path
        return self._pools[id(pool)]

    def run(self, target: Target, seconds: float) -> Raw:
        argv = [
            self.wrk,
            "-t",
            str(self.threads),
            "-c",
            str(self.concurrency),
            "-d",
            f"{max(1, round(seconds))}s",
            "--timeout",
            "30s",
            "-s",
            str(self._script(target.body)),
            target.base + target.path,
        ]
        if target.pool is not None:
            argv += ["--", str(self._pool_file(target.pool)), str(self.threads), str(target.next_index)]
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        done = subprocess.run(argv, capture_output=True, text=True, check=False)
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        line = next((x for x in done.stdout.splitlines() if x.startswith("WRK_RESULT ")), None)
        if done.returncode != 0 or line is None:
            raise RuntimeError(f"wrk failed ({done.returncode}):\n{done.stdout}\n{done.stderr}")
        out = json.loads(line.removeprefix("WRK_RESULT "))
        if target.pool is not None:
            target.next_index += self.threads * int(out["most_taken"]) + self.threads
        statuses = {str(k): int(v) for k, v in out["codes"].items()}
        return Raw(
            requests=int(out["requests"]),
            seconds=out["duration_us"] / 1e6,
            p50_ms=out["p50_us"] / 1e3,
            p99_ms=out["p99_us"] / 1e3,
            mean_ms=out["mean_us"] / 1e3,
            max_ms=out["max_us"] / 1e3,
            statuses=statuses,
            transport_errors=int(out["connect"] + out["read"] + out["write"] + out["timeout"]),
            client_cpu_s=(after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime),
            pool_exhausted=bool(out["exhausted_threads"]),
        )


class Connection:
    """One keep-alive HTTP/1.1 connection on asyncio streams: a minimal client, several times cheaper
    per request than httpx, so that a Python client saturates later (it still does, before wrk)."""

    def __init__(self, host: str, port: int) -> None:
        self.host, self.port = host, port
        self._reader: asyncio.StreamReader | None = None
        self._writer: asyncio.StreamWriter | None = None

    @staticmethod
    def request(method: str, host: str, port: int, path: str, body: bytes) -> bytes:
        head = (
            f"{method} {path} HTTP/1.1\r\nHost: {host}:{port}\r\nContent-Type: application/json\r\n"
            f"Content-Length: {len(body)}\r\n\r\n"
        )
        return head.encode() + body

    async def send(self, request: bytes) -> tuple[int, bytes]:
        """Status and body of the response to `request`; OSError/IncompleteReadError on failure."""
        if self._writer is None:
            self._reader, self._writer = await asyncio.open_connection(self.host, self.port)
        assert self._reader is not None
        self._writer.write(request)
        head = await self._reader.readuntil(b"\r\n\r\n")
        status = int(head[9:12])
        lower = head.lower()
        at = lower.find(b"\r\ncontent-length:")
        if at < 0:
            raise OSError("response without Content-Length")
        length = int(lower[at + 17 : lower.index(b"\r\n", at + 2)])
        body = await self._reader.readexactly(length)
        if b"\r\nconnection: close" in lower:
            await self.close()
        return status, body

    async def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            with contextlib.suppress(OSError):
                await self._writer.wait_closed()
        self._reader = self._writer = None


def _host_port(base: str) -> tuple[str, int]:
    host, _, port = base.removeprefix("http://").partition(":")
    return host, int(port)


class PythonLoad:
    """`concurrency` asyncio tasks in this process, each on its own keep-alive connection."""

    name = "python-asyncio"

    def __init__(self, concurrency: int) -> None:
        self.concurrency = concurrency

    def cores(self) -> int:
        return 1

    def run(self, target: Target, seconds: float) -> Raw:
        return asyncio.run(self._run(target, seconds))

    async def _run(self, target: Target, seconds: float) -> Raw:
        host, port = _host_port(target.base)
        static = Connection.request("POST", host, port, target.path, target.body)
        latencies: list[float] = []
        statuses: Counter[str] = Counter()
        errors = 0
        exhausted = False

        def next_request() -> bytes | None:
            if target.pool is None:
                return static
            if target.next_index >= len(target.pool):
                return None
            target.next_index += 1
            path = target.reward_path(target.pool[target.next_index - 1])
            return Connection.request("POST", host, port, path, target.body)

        deadline = 0.0

        async def worker() -> None:
            nonlocal errors, exhausted
            conn = Connection(host, port)
            try:
                while time.perf_counter() < deadline:
                    request = next_request()
                    if request is None:
                        exhausted = True
                        return
                    start = time.perf_counter()
                    try:
                        status, _ = await conn.send(request)
                    except (OSError, asyncio.IncompleteReadError, ValueError):
                        errors += 1
                        await conn.close()
                        continue
                    latencies.append(time.perf_counter() - start)
                    statuses[str(status)] += 1
            finally:
                await conn.close()

        cpu0, t0 = time.process_time(), time.perf_counter()
        deadline = t0 + seconds
        await asyncio.gather(*(worker() for _ in range(self.concurrency)))
        elapsed, cpu = time.perf_counter() - t0, time.process_time() - cpu0
        p50, p99, mean, most = _summary_ms(latencies)
        return Raw(
            requests=len(latencies),
            seconds=elapsed,
            p50_ms=p50,
            p99_ms=p99,
            mean_ms=mean,
            max_ms=most,
            statuses=dict(statuses),
            transport_errors=errors,
            client_cpu_s=cpu,
            pool_exhausted=exhausted,
        )


def _summary_ms(latencies: list[float]) -> tuple[float, float, float, float]:
    if not latencies:
        return math.nan, math.nan, math.nan, math.nan
    import numpy as np

    arr = np.asarray(latencies) * 1e3
    return (float(np.percentile(arr, 50)), float(np.percentile(arr, 99)), float(arr.mean()), float(arr.max()))


LoadGen = WrkLoad | PythonLoad
WRK_MISSING = "wrk is not installed (apt-get install wrk); use --client python or auto"


def load_generator(client: str, concurrency: int, wrk_threads: int, workdir: Path) -> LoadGen:
    """`--client`'s load generator: wrk when installed (`auto`) or asked for (`wrk`: the caller
    checks that it is installed first, WRK_MISSING), else the asyncio client of this file."""
    wrk = shutil.which("wrk")
    if wrk is not None and client != "python":
        return WrkLoad(wrk, concurrency, wrk_threads, workdir)
    return PythonLoad(concurrency)


def batch_body(size: int) -> bytes:
    return json.dumps({"states": [[1.0]] * size}).encode()


# --------------------------------------------------------------------------------------------------
# Set-up of the service: a policy, and a pool of fresh decisions for the reward phase


def make_policy(base: str) -> str:
    import httpx

    response = httpx.post(base + "/v1/policies", json={"template": "hello_world"}, timeout=30.0)
    if response.status_code != 201:
        raise RuntimeError(f"POST /v1/policies: {response.status_code} {response.text}")
    policy_id: str = response.json()["id"]
    decision = httpx.post(
        f"{base}/v1/policies/{policy_id}/decisions", content=DECISION_BODY, headers=JSON_HEADERS, timeout=30.0
    )
    if decision.status_code != 201 or not decision.json().get("id"):
        raise RuntimeError(f"POST decisions: {decision.status_code} {decision.text}")
    reward = httpx.post(
        f"{base}/v1/decisions/{decision.json()['id']}/reward",
        content=REWARD_BODY,
        headers=JSON_HEADERS,
        timeout=30.0,
    )
    if reward.status_code != 200:
        raise RuntimeError(f"POST reward: {reward.status_code} {reward.text}")
    return policy_id


def make_pool(base: str, policy_id: str, count: int, concurrency: int) -> list[str]:
    """`count` fresh decision ids, made through the decisions endpoint."""
    host, port = _host_port(base)
    request = Connection.request("POST", host, port, f"/v1/policies/{policy_id}/decisions", DECISION_BODY)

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
# Phases


def log(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


@contextlib.contextmanager
def profiling(pid: int, seconds: float, out: Path | None) -> Iterator[None]:
    """py-spy record of `pid` for `seconds` around the block, into `out` (raw collapsed stacks)."""
    if out is None:
        yield
        return
    spy = shutil.which("py-spy") or str(Path(sys.executable).parent / "py-spy")
    proc = subprocess.Popen(
        [
            spy,
            "record",
            "--pid",
            str(pid),
            "--duration",
            str(max(1, int(seconds))),
            "--rate",
            "100",
            "--format",
            "raw",
            "--threads",
            "-o",
            str(out),
        ],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    try:
        yield
    finally:
        try:
            _, err = proc.communicate(timeout=seconds + 30)
        except subprocess.TimeoutExpired:
            os.kill(proc.pid, signal.SIGKILL)
            _, err = proc.communicate()
        if proc.returncode != 0:
            log(f"py-spy failed ({proc.returncode}): {err.decode(errors='replace').strip()[-500:]}")


def run_phase(
    name: str,
    gen: LoadGen,
    target: Target,
    server: Server,
    warmup: float,
    duration: float,
    profile_dir: Path | None = None,
) -> Phase:
    log(f"[{name}] warm-up {warmup:g} s ...")
    if warmup > 0:
        gen.run(target, warmup)
    log(f"[{name}] measuring {duration:g} s ...")
    profile = profile_dir / f"{name}.txt" if profile_dir is not None else None
    cpu0 = cpu_seconds(server.pid)
    with profiling(server.pid, duration, profile):
        raw = gen.run(target, duration)
    cpu1 = cpu_seconds(server.pid)
    non_2xx = sum(n for code, n in raw.statuses.items() if not code.startswith("2"))
    notes = []
    if raw.pool_exhausted:
        notes.append(f"the pool of decision ids ran out after {raw.seconds:.1f} s (raise --pool-factor)")
    server_cpu = None if cpu0 is None or cpu1 is None else 100 * (cpu1 - cpu0) / raw.seconds
    return Phase(
        name=name,
        client=gen.name,
        requests=raw.requests,
        seconds=raw.seconds,
        rps=raw.requests / raw.seconds if raw.seconds > 0 else 0.0,
        p50_ms=raw.p50_ms,
        p99_ms=raw.p99_ms,
        mean_ms=raw.mean_ms,
        max_ms=raw.max_ms,
        statuses=dict(sorted(raw.statuses.items())),
        non_2xx=non_2xx,
        transport_errors=raw.transport_errors,
        client_cpu_pct=100 * raw.client_cpu_s / raw.seconds if raw.seconds > 0 else 0.0,
        client_cores=gen.cores(),
        server_cpu_pct=server_cpu,
        pool_exhausted=raw.pool_exhausted,
        profile=str(profile) if profile is not None else None,
        notes=notes,
    )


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
    for name, target in TARGETS.items():
        phase = phases.get(name)
        if phase is None or bare is None or bare.rps <= 0:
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
    parser.add_argument("--json", action="store_true", help="print the result as JSON on stdout")
    parser.add_argument("--keep", action="store_true", help="keep the temporary directory (database, logs)")
    parser.add_argument("--serve-bare", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--port", type=int, default=0, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    try:
        args.batch_sizes = [int(x) for x in args.batch_sizes.split(",") if x.strip()]
    except ValueError:
        parser.error("--batch-sizes takes numbers separated by commas, e.g. 1,16,256,1024")
    if args.duration <= 0 or args.warmup < 0 or args.concurrency < 1:
        parser.error("--duration must be > 0, --warmup >= 0, --concurrency >= 1")
    return args


def _raise_interrupt(signum: int, _frame: FrameType | None) -> None:
    raise KeyboardInterrupt(f"signal {signum}")


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.serve_bare:
        serve_bare(args.port)
        return 0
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
    try:
        env = {
            **os.environ,
            "PGS_DATABASE_URL": f"sqlite:///{workdir / 'pgs.db'}",
            "PGS_LOG_LEVEL": "warning",
        }
        port = free_port()
        service = Server(
            "service", [sys.executable, "-m", "service.cli", "serve", "--port", str(port)], env, port, workdir
        )
        servers.append(service)
        bare_port = free_port()
        bare = Server(
            "bare",
            [sys.executable, str(Path(__file__).resolve()), "--serve-bare", "--port", str(bare_port)],
            {**os.environ},
            bare_port,
            workdir,
        )
        servers.append(bare)
        log(
            f"service pid {service.pid} on {service.base} (sqlite in {workdir}), bare pid {bare.pid} on "
            f"{bare.base}; load generator {gen.name}"
        )
        service.wait_ready()
        bare.wait_ready()
        stacks = {server.name: server_stack(server.pid) for server in (service, bare)}
        log(f"event loop and HTTP parser of each server: {stacks}")
        policy_id = make_policy(service.base)
        for number in range(1, args.rounds + 1):
            log(f"round {number} of {args.rounds}")
            rounds.append(measure_round(gen, service, bare, policy_id, args))
    except KeyboardInterrupt:
        log("interrupted: stopping the servers")
        return 130
    finally:
        for server in reversed(servers):
            server.stop()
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
        "database": "sqlite",
        "python": sys.version.split()[0],
    }
    results = [report(phases, config) for phases in rounds]
    summary = median_ratios(results)
    if args.json:
        print(json.dumps({"rounds": results, "median_ratios": summary}, indent=2))
    else:
        for number, result in enumerate(results, 1):
            print(f"\n=== round {number} of {len(results)}")
            print_report(result)
        print_summary(summary, len(results))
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
    gen: LoadGen, service: Server, bare: Server, policy_id: str, args: argparse.Namespace
) -> dict[str, Phase]:
    """The phases once, back to back, so that they share the machine's load of the moment."""
    phases: dict[str, Phase] = {}
    if args.only_batches:
        measure_batches(phases, gen, service, policy_id, args)
        return phases
    phases["bare"] = run_phase(
        "bare", gen, Target(bare.base, "/echo", DECISION_BODY), bare, args.warmup, args.duration
    )
    decisions = Target(service.base, f"/v1/policies/{policy_id}/decisions", DECISION_BODY)
    phases["decisions"] = run_phase(
        "decisions", gen, decisions, service, args.warmup, args.duration, args.profile
    )
    seconds = args.warmup + args.duration
    count = max(1000, math.ceil(args.pool_factor * phases["decisions"].rps * seconds))
    log(f"[rewards] making a pool of {count} fresh decisions (untimed) ...")
    started = time.perf_counter()
    pool = make_pool(service.base, policy_id, count, max(args.concurrency, 32))
    log(f"[rewards] pool made in {time.perf_counter() - started:.1f} s")
    rewards = Target(service.base, "/", REWARD_BODY, pool=pool)
    phases["rewards"] = run_phase("rewards", gen, rewards, service, args.warmup, args.duration, args.profile)
    measure_batches(phases, gen, service, policy_id, args)
    return phases


def measure_batches(
    phases: dict[str, Phase], gen: LoadGen, service: Server, policy_id: str, args: argparse.Namespace
) -> None:
    for size in args.batch_sizes:
        name = f"batch-{size}"
        target = Target(service.base, f"/v1/policies/{policy_id}/decisions/batch", batch_body(size))
        phases[name] = run_phase(name, gen, target, service, args.warmup, args.duration, args.profile)
        phases[name].decisions_per_request = size


def median_ratios(results: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Per target: the median of the rounds' req/s ratios, and the lowest and highest."""
    out: dict[str, dict[str, Any]] = {}
    for name, target in TARGETS.items():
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
            f"{name:<10} {100 * s['median']:5.1f}% ({100 * s['min']:.1f}-{100 * s['max']:.1f}%), "
            f"{verdict} the {100 * s['target']:.0f}% target"
        )


if __name__ == "__main__":
    sys.exit(main())
