"""The client side of `pgs evaluate`: submit an evaluation to a running service over HTTP, follow
it with a progress bar on stderr, print the candidates x estimators table on stdout."""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from typing import Any, TextIO

import httpx

from service.config import server_url

BAR_WIDTH = 30
POLL_SECONDS = 0.5
TERMINAL = ("succeeded", "failed", "cancelled")
ESTIMATORS = ("ips", "snips", "dr")
CANDIDATE_HELP = (
    "current (this policy's theta), greedy (the same, greedy), uniform, logging (a check: it "
    "gives the observed mean), policy:ID (another policy of the same shape), each optionally "
    "followed by @greedy or @sample; repeat the option for several (default: current greedy uniform logging)"
)
DEFAULT_CANDIDATES = ["current", "greedy", "uniform", "logging"]


class UsageError(ValueError):
    pass


def candidate(text: str) -> dict[str, Any]:
    """`current`, `greedy`, `uniform`, `logging`, `policy:ID`, optionally `@greedy`/`@sample`."""
    name, _, mode = text.partition("@")
    if mode not in ("", "sample", "greedy"):
        raise UsageError(f"unknown mode {mode!r} in {text!r}: use @sample or @greedy")
    if name == "greedy":
        name, mode = "current", mode or "greedy"
    if name.startswith("policy:") and len(name) > len("policy:"):
        out: dict[str, Any] = {"kind": "policy", "policy_id": name.removeprefix("policy:")}
    elif name in ("current", "uniform", "logging"):
        out = {"kind": name}
    else:
        raise UsageError(f"unknown candidate {text!r}: {CANDIDATE_HELP}")
    if mode:
        out["mode"] = mode
    return out


def _bar(ev: dict[str, Any]) -> str:
    done, total = ev["progress"]["done"], ev["progress"]["total"]
    filled = int(BAR_WIDTH * done / total) if total else 0
    counts = f"{done:,}/{total:,} decisions read" if total is not None else "counting the window"
    return f"[{'#' * filled}{'.' * (BAR_WIDTH - filled)}] {counts} {ev['status']}"


def _num(x: float | None, digits: int = 4) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    return f"{x:.{digits}f}"


def _name(c: dict[str, Any]) -> str:
    name = f"policy:{c['policy_id'][:8]}" if c["kind"] == "policy" else c["kind"]
    return f"{name} ({c['mode']})" if c["kind"] in ("current", "theta", "policy") else name


def table(ev: dict[str, Any]) -> str:
    """The candidates x estimators table, with ESS, the largest weight and the unsupported share."""
    header = [
        "candidate",
        *[f"{e.upper()} [95% interval]" for e in ESTIMATORS],
        "ESS",
        "max w",
        "unsupported",
    ]
    rows = []
    for c in ev["candidates"]:
        cells = [_name(c)]
        for e in ESTIMATORS:
            est = (c["estimates"] or {}).get(e)
            cells.append(
                "-" if est is None else f"{_num(est['estimate'])} [{_num(est['low'])}, {_num(est['high'])}]"
            )
        share = c["unsupported_share"]
        cells += [
            _num(c["effective_sample_size"], 1),
            _num(c["max_weight"], 2),
            "-" if share is None else f"{100 * share:.1f}%",
        ]
        rows.append(cells)
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]
    lines = [
        "  ".join(cell.ljust(w) for cell, w in zip(r, widths, strict=True)).rstrip() for r in [header, *rows]
    ]
    lines.insert(1, "  ".join("-" * w for w in widths))
    mean = ev["observed_mean"]
    out = [
        f"evaluation {ev['id']} of policy {ev['policy_id']}: {ev['decisions']:,} rewarded decisions, "
        f"observed mean reward {_num(mean)}",
        *lines,
    ]
    for c in ev["candidates"]:
        out += [f"warning ({_name(c)}): {w}" for w in c["warnings"]]
    return "\n".join(out)


