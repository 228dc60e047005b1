"""CPU time per recorded decision of batch decision requests, in process: no HTTP server, no client.

The service's ASGI application (`create_app(tune_gc=True)`, as `pgs serve` builds it) on a fresh
SQLite file is called directly with ``--concurrency`` requests in flight, each
``POST /v1/policies/{id}/decisions/batch`` of ``--batch`` states ``[1.0]`` of a Hello World policy
(bench/http.py's batch phases without uvicorn, httptools and wrk). It prints the process's CPU time
(every thread: the writer's COMMIT too) per decision, and with ``--profile FILE`` writes a cProfile
of the measured requests (CPU time, `time.process_time`) to FILE.

A reference loop (``sum(range(10**7))``) is timed first: on a shared machine compare figures taken
at the same moment only, and give the load average with them.

    PYTHONPATH=. .venv/bin/python bench/batch_cpu.py [--batch 256] [--requests 40] [--profile out.prof]
"""

from __future__ import annotations

import os
import sys

# Run as `python bench/batch_cpu.py`, this folder is sys.path[0], and its http.py would shadow the
# standard library's `http` package (which starlette imports): put the repository there instead, as
# bench/http.py does (bench.harness is imported from it).
if sys.path and os.path.realpath(sys.path[0] or os.curdir) == os.path.dirname(os.path.realpath(__file__)):
    sys.path[0] = os.path.dirname(os.path.dirname(os.path.realpath(__file__)))

import argparse
import asyncio
import cProfile
import tempfile
import time
from pathlib import Path

import orjson

from bench.harness import asgi_post, service_in_process


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--batch", type=int, default=256, help="states per request (default 256)")
    parser.add_argument("--concurrency", type=int, default=16, help="requests in flight (default 16)")
    parser.add_argument("--requests", type=int, default=40, help="measured requests per client (default 40)")
    parser.add_argument("--profile", type=Path, help="write a cProfile (CPU time) of the measured part here")
    args = parser.parse_args(argv)
    started = time.process_time()
    sum(range(10**7))
    print(
        f"reference loop: {time.process_time() - started:.3f} s of CPU; load average {os.getloadavg()[0]:.2f}"
    )
    workdir = Path(tempfile.mkdtemp(prefix="pgs-batch-cpu-"))
    os.environ["PGS_DATABASE_URL"] = f"sqlite:///{workdir / 'pgs.db'}"
    os.environ["PGS_LOG_LEVEL"] = "warning"
    asyncio.run(_run(args))


async def _run(args: argparse.Namespace) -> None:
    async with service_in_process() as app:
        _, created = await asgi_post(app, "/v1/policies", {"template": "hello_world"})
        path = f"/v1/policies/{orjson.loads(created)['id']}/decisions/batch"
        body = {"states": [[1.0]] * args.batch}

        async def client(requests: int) -> None:
            for _ in range(requests):
                status, answer = await asgi_post(app, path, body)
                if status != 201:
                    sys.exit(f"batch decision answered {status}: {answer[:300]!r}")

        await asyncio.gather(*(client(3) for _ in range(args.concurrency)))  # warm-up
        profile = cProfile.Profile(time.process_time) if args.profile else None
        cpu, wall = time.process_time(), time.perf_counter()
        if profile is not None:
            profile.enable()
        await asyncio.gather(*(client(args.requests) for _ in range(args.concurrency)))
        if profile is not None:
            profile.disable()
            profile.dump_stats(args.profile)
        cpu, wall = time.process_time() - cpu, time.perf_counter() - wall
        n = args.requests * args.concurrency * args.batch
        print(f"batch {args.batch}, {args.concurrency} in flight: {n} decisions in {cpu:.2f} s of CPU "
              f"({wall:.2f} s): {cpu / n * 1e6:.1f} us of CPU per decision")  # fmt: skip


if __name__ == "__main__":
    main()
