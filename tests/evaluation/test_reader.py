"""The evaluation reader's keyset walk: every decision of the window once, in (created_at, id)
order, whatever the chunk size, ties of created_at included, on both databases."""

from __future__ import annotations

from datetime import timedelta

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import create_engine, text

from service.db import make_engine, utcnow
from service.evaluation.inputs import EvaluationInputError
from service.evaluation.reader import LogReader, Window, _index_rows
from tests.evaluation.conftest import write_log


@pytest.mark.parametrize("chunk_rows", [1, 3, 7, 60, 1000])
def test_every_decision_is_read_once_in_order_whatever_the_chunk_size(
    client: TestClient, database_url: str, chunk_rows: int
) -> None:
    policy_id = client.post("/v1/policies", json={"template": "hello_world"}).json()["id"]
    start = utcnow() - timedelta(hours=1)
    # Two logs from the same start: every created_at twice, told apart by the id alone.
    for offset in (0.0, 0.5):
        rows = [
            {"state": [1.0], "actions": [i % 3], "probability": 1 / 3, "reward": i + offset}
            for i in range(30)
        ]
        write_log(database_url, policy_id, rows, start=start)
    engine = create_engine(database_url)
    with engine.connect() as conn:
        expected = [
            float(r)
            for (r,) in conn.execute(
                text("SELECT reward FROM decisions WHERE policy_id = :p ORDER BY created_at, id"),
                {"p": policy_id},
            )
        ]
    engine.dispose()
    assert len(expected) == 60

    reader_engine = make_engine(database_url)
    try:
        later = utcnow() + timedelta(minutes=1)
        reader = LogReader(reader_engine, Window(policy_id, None, later, later), chunk_rows=chunk_rows)
        chunks = list(reader.chunks())
        assert [float(r) for c in chunks for r in c.rewards] == expected
        assert all(len(c.rewards) <= chunk_rows for c in chunks)
        assert reader.count() == 60
        # A second pass reads the same rows again (the estimators' two passes without a spool).
        assert [float(r) for c in reader.chunks() for r in c.rewards] == expected
    finally:
        reader_engine.dispose()


def test_actions_of_every_shape_are_read_and_bad_ones_refused() -> None:
    assert _index_rows(["[3]", "[0]"]).tolist() == [[3], [0]]
    assert _index_rows(["[3,1]", "[2, 0]"]).tolist() == [[3, 1], [2, 0]]  # PostgreSQL's text has spaces
    for bad in (["[1]", "[]"], ["[1]", "[1,2]"], ["[1.5]"], ['["a"]']):
        with pytest.raises(EvaluationInputError):
            _index_rows(bad)


@pytest.mark.parametrize("chunk_rows", [1, 4, 1000])
def test_a_window_with_a_start_reads_each_decision_from_it_once_in_order(
    client: TestClient, database_url: str, chunk_rows: int
) -> None:
    """After the first chunk the keyset alone bounds the start: no decision before `since` is read
    and none after it is missed or read twice."""
    policy_id = client.post("/v1/policies", json={"template": "hello_world"}).json()["id"]
    start = utcnow() - timedelta(hours=1)
    rows = [{"state": [1.0], "actions": [i % 3], "probability": 1 / 3, "reward": float(i)} for i in range(20)]
    write_log(database_url, policy_id, rows, start=start)  # a millisecond apart
    reader_engine = make_engine(database_url)
    try:
        later = utcnow() + timedelta(minutes=1)
        since = start + timedelta(milliseconds=7)
        reader = LogReader(reader_engine, Window(policy_id, since, later, later), chunk_rows=chunk_rows)
        assert [float(r) for c in reader.chunks() for r in c.rewards] == [float(i) for i in range(7, 20)]
        assert reader.count() == 13
    finally:
        reader_engine.dispose()
