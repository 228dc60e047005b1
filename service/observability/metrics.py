"""Prometheus metrics, served at `/metrics` by service/health.py.

Two kinds, because they live in different places:

* Counted in the API process: HTTP requests by route template and status, their latency, and
  the decisions, rewards and policy updates committed. With several API processes
  (`pgs serve --api-processes N`), `pgs serve` points PROMETHEUS_MULTIPROC_DIR at a fresh
  directory, so every process writes its counts there and any one of them answers a scrape
  with the sum (prometheus-client's multiprocess mode).
* Read from the database at each scrape: jobs by status, the queue's depth and the age of its
  oldest job, job durations (training time of ended jobs), and each worker's last heartbeat.
  Workers may run on other machines with no HTTP port; the database is what they share, so
  these figures are the same from every API process. service/health.py reads them through
  the queue's repository (service/queue/stats.py), so that this module, which every layer may
  use, depends on none.
"""

from __future__ import annotations

import os
from typing import Any

from prometheus_client import (
    REGISTRY,
    CollectorRegistry,
    Counter,
    Histogram,
    disable_created_metrics,
    multiprocess,
)

# The `_created` series would only double the output; nothing here needs them.
disable_created_metrics()  # type: ignore[no-untyped-call]

LATENCY_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)
JOB_DURATION_BUCKETS = (1.0, 5.0, 15.0, 30.0, 60.0, 120.0, 300.0, 600.0, 1800.0, 3600.0, 7200.0, 21600.0)

REQUESTS = Counter(
    "pgs_http_requests_total", "HTTP requests answered, by method, route template and status.",
    ["method", "route", "status"],
)  # fmt: skip
LATENCY = Histogram(
    "pgs_http_request_duration_seconds", "Time from request to the end of the response, by route template.",
    ["method", "route"], buckets=LATENCY_BUCKETS,
)  # fmt: skip
DECISIONS = Counter("pgs_decisions_total", "Decisions answered (recorded ones once committed).", ["recorded"])
REWARDS = Counter("pgs_rewards_total", "Rewards applied (each one to one decision).")
UPDATES = Counter("pgs_policy_updates_total", "Updates of theta made by rewards (a batch is one update).")
_RECORDED, _DRY_RUN = DECISIONS.labels("true"), DECISIONS.labels("false")


def count_decision(recorded: bool, count: int = 1) -> None:
    (_RECORDED if recorded else _DRY_RUN).inc(count)


REWARD_DELAY = Histogram(
    "pgs_reward_delay_seconds",
    "Time from a decision's activation (its creation, unless deferred) to its client's reward.",
    buckets=(0.01, 0.1, 1.0, 5.0, 15.0, 60.0, 300.0, 900.0, 3600.0, 21600.0, 86400.0),
)


def count_update(rewards: int, delays: list[float] | None = None) -> None:
    """One committed update of theta made of `rewards` client rewards, each `delays[i]` after its decision."""
    REWARDS.inc(rewards)
    UPDATES.inc()
    for seconds in delays or ():
        REWARD_DELAY.observe(max(0.0, seconds))


# HTTP accepts any token as a method; a label per made-up method would let anyone without a key
# grow the series (and, with several API processes, the files they live in) without bound.
KNOWN_METHODS = frozenset({"GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS"})


# The labelled children of each (method, route, status) seen, looked up once: `labels()` takes a
# lock and builds its key on every call, a visible part of a decision's cost. Bounded like the
# labels themselves (known methods, route templates, the statuses the service answers with).
_CHILDREN: dict[tuple[str, str, int], tuple[Any, Any]] = {}


def observe_request(method: str, route: str, status: int, seconds: float) -> None:
    children = _CHILDREN.get((method, route, status))
    if children is None:
        label = method if method in KNOWN_METHODS else "other"
        children = REQUESTS.labels(label, route, str(status)), LATENCY.labels(label, route)
        if label == method:  # made-up methods share "other" without filling this dict
            _CHILDREN[(method, route, status)] = children
    requests, latency = children
    requests.inc()
    latency.observe(seconds)


def process_registry() -> CollectorRegistry:
    """The API processes' counters: this process's, or every process's (multiprocess mode)."""
    if os.environ.get("PROMETHEUS_MULTIPROC_DIR"):
        registry = CollectorRegistry()
        multiprocess.MultiProcessCollector(registry)  # type: ignore[no-untyped-call]
        return registry
    return REGISTRY
