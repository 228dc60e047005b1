"""Settings, read from `PGS_*` environment variables and validated at start-up.

Every default lives here. A bad value stops the process with a message that names the
variable, instead of failing later on the first request.
"""

from __future__ import annotations

from functools import lru_cache
from typing import Literal

from pydantic import Field, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict


class Settings(BaseSettings):
    """The service's configuration. Field names map to `PGS_<NAME>` variables."""

    model_config = SettingsConfigDict(env_prefix="PGS_", env_file=None, extra="ignore")

    database_url: str = Field(
        "sqlite:///./pgs.db",
        description="SQLAlchemy URL: sqlite:///path.db or postgresql+psycopg://user@host/db.",
    )
    host: str = Field("127.0.0.1", description="Address `pgs serve` listens on.")
    port: int = Field(8000, ge=1, le=65535, description="Port `pgs serve` listens on.")
    max_body_bytes: int = Field(
        1024 * 1024, ge=1024, le=256 * 1024 * 1024, description="Largest accepted request body (413 above)."
    )
    max_parameters: int = Field(1_000_000, ge=1, description="Largest theta a policy may have.")
    max_page_size: int = Field(100, ge=1, le=10_000, description="Largest `limit` of a list request.")
    sqlite_busy_timeout_ms: int = Field(
        30_000, ge=0, description="How long a SQLite writer waits for the lock."
    )
    write_batch_max: int = Field(256, ge=1, description="Most writes committed together by the writer.")
    max_pending_writes: int = Field(
        1024, ge=1, description="Most writes waiting in an API process's writer (503 with Retry-After above)."
    )
    retry_after_seconds: int = Field(
        1, ge=1, le=3600, description="`Retry-After` of a 503 for an overloaded writer or a busy database."
    )
    database_timeout_seconds: float = Field(
        5.0,
        ge=1,
        le=60,
        description="Longest wait for a PostgreSQL connection (to connect, or for a free pooled one); "
        "beyond it the request gets 503 with Retry-After.",
    )
    max_batch: int = Field(
        1024, ge=1, le=100_000, description="Most states of one batch decision request (422 above)."
    )
    idempotency_ttl_hours: float = Field(
        24.0, gt=0, le=24 * 365, description="How long an Idempotency-Key and its answer are kept."
    )
    idempotency_wait_seconds: float = Field(
        10.0,
        gt=0,
        le=600,
        description="How long a retry waits for its key's first request still in flight (then 409); also "
        "an attempt's hold on its key, renewed every third of it while the attempt runs: a retry takes "
        "over only an attempt that stopped renewing (its process died) and wrote nothing.",
    )
    log_level: Literal["debug", "info", "warning", "error"] = "info"
    log_format: Literal["text", "json"] = Field(
        "text", description="`json`: one JSON object per log line, with request and job ids."
    )
    auth: Literal["required", "disabled"] = Field(
        "disabled",
        description="`required`: every /v1 request needs `Authorization: Bearer <key>` (`pgs keys create`). "
        "`disabled`: one user owns everything, and `pgs serve` listens only on loopback.",
    )
    max_active_jobs_per_key: int = Field(
        16, ge=1, description="Most queued or running jobs per API key (429 with Retry-After above)."
    )

    # Training jobs and the queue.
    lease_seconds: float = Field(
        30.0, ge=0.5, le=3600, description="How long a claimed job stays a worker's without a renewal."
    )
    poll_interval: float = Field(0.5, gt=0, le=0.5, description="Seconds an idle worker waits between polls.")
    checkpoint_interval: float = Field(
        1.0, gt=0, le=1.0, description="Most seconds of training between two checkpoints."
    )
    retry_backoff_seconds: float = Field(
        1.0, ge=0, le=3600, description="Delay before the first retry of a failed job; doubles each time."
    )
    retry_backoff_max_seconds: float = Field(300.0, ge=0, description="Longest delay between retries.")
    shutdown_grace_seconds: float = Field(
        5.0, gt=0, le=60, description="How long a worker may take to hand its job back at SIGTERM."
    )
    max_epochs: int = Field(1_000_000, ge=1, description="Most epochs one job may ask for.")
    max_trajectories_per_update: int = Field(4096, ge=1, description="Most trajectories per update of a job.")
    max_episode_steps: int = Field(100_000, ge=1, description="Largest `max_steps` of a Puck World job.")
    max_job_attempts: int = Field(100, ge=1, description="Largest `max_attempts` of a job.")

    # Reward windows (the workers apply policies' default rewards).
    default_reward_interval_seconds: float = Field(
        1.0, gt=0, le=3600, description="How often each worker runs its round of chores (service/chores)."
    )
    default_reward_batch: int = Field(
        500, ge=1, le=100_000, description="Most default rewards one transaction applies."
    )
    decision_retention_days: float = Field(
        30.0, gt=0, le=36_500, description="Closed decisions older than this are deleted by the workers."
    )
    retention_batch: int = Field(
        500, ge=1, le=100_000, description="Most rows (decisions, events, keys) one retention batch deletes."
    )
    episode_timeout_seconds: float = Field(
        3600.0,
        gt=0,
        le=30 * 86_400,
        description="An open episode with no decision (or attached reward) for this long is abandoned by the "
        "workers: no update is made from it.",
    )
    episode_abandon_batch: int = Field(
        500, ge=1, le=100_000, description="Most episodes one abandoning transaction closes."
    )

    # Safe rollout (service/rollout, docs/rollout.md): challengers learn and are scored off the log.
    rollout_batch: int = Field(
        500, ge=1, le=100_000,
        description="Most rewarded decisions one transaction of the challengers' chore reads per challenger.",
    )
    rollout_weight_clip: float = Field(
        10.0, ge=1, le=1e6,
        description="Importance weights pi/mu above this are cut to it, when challengers learn and are "
        "scored (docs/rollout.md says why).",
    )
    rollout_score_every: int = Field(
        50, ge=1, le=1_000_000,
        description="A challenger's scores are recorded over time (GET .../score-history) every this many "
        "scored events ...",
    )
    rollout_score_seconds: float = Field(
        60.0, ge=0, le=30 * 86_400,
        description="... or at the end of a chore's batch with new events, once its last record is this old.",
    )
    rollout_score_points: int = Field(
        500, ge=10, le=100_000,
        description="Past this many records, every second one of a challenger's is deleted (the span kept).",
    )
    rollout_score_retention_days: float = Field(
        90.0, gt=0, le=36_500, description="Score records older than this are deleted by the workers."
    )

    @field_validator("database_url")
    @classmethod
    def _known_database(cls, value: str) -> str:
        if value.startswith("postgresql://"):
            # psycopg 3 is the driver we ship; the bare scheme would make SQLAlchemy look for psycopg2.
            value = "postgresql+psycopg://" + value.removeprefix("postgresql://")
        if not (value.startswith("sqlite:///") or value.startswith("postgresql+psycopg://")):
            raise ValueError(
                "PGS_DATABASE_URL must start with sqlite:/// (a file) or postgresql+psycopg:// "
                f"(PostgreSQL through psycopg 3); got {value!r}"
            )
        if value in ("sqlite://", "sqlite:///:memory:"):
            raise ValueError("an in-memory SQLite database cannot be shared by the API and its workers")
        return value

    @model_validator(mode="after")
    def _lease_outlives_checkpoints(self) -> Settings:
        if self.lease_seconds < 2 * self.checkpoint_interval:
            raise ValueError(
                f"PGS_LEASE_SECONDS ({self.lease_seconds}) must be at least twice PGS_CHECKPOINT_INTERVAL "
                f"({self.checkpoint_interval}), or a healthy worker would lose its lease between checkpoints"
            )
        return self


def server_url(url: str | None) -> str:
    """The service the command-line clients talk to: `--url` if given, else this host and port."""
    if url:
        return url.rstrip("/")
    settings = Settings()
    return f"http://{settings.host}:{settings.port}"


@lru_cache
def get_settings() -> Settings:
    return Settings()
