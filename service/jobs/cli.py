"""The client side of `pgs jobs watch` and `pgs train`: HTTP to a running service, a progress bar."""

from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Any, TextIO

import httpx

from service.config import server_url

BAR_WIDTH = 30
TERMINAL = ("succeeded", "failed", "cancelled")


def _bar(job: dict[str, Any]) -> str:
    done, total = job["progress"]["epoch"], job["progress"]["epochs"]
    filled = int(BAR_WIDTH * done / total) if total else 0
    mean = job.get("mean_return_10")
    remaining = job.get("remaining_seconds")
    return (
        f"[{'#' * filled}{'.' * (BAR_WIDTH - filled)}] {done}/{total} {job['status']}"
        + (f"  mean return (10) {mean:8.3f}" if mean is not None else "")
        + (f"  ~{remaining:.0f} s left" if remaining is not None and job["status"] == "running" else "")
    )


def _summary(job: dict[str, Any], out: TextIO) -> None:
    print(
        f"job {job['id']} {job['status']} after "
        f"{job['progress']['epoch']}/{job['progress']['epochs']} epochs, "
        f"{job['elapsed_seconds']:.2f} s of training, {job['attempts']} attempt(s)",
        file=out,
    )
    if job.get("mean_return_10") is not None:
        print(f"latest 10-epoch mean return: {job['mean_return_10']:.4f}", file=out)
    print(f"policy: {job['policy_id']}", file=out)
    if job.get("error"):
        print(f"error: {job['error']}", file=out)


def watch(url: str | None, job_id: str, *, out: TextIO = sys.stderr) -> int:
    """Follow the job's event stream with a progress bar; exit 0 if it succeeded, 1 otherwise."""
    base = server_url(url)
    job: dict[str, Any] | None = None
    while True:
        try:
            with (
                httpx.Client(base_url=base, timeout=httpx.Timeout(10, read=60)) as client,
                client.stream("GET", f"/v1/jobs/{job_id}/events") as response,
            ):
                if response.status_code != 200:
                    response.read()
                    print(f"pgs: {response.json().get('detail', response.text)}", file=out)
                    return 2
                event = None
                for line in response.iter_lines():
                    if line.startswith("event: "):
                        event = line.removeprefix("event: ")
                    elif line.startswith("data: "):
                        job = json.loads(line.removeprefix("data: "))
                        print("\r" + _bar(job), end="", file=out, flush=True)
                        if event == "end":
                            print(file=out)
                            _summary(job, sys.stdout)
                            return 0 if job["status"] == "succeeded" else 1
        except httpx.HTTPError as exc:
            print(f"\npgs: connection to {base} failed ({exc}); retrying", file=out)
            time.sleep(1)


def train(args: argparse.Namespace) -> int:
    body: dict[str, Any] = {"environment": args.environment.replace("-", "_"), "epochs": args.epochs}
    for field in ("seed", "learning_rate", "objective", "trajectories_per_update", "from_policy", "priority"):
        value = getattr(args, field)
        if value is not None:
            body[field] = value
    base = server_url(args.url)
    try:
        response = httpx.post(f"{base}/v1/jobs", json=body, timeout=30)
    except httpx.HTTPError as exc:
        print(f"pgs: cannot reach the service at {base} ({exc}); is `pgs serve` running?", file=sys.stderr)
        return 2
    if response.status_code != 202:
        print(f"pgs: {response.json().get('detail', response.text)}", file=sys.stderr)
        return 2
    job = response.json()
    print(f"job {job['id']} queued (policy {job['policy_id']}, seed {job['seed']})", file=sys.stderr)
    if args.no_watch:
        print(json.dumps(job))
        return 0
    return watch(base, job["id"])
