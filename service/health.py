"""The operator's endpoints: liveness and readiness probes, and Prometheus metrics.

`/metrics` joins the API processes' counters (service/observability/metrics.py) and the figures of
the queue (service/queue/stats.py), the training jobs and the rewards, read from the database at
each scrape. It reads every feature's figures, so it is composition code beside app.py, its only
importer (not in service/api, which imports nothing above core).
"""

from __future__ import annotations

from collections.abc import Iterable

from fastapi import APIRouter, Request, Response
from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, generate_latest
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, HistogramMetricFamily, Metric
from prometheus_client.registry import Collector
from pydantic import BaseModel
from sqlalchemy import Engine, text

from service.db import utcnow
from service.errors import Unavailable
from service.jobs.repository import Durations, durations
from service.migrate import current_revision, head_revision
from service.observability.metrics import JOB_DURATION_BUCKETS, process_registry
from service.policies.repository import reward_counts
from service.queue.models import JobStatus
from service.queue.stats import read_stats
from service.rollout.log import event_counts

router = APIRouter(tags=["health"])


class Health(BaseModel):
    status: str


class Ready(BaseModel):
    status: str
    database: str
    schema_revision: str | None


@router.get("/healthz", response_model=Health, summary="Liveness: the process answers")
def healthz() -> Health:
    return Health(status="ok")


@router.get(
    "/readyz",
    response_model=Ready,
    summary="Readiness: database reachable, schema at head",
    responses={503: {"description": "Not ready; the detail says why"}},
)
def readyz(request: Request) -> Ready:
    engine = request.app.state.engine
    retry_after = {"Retry-After": str(request.app.state.settings.retry_after_seconds)}
    try:
        with engine.connect() as conn:
            conn.execute(text("SELECT 1"))
        revision = current_revision(engine)
    except Exception as exc:
        # Bounded by PGS_DATABASE_TIMEOUT_SECONDS (service.db.make_engine): a probe never hangs.
        raise Unavailable(
            f"The database is not reachable: {type(exc).__name__}", headers=retry_after
        ) from exc
    head = head_revision(request.app.state.settings.database_url)
    if revision != head:
        raise Unavailable(f"The schema is at {revision}, not at {head}; run `pgs migrate`.")
    return Ready(status="ready", database=engine.dialect.name, schema_revision=revision)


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
    body = generate_latest(process_registry()) + generate_latest(database)
    return Response(body, media_type=CONTENT_TYPE_LATEST)


class DatabaseCollector(Collector):
    """The queue's and the workers' figures, read through the queue's repository (service/queue/stats.py)."""

    def __init__(self, engine: Engine, *, worker_timeout_seconds: float) -> None:
        self.engine = engine
        self.worker_timeout = worker_timeout_seconds

    def collect(self) -> Iterable[Metric]:
        now = utcnow()
        with self.engine.connect() as conn:
            stats = read_stats(conn)
            training = durations(conn, JOB_DURATION_BUCKETS)
            client, default = reward_counts(conn)
            rollout = event_counts(conn)
            conn.rollback()
        by_status = stats.jobs_by_status
        jobs = GaugeMetricFamily("pgs_jobs", "Jobs by status.", labels=["status"])
        for status in JobStatus:
            jobs.add_metric([status.value], by_status.get(status.value, 0))
        yield jobs
        queued = by_status.get(JobStatus.QUEUED.value, 0)
        yield GaugeMetricFamily("pgs_queue_depth", "Jobs waiting to be claimed.", value=queued)
        oldest = stats.oldest_queued_at
        age = (now - oldest).total_seconds() if oldest is not None else 0.0
        yield GaugeMetricFamily(
            "pgs_queue_oldest_age_seconds", "Age of the oldest queued job (0 when none).", value=max(0.0, age)
        )
        yield _duration_histogram(training)
        beats = GaugeMetricFamily(
            "pgs_worker_last_heartbeat_timestamp_seconds", "Unix time of each worker's last heartbeat.",
            labels=["worker"],
        )  # fmt: skip
        alive = 0
        for worker in stats.workers:
            beats.add_metric([worker.name], worker.heartbeat_at.timestamp())
            alive += (now - worker.heartbeat_at).total_seconds() <= self.worker_timeout
        yield beats
        yield GaugeMetricFamily(
            "pgs_workers_alive", "Workers whose last heartbeat is within one lease.", value=alive
        )
        by_source = CounterMetricFamily(
            "pgs_rewards_by_source", "Rewards applied, by clients and by default (workers), all processes.",
            labels=["source"],
        )  # fmt: skip
        by_source.add_metric(["client"], client)
        by_source.add_metric(["default"], default)
        yield by_source
        events = CounterMetricFamily(
            "pgs_rollout_events", "Promotions and rollbacks (docs/rollout.md), by kind and trigger.",
            labels=["kind", "trigger"],
        )  # fmt: skip
        for (kind, trigger), n in sorted(rollout.items()):
            events.add_metric([kind, trigger], n)
        yield events
        share = default / (client + default) if client + default else 0.0
        yield GaugeMetricFamily(
            "pgs_default_reward_share", "Share of all rewards that were default rewards.", value=share
        )


def _duration_histogram(training: Durations) -> HistogramMetricFamily:
    buckets = [(repr(b), c) for b, c in zip(JOB_DURATION_BUCKETS, training.at_most, strict=True)]
    return HistogramMetricFamily(
        "pgs_job_duration_seconds",
        "Training time of ended training jobs.",
        buckets=[*buckets, ("+Inf", training.count)],
        sum_value=training.total_seconds,
    )
