"""Settings, read from `PGS_*` environment variables and validated at start-up.

Every default lives here. A bad value stops the process with a message that names the
variable, instead of failing later on the first request.
"""

from __future__ import annotations

from functools import lru_cache
from typing import Literal

from pydantic import Field, field_validator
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
    max_reward_magnitude: float = Field(1e6, gt=0, description="Rewards outside +-this are refused.")
    max_batch_rewards: int = Field(10_000, ge=1, description="Most rewards in one batch request.")
    max_page_size: int = Field(100, ge=1, le=10_000, description="Largest `limit` of a list request.")
    sqlite_busy_timeout_ms: int = Field(
        30_000, ge=0, description="How long a SQLite writer waits for the lock."
    )
    write_batch_max: int = Field(256, ge=1, description="Most writes committed together by the writer.")
    log_level: Literal["debug", "info", "warning", "error"] = "info"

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

    @property
    def is_sqlite(self) -> bool:
        return self.database_url.startswith("sqlite")


@lru_cache
def get_settings() -> Settings:
    return Settings()
