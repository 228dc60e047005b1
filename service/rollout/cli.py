"""`pgs challengers POLICY_ID`: a policy's challengers and its champion, from a running service, as
a table in the terminal (the GET /v1/policies/{id}/challengers answer, docs/rollout.md); `pgs
challengers --loop`: the Personalizer loop's of the API key (GET /personalizer/v1.0/challengers,
the key sent as Personalizer's `Ocp-Apim-Subscription-Key`), in the same columns, the learner's
column holding the challenger's Vowpal Wabbit arguments."""

from __future__ import annotations

import argparse
import os
import sys
from typing import Any, TextIO

import httpx

from service.config import server_url

COLUMNS = (
    "challenger",
    "learner",
    "events",
    "estimate",
    "interval",
    "ess",
    "champion",
    "its interval",
    "eligible",
)


def _value(x: float | None) -> str:
    return "-" if x is None else f"{x:.4f}"


def _interval(e: dict[str, Any]) -> str:
    return "-" if not e["events"] else f"[{e['lower']:.4f}, {e['upper']:.4f}]"


def _aligned(head: str, rows: list[tuple[str, ...]]) -> str:
    if not rows:
        return head + "\nno challengers"
    rows = [COLUMNS, *rows]
    widths = [max(len(r[i]) for r in rows) for i in range(len(COLUMNS))]
    lines = ["  ".join(cell.ljust(w) for cell, w in zip(r, widths, strict=True)).rstrip() for r in rows]
    return "\n".join([head, *lines])


def table(listing: dict[str, Any]) -> str:
    """The challengers as aligned columns, under a line saying the rule, confidence and range."""
    low, high = listing["reward_range"]
    head = (
        f"policy {listing['policy_id']} (champion version {listing['champion_version']}): rule "
        f"{listing['rule']}, confidence {listing['confidence']}, reward range [{low:g}, {high:g}]"
    )
    return _aligned(
        head,
        [
            _row(c, _learner(c) + (" auto" if c["auto_promote"] else ""), "effective_sample_size")
            for c in listing["items"]
        ],
    )


def _learner(c: dict[str, Any]) -> str:
    """A policy's challenger's learner: its kind, and the article rule's alpha when it has its own."""
    kind, rate = str(c["learner"]["kind"]), c.get("learning_rate")
    return kind if rate is None else f"{kind} alpha={rate:g}"


def loop_table(listing: dict[str, Any]) -> str:
    """A loop's challengers (Personalizer's camelCase answer) in the same columns."""
    low, high = listing["rewardRange"]
    auto = "on" if listing["isAutoOptimizationEnabled"] else "off"
    head = (
        f"Personalizer loop (champion version {listing['championVersion']}): rule {listing['rule']}, "
        f"confidence {listing['confidence']}, reward range [{low:g}, {high:g}], auto-optimization {auto}"
    )
    return _aligned(head, [_row(c, c["arguments"], "effectiveSampleSize") for c in listing["value"]])


def _row(c: dict[str, Any], learner: str, ess_key: str) -> tuple[str, ...]:
    """One challenger's cells; a policy's and a loop's answers differ in the learner and the case
    of the effective sample size's key."""
    return (
        c["name"] or c["id"],
        learner,
        str(c["estimate"]["events"]),
        _value(c["estimate"]["estimate"]),
        _interval(c["estimate"]),
        f"{c['estimate'][ess_key]:.0f}",
        _value(c["champion"]["estimate"]),
        _interval(c["champion"]),
        "yes" if c["eligible"] else "no",
    )


def _refusal(response: httpx.Response) -> str:
    """A refusal's words: /v1's problem `detail`, or Personalizer's `error.message`."""
    try:
        body = response.json()
    except ValueError:
        return response.text
    if isinstance(body, dict) and isinstance(body.get("error"), dict):
        return str(body["error"].get("message", response.text))
    return str(body.get("detail", response.text)) if isinstance(body, dict) else response.text


def challengers(
    args: argparse.Namespace,
    *,
    out: TextIO = sys.stdout,
    err: TextIO = sys.stderr,
    client: httpx.Client | None = None,
) -> int:
    """Exit 0 with the table; 2 when the service cannot be reached or refuses (its problem's detail)."""
    loop = bool(getattr(args, "loop", False))
    if loop == (args.policy_id is not None):
        print("pgs: give a POLICY_ID, or --loop for the API key's Personalizer loop (not both)", file=err)
        return 2
    key = args.api_key or os.environ.get("PGS_API_KEY")
    headers = {"Authorization": f"Bearer {key}"} if key else {}
    path = f"/v1/policies/{args.policy_id}/challengers"
    if loop:
        headers = {"Ocp-Apim-Subscription-Key": key} if key else {}
        path = "/personalizer/v1.0/challengers"
    base = server_url(args.url)
    own = client is None
    http = httpx.Client(base_url=base, timeout=30) if client is None else client
    try:
        response = http.get(path, headers=headers)
    except httpx.HTTPError as exc:
        print(f"pgs: cannot reach the service at {base} ({exc}); is `pgs serve` running?", file=err)
        return 2
    finally:
        if own:
            http.close()
    if response.status_code != 200:
        print(f"pgs: {response.status_code}: {_refusal(response)}", file=err)
        return 2
    print(loop_table(response.json()) if loop else table(response.json()), file=out)
    return 0


def add_parser(sub: Any, url_help: str) -> argparse.ArgumentParser:
    parser: argparse.ArgumentParser = sub.add_parser(
        "challengers",
        help="a policy's (or, with --loop, the Personalizer loop's) challengers, their estimates and "
        "intervals, and the champion's",
    )
    parser.add_argument("policy_id", nargs="?", help="the policy (omit it with --loop)")
    parser.add_argument(
        "--loop", action="store_true", help="the API key's Personalizer loop instead of a policy"
    )
    parser.add_argument("--url", help=url_help)
    parser.add_argument("--api-key", help="an API key (default: PGS_API_KEY)")
    return parser
