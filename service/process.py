"""What every process of the service does first: read its settings, configure its logging.

Shared by the `pgs` commands and the worker processes a supervisor spawns, so that neither
imports the other (the CLI starts the supervisor; the supervisor's children need this).
"""

from __future__ import annotations

import sys

from pydantic import ValidationError

from service.config import Settings


def load_settings() -> Settings:
    """Settings from the environment, or exit with a message naming each bad variable."""
    try:
        return Settings()
    except ValidationError as exc:
        lines = [f"  PGS_{'_'.join(str(p) for p in e['loc']).upper()}: {e['msg']}" for e in exc.errors()]
        sys.exit("pgs: invalid configuration:\n" + "\n".join(lines))


def configure_logging(settings: Settings) -> None:
    from service.observability.logs import configure

    configure(settings.log_level, settings.log_format)
