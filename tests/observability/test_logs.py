"""Request ids in a response header and on log lines; JSON logs; a job's lines carry its id."""

from __future__ import annotations

import json
import logging
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx
import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from service.config import Settings
from service.observability import context
from service.observability.logs import ContextFilter
from tests.conftest import Server, WorkerProcess
from tests.waiting import wait_until

JSON_INFO = {"PGS_LOG_FORMAT": "json", "PGS_LOG_LEVEL": "info"}


def test_every_response_carries_a_request_id(settings: Settings) -> None:
    with TestClient(create_app(settings)) as client:
        generated = client.get("/healthz").headers["X-Request-ID"]
        assert re.fullmatch(r"[0-9a-f]{16}", generated)
        assert client.get("/healthz").headers["X-Request-ID"] != generated
        echoed = client.get("/v1/policies", headers={"X-Request-ID": "trace-42.a:b"})
        assert echoed.headers["X-Request-ID"] == "trace-42.a:b"
        for insane in ("x" * 65, "two words", "<script>"):
            replaced = client.get("/healthz", headers={"X-Request-ID": insane}).headers["X-Request-ID"]
            assert re.fullmatch(r"[0-9a-f]{16}", replaced), insane
        problem = client.get("/v1/policies/nope-" + "0" * 8)
        assert problem.status_code == 404 and problem.headers["X-Request-ID"]


def test_the_shared_writer_does_not_carry_one_requests_id(settings: Settings) -> None:
    """The writer serves every request; its own lines must not wear the id of the first one."""
    seen: list[str | None] = []
    with TestClient(create_app(settings)) as client:
        writer = client.app.state.writer  # type: ignore[attr-defined]
        apply = writer.apply

        def spy(ops: Any, sql: Any, rng: Any) -> Any:
            seen.append(context.request_id.get())
            return apply(ops, sql, rng)

        writer.apply = spy
        policy = client.post("/v1/policies", json={"template": "hello_world"}).json()["id"]
        for rid in ("first-request", "second-request"):
            url, headers = f"/v1/policies/{policy}/decisions", {"X-Request-ID": rid}
            r = client.post(url, json={"state": [1]}, headers=headers)
            assert r.status_code == 201
    assert seen == [None, None]


def test_an_unexpected_error_is_answered_and_logged_once_with_its_request_id(settings: Settings) -> None:
    records: list[logging.LogRecord] = []
    handler = logging.Handler()
    handler.emit = records.append  # type: ignore[method-assign]
    handler.addFilter(ContextFilter())
    logging.getLogger().addHandler(handler)
    try:
        with TestClient(create_app(settings)) as client:
            policy = client.post("/v1/policies", json={"template": "hello_world"}).json()["id"]

            async def broken(op: Any) -> Any:
                raise RuntimeError("the disk caught fire")

            client.app.state.writer.submit = broken  # type: ignore[attr-defined]
            r = client.post(
                f"/v1/policies/{policy}/decisions", json={"state": [1]}, headers={"X-Request-ID": "trace-500"}
            )
    finally:
        logging.getLogger().removeHandler(handler)
    assert r.status_code == 500 and r.headers["content-type"] == "application/problem+json"
    assert r.headers["X-Request-ID"] == "trace-500"
    assert "in its log" in r.json()["detail"]
    errors = [rec for rec in records if rec.levelno >= logging.ERROR]
    assert len(errors) == 1, [rec.getMessage() for rec in errors]
    assert errors[0].request_id == "trace-500"  # type: ignore[attr-defined]
    assert errors[0].exc_info is not None and "the disk caught fire" in str(errors[0].exc_info[1])


def _lines(path: Path) -> list[dict[str, Any]]:
    text = path.read_text()
    records = [json.loads(line) for line in text.splitlines() if line.strip()]  # every line is JSON
    assert records, "nothing was logged"
    return records


@pytest.mark.slow
def test_json_logs_of_the_api_and_of_a_job(
    database_url: str, tmp_path: Path, start_worker: Callable[..., WorkerProcess]
) -> None:
    api_log, worker_log = tmp_path / "api.log", tmp_path / "worker.log"
    server = Server(database_url, env=JSON_INFO, args=["--workers", "0"], log=api_log).start()
    try:
        with httpx.Client(base_url=server.url, timeout=10) as client:
            made = client.post(
                "/v1/policies", json={"template": "hello_world"}, headers={"X-Request-ID": "req-1"}
            )
            assert made.status_code == 201
            job = client.post("/v1/jobs", json={"environment": "hello_world", "epochs": 30}).json()
            worker = start_worker(env=JSON_INFO, log=worker_log)
            wait_until(
                lambda: client.get(f"/v1/jobs/{job['id']}").json()["status"] == "succeeded",
                "the job succeeding",
                interval=0.05,
            )
            worker.stop()
    finally:
        server.stop()

    access = [r for r in _lines(api_log) if r["logger"] == "pgs.access" and r.get("request_id") == "req-1"]
    assert len(access) == 1
    line = access[0]
    assert line["method"] == "POST" and line["path"] == "/v1/policies" and line["status"] == 201
    assert line["level"] == "info" and line["duration_ms"] > 0 and "time" in line
    job_lines = [r for r in _lines(worker_log) if r.get("job_id") == job["id"]]
    messages = [r["message"] for r in job_lines]
    assert any(m.startswith("job started: attempt 1, epoch 0 of 30") for m in messages), messages
    assert any(m.startswith("job succeeded: 30 epochs") for m in messages), messages
    assert all(r["logger"] in {"service.task", "service.worker"} for r in job_lines)
