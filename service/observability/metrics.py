"""Prometheus metrics at `/metrics`.

Two kinds, because they live in different places:

* Counted in the API process: HTTP requests by route template and status, their latency, and
  the decisions, rewards and policy updates committed. With several API processes
  (`pgs serve --api-processes N`), `pgs serve` points PROMETHEUS_MULTIPROC_DIR at a fresh
  directory, so every process writes its counts there and any one of them answers a scrape
  with the sum (prometheus-client's multiprocess mode).
* Read from the database at each scrape: jobs by status, the queue's depth and the age of its
  oldest job, job durations (training time of ended jobs), and each worker's last heartbeat.
  Workers may run on other machines with no HTTP port; the database is what they share, so
  these figures are the same from every API process.
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from datetime import UTC, datetime
from typing import Any

from fastapi import APIRouter, Request, Response
from prometheus_client import (
    CONTENT_TYPE_LATEST,
    REGISTRY,
    CollectorRegistry,
    Counter,
    Histogram,
    disable_created_metrics,
    generate_latest,
    multiprocess,
)
from prometheus_client.core import GaugeMetricFamily, HistogramMetricFamily, Metric
from prometheus_client.registry import Collector
from sqlalchemy import Engine, text

from service.db import utcnow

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


def count_decision(recorded: bool) -> None:
    (_RECORDED if recorded else _DRY_RUN).inc()


def count_update(rewards: int) -> None:
    """One committed update of theta made of `rewards` rewards."""
    REWARDS.inc(rewards)
    UPDATES.inc()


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


class DatabaseCollector(Collector):
    """The queue's and the workers' figures, read with a handful of aggregate queries."""

    def __init__(self, engine: Engine, *, worker_timeout_seconds: float) -> None:
        self.engine = engine
        self.worker_timeout = worker_timeout_seconds

    def collect(self) -> Iterable[Metric]:
        now = utcnow()
        with self.engine.connect() as conn:
            by_status: dict[str, int] = dict(
                conn.execute(text("SELECT status, count(*) FROM jobs GROUP BY status")).all()
            )
            oldest = conn.execute(text("SELECT min(created_at) FROM jobs WHERE status = 'queued'")).scalar()
            durations = conn.execute(text(_DURATIONS_SQL)).one()
            workers = conn.execute(text("SELECT name, heartbeat_at, current_job_id FROM workers")).all()
            conn.rollback()
        jobs = GaugeMetricFamily("pgs_jobs", "Jobs by status.", labels=["status"])
        for status in ("queued", "running", "succeeded", "failed", "cancelled"):
            jobs.add_metric([status], by_status.get(status, 0))
        yield jobs
        queued = by_status.get("queued", 0)
        yield GaugeMetricFamily("pgs_queue_depth", "Jobs waiting to be claimed.", value=queued)
        age = (now - _aware(oldest)).total_seconds() if oldest is not None else 0.0
        yield GaugeMetricFamily(
            "pgs_queue_oldest_age_seconds", "Age of the oldest queued job (0 when none).", value=max(0.0, age)
        )
        yield _duration_histogram(durations)
        beats = GaugeMetricFamily(
            "pgs_worker_last_heartbeat_timestamp_seconds", "Unix time of each worker's last heartbeat.",
            labels=["worker"],
        )  # fmt: skip
        alive = 0
        for name, beat_at, _job in workers:
            beat = _aware(beat_at)
            beats.add_metric([name], beat.timestamp())
            alive += (now - beat).total_seconds() <= self.worker_timeout
        yield beats
        yield GaugeMetricFamily(
            "pgs_workers_alive", "Workers whose last heartbeat is within one lease.", value=alive
        )


_ENDED = "('succeeded', 'failed', 'cancelled')"
_DURATIONS_SQL = (
    "SELECT "
    + ", ".join(f"sum(CASE WHEN elapsed_seconds <= {b} THEN 1 ELSE 0 END)" for b in JOB_DURATION_BUCKETS)
    + f", count(*), coalesce(sum(elapsed_seconds), 0) FROM jobs WHERE status IN {_ENDED}"
)


def _duration_histogram(row: Any) -> HistogramMetricFamily:
    counts = [int(c or 0) for c in row[: len(JOB_DURATION_BUCKETS)]]
    total, seconds = int(row[-2] or 0), float(row[-1] or 0.0)
    buckets = [(repr(b), c) for b, c in zip(JOB_DURATION_BUCKETS, counts, strict=True)] + [("+Inf", total)]
    return HistogramMetricFamily(
        "pgs_job_duration_seconds", "Training time of ended jobs.", buckets=buckets, sum_value=seconds
    )


def _aware(value: Any) -> Any:
    """SQLite hands back naive datetimes (or strings through a text() query); both are UTC."""
    if isinstance(value, str):
        value = datetime.fromisoformat(value)
    return value.replace(tzinfo=UTC) if value.tzinfo is None else value


def _process_registry() -> CollectorRegistry:
    if os.environ.get("PROMETHEUS_MULTIPROC_DIR"):
        registry = CollectorRegistry()
        multiprocess.MultiProcessCollector(registry)  # type: ignore[no-untyped-call]
        return registry
    return REGISTRY


router = APIRouter(tags=["health"])


@router.get(
    "/metrics",
    summary="Prometheus metrics",
    response_class=Response,
    responses={200: {"content": {CONTENT_TYPE_LATEST: {}}, "description": "Prometheus text format"}},
)
def metrics(request: Request) -> Response:
    """Requests, decisions, rewards and updates of the API processes; jobs, the queue and the
    workers' heartbeats from the database. Not behind an API key, like `/healthz`: expose it only
    where the scraper runs."""
    settings = request.app.state.settings
    database = CollectorRegistry(auto_describe=False)
    collector = DatabaseCollector(request.app.state.engine, worker_timeout_seconds=settings.lease_seconds)
    database.register(collector)
    body = generate_latest(_process_registry()) + generate_latest(database)
    return Response(body, media_type=CONTENT_TYPE_LATEST)
