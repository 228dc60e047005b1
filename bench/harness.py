"""The shared part of the HTTP benchmarks: servers, the bare endpoint, load generators, phases.

bench/http.py, bench/personalizer.py, bench/overload.py, bench/soak.py, bench/client.py and
bench/online.py import it; it measures nothing itself.

* ``Server``: a server subprocess (``pgs serve``, or the bare app) on a free port of 127.0.0.1, its
  log in the bench's temporary directory, stopped by its PID (SIGTERM, then SIGKILL after 20 s).
* The bare endpoint: ``POST /echo`` on a tiny FastAPI app (``start_bare``), a pydantic body the size
  of a decision request and a response shaped like a decision: what uvicorn + FastAPI cost on this
  machine with nothing behind them, the baseline the service's figures are ratios to. It runs as
  ``python -m bench.harness serve-bare --port N``, with the uvicorn settings of ``pgs serve``.
* Load generators: ``wrk`` with a small Lua script where it is installed (cheap per request), else
  ``PythonLoad``, a minimal asyncio HTTP/1.1 client (``Connection``) in this process.
* ``run_phase``: one warm-up and one measured run of a load against a ``Target``, with the
  client's and the server's CPU use, every status counted, optionally a py-spy profile.
* In process, no server (bench/batch_cpu.py, bench/hot_cpu.py): ``service_in_process``, the
  service's ASGI application started, and ``asgi_post``, one POST straight through it.
"""

from __future__ import annotations

import os
import sys

# Run as `python bench/harness.py`, this file's folder is sys.path[0] and bench/http.py would shadow
# the standard library's `http` package (which httpx, uvicorn and starlette import): put the
# repository there instead.
if sys.path and os.path.realpath(sys.path[0] or os.curdir) == os.path.dirname(os.path.realpath(__file__)):
    sys.path[0] = os.path.dirname(os.path.dirname(os.path.realpath(__file__)))

import argparse
import asyncio
import contextlib
import json
import math
import resource
import shutil
import signal
import socket
import subprocess
import time
import uuid
from collections import Counter
from collections.abc import AsyncIterator, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import orjson
from pydantic import BaseModel

if TYPE_CHECKING:
    from starlette.types import Message

REPO = Path(__file__).resolve().parent.parent
HOST = "127.0.0.1"
DECISION_BODY = b'{"state": [1.0]}'
REWARD_BODY = b'{"reward": 1.0}'
JSON_HEADERS = {"content-type": "application/json"}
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
    """Run the bare app (in the subprocess `start_bare` starts)."""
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
    """A free port of 127.0.0.1: the first free one of PGS_BENCH_PORTS (``8340-8359``) when it is
    set, so that benches sharing a machine keep to their own ports, else one the system picks."""
    span = os.environ.get("PGS_BENCH_PORTS", "")
    candidates = [0]
    if span:
        low, _, high = span.partition("-")
        candidates = list(range(int(low), int(high or low) + 1))
    for candidate in candidates:
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
            try:
                sock.bind((HOST, candidate))
            except OSError:
                continue
            port: int = sock.getsockname()[1]
        if candidate == 0 or port not in _GIVEN:
            _GIVEN.add(port)
            return port
    raise RuntimeError(f"no free port in PGS_BENCH_PORTS={span}")


