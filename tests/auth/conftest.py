from __future__ import annotations

from collections.abc import Iterator

import pytest
from fastapi.testclient import TestClient

from service.config import Settings
from tests.conftest import SharedApps


@pytest.fixture
def secured(database_url: str, shared_apps: SharedApps) -> Iterator[TestClient]:
    """A client of an app with PGS_AUTH=required (and a small per-key job limit)."""
    settings = Settings(database_url=database_url, auth="required", max_active_jobs_per_key=3)
    with shared_apps.use(settings) as c:
        yield c


def bearer(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


@pytest.fixture
def client_without_auth(database_url: str, shared_apps: SharedApps) -> Iterator[TestClient]:
    with shared_apps.use(Settings(database_url=database_url)) as c:
        yield c
