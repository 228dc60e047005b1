"""Graceful shutdown of the API: at SIGTERM it stops accepting, finishes the requests in flight
(their writes committed), then exits 0."""

from __future__ import annotations

import json
import signal
import socket
import time

import httpx
import pytest
from sqlalchemy import create_engine, text

from tests.conftest import Server


def test_sigterm_lets_a_request_in_flight_finish_then_exits(database_url: str) -> None:
    server = Server(database_url, args=["--workers", "0"]).start()
    try:
        policy = httpx.post(f"{server.url}/v1/policies", json={"template": "hello_world"}).json()["id"]
        body = json.dumps({"state": [1.0]}).encode()
        conn = socket.create_connection(("127.0.0.1", server.port), timeout=15)
        head = (
            f"POST /v1/policies/{policy}/decisions HTTP/1.1\r\nHost: 127.0.0.1\r\n"
            f"Content-Type: application/json\r\nContent-Length: {len(body)}\r\n\r\n"
        )
        conn.sendall(head.encode() + body[:5])  # the request is in flight: half its body sent
        time.sleep(0.3)
        assert server.proc is not None
        server.proc.send_signal(signal.SIGTERM)
        time.sleep(0.7)
        assert server.proc.poll() is None, "the server exited with a request in flight"
        with pytest.raises(OSError):  # no new connections once shutting down
            socket.create_connection(("127.0.0.1", server.port), timeout=2).close()
        conn.sendall(body[5:])
        response = b""
        while b"\r\n\r\n" not in response or not response.rstrip().endswith(b"}"):
            chunk = conn.recv(65536)
            if not chunk:
                break
            response += chunk
        conn.close()
        assert response.startswith(b"HTTP/1.1 201"), response[:200]
        decision = json.loads(response.split(b"\r\n\r\n", 1)[1])
        assert server.proc.wait(15) == 0
    finally:
        server.stop()
    engine = create_engine(database_url)
    with engine.connect() as db:
        stored = db.execute(
            text("SELECT policy_id FROM decisions WHERE id = :id"), {"id": decision["id"]}
        ).all()
    engine.dispose()
    assert [r[0] for r in stored] == [policy]  # committed before the answer, and the answer came