_GIVEN: set[int] = set()  # ports handed out already: a server may not have bound its port yet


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

    def __init__(
        self, name: str, argv: list[str], env: dict[str, str], port: int, logdir: Path, cwd: Path = REPO
    ) -> None:
        self.name = name
        self.port = port
        self.base = f"http://{HOST}:{port}"
        self.log_path = logdir / f"{name}.log"
        self._log = self.log_path.open("wb")
        self.proc = subprocess.Popen(
            argv,
            cwd=cwd,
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
-- Written by bench/harness.py. Counts every status, reports JSON on one line prefixed WRK_RESULT.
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
        self._pools: dict[int, tuple[list[str], Path]] = {}  # the pool kept: its id is not reused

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
            self._pools[id(pool)] = (pool, path)
        return self._pools[id(pool)][1]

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


def host_port(base: str) -> tuple[str, int]:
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
        host, port = host_port(target.base)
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


# --------------------------------------------------------------------------------------------------
# Set-up of the service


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


def make_sized_policy(base: str, features: int, actions: int) -> str:
    """A policy of (features + bias) x actions parameters, its learner the service's default."""
    import httpx

    spec = {
        "name": f"bench-{features}x{actions}", "features": features, "feature_map": "identity", "bias": True,
        "heads": [{"name": "action", "actions": [f"a{i}" for i in range(actions)]}], "init": {"seed": 1},
    }  # fmt: skip
    response = httpx.post(base + "/v1/policies", json=spec, timeout=60.0)
    if response.status_code != 201:
        raise RuntimeError(f"POST /v1/policies: {response.status_code} {response.text}")
    policy_id: str = response.json()["id"]
    return policy_id


def sized_state(features: int) -> bytes:
    """A decision body of `features` numbers, the same each request (a dense state: every weight
    of the chosen and the other actions moves with a reward)."""
    return json.dumps({"state": [round(0.5 + 0.4 * math.sin(i), 3) for i in range(features)]}).encode()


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


@dataclass
class Sequential:
    """One client, one keep-alive connection, one request at a time: its latency alone."""

    name: str
    rounds: int
    seconds: float
    p50_ms: float
    p90_ms: float
    errors: int

    @property
    def rounds_per_s(self) -> float:
        return self.rounds / self.seconds if self.seconds > 0 else 0.0


def run_sequential(name: str, base: str, seconds: float, policy_id: str | None) -> Sequential:
    """`seconds` of rounds of two requests on one connection: a decision then its reward on the
    service (`policy_id`), or two POST /echo on the bare endpoint (`policy_id` None); the p50 is of
    every request, both kinds together."""
    host, port = host_port(base)

    async def run() -> Sequential:
        conn = Connection(host, port)
        if policy_id is None:
            first = Connection.request("POST", host, port, "/echo", DECISION_BODY)
        else:
            first = Connection.request(
                "POST", host, port, f"/v1/policies/{policy_id}/decisions", DECISION_BODY
            )
        latencies: list[float] = []
        rounds = errors = 0
        t0 = time.perf_counter()
        try:
            while time.perf_counter() - t0 < seconds:
                start = time.perf_counter()
                status, body = await conn.send(first)
                middle = time.perf_counter()
                if status != 201:
                    errors += 1
                    continue
                if policy_id is None:
                    second = first
                else:
                    second = Connection.request(
                        "POST", host, port, f"/v1/decisions/{json.loads(body)['id']}/reward", REWARD_BODY
                    )
                status, _ = await conn.send(second)
                end = time.perf_counter()
                errors += status >= 300
                latencies += [middle - start, end - middle]
                rounds += 1
        finally:
            await conn.close()
        elapsed = time.perf_counter() - t0
        ordered = sorted(latencies) or [math.nan]
        return Sequential(
            name, rounds, elapsed, 1e3 * ordered[len(ordered) // 2],
            1e3 * ordered[int(0.9 * (len(ordered) - 1))], errors,
        )  # fmt: skip

    return asyncio.run(run())


def service_trees(old_tree: Path | None) -> dict[str, tuple[Path, Path]]:
    """The services a bench compares, by label: this checkout's ("new": this Python, this folder)
    and, with `old_tree`, that checkout's ("old": its .venv's Python, its folder)."""
    trees = {"new": (Path(sys.executable), REPO)}
    if old_tree is not None:
        old = old_tree.resolve()
        trees["old"] = (old / ".venv" / "bin" / "python", old)
    return trees


def tree_service(label: str, python: Path, tree: Path, database_url: str, workdir: Path) -> Server:
    """`pgs serve` of the checkout `tree` (run from it, without this process's PYTHONPATH, so that it
    imports its own service) on a free port and `database_url`, started (call `wait_ready`)."""
    env = {**os.environ, "PGS_DATABASE_URL": database_url, "PGS_LOG_LEVEL": "warning"}
    env.pop("PYTHONPATH", None)
    port = free_port()
    argv = [str(python), "-m", "service.cli", "serve", "--port", str(port)]
    return Server(f"service-{label}", argv, env, port, workdir, cwd=tree)


def start_bare(workdir: Path) -> Server:
    """The bare endpoint's server on a free port (wait for it with `wait_ready`)."""
    port = free_port()
    argv = [sys.executable, "-m", "bench.harness", "serve-bare", "--port", str(port)]
    return Server("bare", argv, {**os.environ}, port, workdir)


# --------------------------------------------------------------------------------------------------
# In process


@contextlib.asynccontextmanager
async def service_in_process() -> AsyncIterator[Any]:
    """The service's ASGI application as `pgs serve` builds it (`create_app(tune_gc=True)`) on
    PGS_DATABASE_URL, migrated first, its lifespan started; shut down on leaving (not after an error:
    the process is ending)."""
    from service.app import create_app
    from service.config import Settings
    from service.migrate import upgrade

    upgrade(Settings().database_url)
    app = create_app(tune_gc=True)
    lifespan: asyncio.Queue[Message] = asyncio.Queue()
    answers: asyncio.Queue[Message] = asyncio.Queue()
    task = asyncio.create_task(app({"type": "lifespan", "asgi": {"version": "3.0"}, "state": {}},
                                   lifespan.get, answers.put))  # fmt: skip
    await lifespan.put({"type": "lifespan.startup"})
    assert (await answers.get())["type"] == "lifespan.startup.complete"
    yield app
    await lifespan.put({"type": "lifespan.shutdown"})
    await answers.get()
    await task


async def asgi_post(app: Any, path: str, body: Any) -> tuple[int, bytes]:
    """One POST through the ASGI application, as a server would call it."""
    raw, sent, status, chunks = orjson.dumps(body), False, 0, []

    async def receive() -> Message:
        nonlocal sent
        if sent:
            await asyncio.Event().wait()  # the client never goes away
        sent = True
        return {"type": "http.request", "body": raw, "more_body": False}

    async def send(message: Message) -> None:
        nonlocal status
        if message["type"] == "http.response.start":
            status = message["status"]
        elif message["type"] == "http.response.body":
            chunks.append(message.get("body", b""))

    # Starlette sets "app" to itself on entry anyway: given or not, the application sees the same.
    scope = {"type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1", "method": "POST",
             "scheme": "http", "path": path, "raw_path": path.encode(), "query_string": b"", "root_path": "",
             "headers": [(b"content-type", b"application/json"), (b"host", b"bench")],
             "client": ("127.0.0.1", 1), "server": ("127.0.0.1", 80), "app": app}  # fmt: skip
    await app(scope, receive, send)
    return status, b"".join(chunks)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Run the bare endpoint the HTTP benchmarks compare with.")
    parser.add_argument("command", choices=["serve-bare"])
    parser.add_argument("--port", type=int, required=True)
    args = parser.parse_args(argv)
    serve_bare(args.port)
    return 0


if __name__ == "__main__":
    sys.exit(main())
