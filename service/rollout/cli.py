"""`pgs challengers POLICY_ID`: a policy's challengers and its champion, from a running service, as
a table in the terminal (the GET /v1/policies/{id}/challengers answer, docs/rollout.md)."""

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


def table(listing: dict[str, Any]) -> str:
    """The challengers as aligned columns, under a line saying the rule, confidence and range."""
    low, high = listing["reward_range"]
    head = (
        f"policy {listing['policy_id']} (champion version {listing['champion_version']}): rule "
        f"{listing['rule']}, confidence {listing['confidence']}, reward range [{low:g}, {high:g}]"
    )
    if not listing["items"]:
        return head + "\nno challengers"
    rows = [COLUMNS] + [
        (
            c["name"] or c["id"],
            c["learner"]["kind"] + (" auto" if c["auto_promote"] else ""),
            str(c["estimate"]["events"]),
            _value(c["estimate"]["estimate"]),
            _interval(c["estimate"]),
            f"{c['estimate']['effective_sample_size']:.0f}",
            _value(c["champion"]["estimate"]),
            _interval(c["champion"]),
            "yes" if c["eligible"] else "no",
        )
        for c in listing["items"]
    ]
    widths = [max(len(r[i]) for r in rows) for i in range(len(COLUMNS))]
    lines = ["  ".join(cell.ljust(w) for cell, w in zip(r, widths, strict=True)).rstrip() for r in rows]
    return "\n".join([head, *lines])


def challengers(
    args: argparse.Namespace,
    *,
    out: TextIO = sys.stdout,
    err: TextIO = sys.stderr,
    client: httpx.Client | None = None,
) -> int:
    """Exit 0 with the table; 2 when the service cannot be reached or refuses (its problem's detail)."""
    key = args.api_key or os.environ.get("PGS_API_KEY")
    headers = {"Authorization": f"Bearer {key}"} if key else {}
    base = server_url(args.url)
    own = client is None
    http = httpx.Client(base_url=base, timeout=30) if client is None else client
    try:
        response = http.get(f"/v1/policies/{args.policy_id}/challengers", headers=headers)
    except httpx.HTTPError as exc:
        print(f"pgs: cannot reach the service at {base} ({exc}); is `pgs serve` running?", file=err)
        return 2
    finally:
        if own:
            http.close()
    if response.status_code != 200:
        detail = response.json().get("detail", response.text) if response.content else response.text
        print(f"pgs: {response.status_code}: {detail}", file=err)
        return 2
    print(table(response.json()), file=out)
    return 0


def add_parser(sub: Any, url_help: str) -> argparse.ArgumentParser:
    parser: argparse.ArgumentParser = sub.add_parser(
        "challengers", help="a policy's challengers, their estimates and intervals, and the champion's"
    )
    parser.add_argument("policy_id")
    parser.add_argument("--url", help=url_help)
    parser.add_argument("--api-key", help="an API key (default: PGS_API_KEY)")
    return parser
