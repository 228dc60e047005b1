from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import create_engine, text

from service.app import create_app
from service.config import Settings
from service.models import Base


@pytest.fixture
def client(settings: Settings) -> Iterator[TestClient]:
    with TestClient(create_app(settings)) as c:
        yield c


def snapshot(database_url: str) -> dict[str, list[tuple[Any, ...]]]:
    """Every row of every table, to prove that a refused request changed nothing."""
    engine = create_engine(database_url)
    with engine.connect() as conn:
        out = {
            t.name: sorted(tuple(map(repr, r)) for r in conn.execute(text(f'SELECT * FROM "{t.name}"')))
            for t in Base.metadata.sorted_tables
        }
    engine.dispose()
    return out