def _problem(response: httpx.Response) -> str:
    try:
        body = response.json()
    except ValueError:
        return response.text[:300]
    detail = str(body.get("detail", response.text))
    errors = body.get("errors") or []
    return detail + "".join(f"\n  {e.get('pointer') or e.get('loc')}: {e.get('message')}" for e in errors[:5])


def evaluate(args: argparse.Namespace, *, err: TextIO = sys.stderr, out: TextIO = sys.stdout) -> int:
    """Exit 0 when the evaluation succeeded, 1 when it failed or was cancelled, 2 when it was refused."""
    try:
        candidates = [candidate(c) for c in (args.candidate or DEFAULT_CANDIDATES)]
    except UsageError as exc:
        print(f"pgs evaluate: {exc}", file=err)
        return 2
    body: dict[str, Any] = {"candidates": candidates}
    for field in ("since", "until", "min_version", "max_version", "seed"):
        if getattr(args, field, None) is not None:
            body[field] = getattr(args, field)
    base = server_url(args.url)
    key = args.api_key or os.environ.get("PGS_API_KEY")
    headers = {"Authorization": f"Bearer {key}"} if key else {}
    with httpx.Client(base_url=base, headers=headers, timeout=30) as client:
        try:
            response = client.post(f"/v1/policies/{args.policy_id}/evaluations", json=body)
        except httpx.HTTPError as exc:
            print(f"pgs: cannot reach the service at {base} ({exc}); is `pgs serve` running?", file=err)
            return 2
        if response.status_code != 202:
            print(f"pgs: {response.status_code}: {_problem(response)}", file=err)
            return 2
        ev = response.json()
        print(f"evaluation {ev['id']} queued (seed {ev['seed']})", file=err)
        if args.no_watch:
            print(json.dumps(ev), file=out)
            return 0
        followed = _follow(client, ev, err)
    print(file=err)
    if followed is None:
        return 1
    ev = followed
    if ev["status"] != "succeeded":
        print(f"evaluation {ev['id']} {ev['status']}" + (f": {ev['error']}" if ev["error"] else ""), file=out)
        return 1
    print(table(ev), file=out)
    return 0


def _follow(client: httpx.Client, ev: dict[str, Any], err: TextIO) -> dict[str, Any] | None:
    """Poll until the evaluation ends, redrawing the bar; a lost connection, a 429 or a 503 is
    retried; None if it is gone (its policy deleted, the key revoked)."""
    while True:
        print("\r" + _bar(ev), end="", file=err, flush=True)
        if ev["status"] in TERMINAL:
            return ev
        time.sleep(POLL_SECONDS)
        try:
            response = client.get(f"/v1/evaluations/{ev['id']}")
        except httpx.HTTPError as exc:
            print(f"\npgs: connection failed ({exc}); retrying", file=err)
            continue
        if response.status_code == 200:
            ev = response.json()
            continue
        print(f"\npgs: {response.status_code}: {_problem(response)}", file=err)
        if response.status_code not in (429, 503):
            return None
        time.sleep(1)


def add_parser(sub: Any, url_help: str) -> argparse.ArgumentParser:
    parser: argparse.ArgumentParser = sub.add_parser(
        "evaluate",
        help="evaluate candidate policies offline on a policy's logged decisions (a running service)",
    )
    parser.add_argument("policy_id")
    parser.add_argument("--candidate", action="append", metavar="CANDIDATE", help=CANDIDATE_HELP)
    parser.add_argument("--since", help="decisions made at or after this ISO 8601 time")
    parser.add_argument("--until", help="decisions made before this ISO 8601 time (default: now)")
    parser.add_argument("--min-version", type=int, help="decisions of this policy version or later")
    parser.add_argument("--max-version", type=int, help="decisions of this policy version or earlier")
    parser.add_argument("--seed", type=int, help="the bootstrap's seed (random if omitted)")
    parser.add_argument("--no-watch", action="store_true", help="print the queued evaluation and return")
    parser.add_argument("--url", help=url_help)
    parser.add_argument("--api-key", help="an API key (default: PGS_API_KEY)")
    return parser
