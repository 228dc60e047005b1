"""Graceful shutdown of the API: at SIGTERM it stops accepting, finishes the requests in flight
(their writes committed), then exits 0."""

from __future__ import annotations

import json
import signal
import socket
import time
from collections.abc import Callable
from pathlib import Path

import httpx
import pytest
from sqlalchemy import create_engine, text

from tests.conftest import Server

pytestmark = pytest.mark.slow  # a real server, signalled

ESTABLISHED, LISTEN = "01", "0A"


def _tcp_sockets(port: int) -> list[tuple[str, int, int]]:
    """The kernel's IPv4 TCP sockets on 127.0.0.1:`port`: (state, remote port, bytes received
    and not yet read by the process that owns the socket), from /proc/net/tcp."""
    local = f"0100007F:{port:04X}"
    found = []
    for line in Path("/proc/net/tcp").read_text().splitlines()[1:]:
        fields = line.split()
        if fields[1] == local:
            remote_port = int(fields[2].split(":")[1], 16)
            found.append((fields[3], remote_port, int(fields[4].split(":")[1], 16)))
    return found


def _wait(condition: Callable[[], bool], what: str, timeout: float = 10) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, f"{what}: not after {timeout} s"
        time.sleep(0.01)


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
        client_port = conn.getsockname()[1]
        # The server has accepted the connection and read its headers (so uvicorn counts the
        # request as in flight) once nothing we sent is left unread in its socket.
        _wait(
            lambda: (ESTABLISHED, client_port, 0) in _tcp_sockets(server.port),
            "the server reading the request's headers",
        )
        assert server.proc is not None
        server.proc.send_signal(signal.SIGTERM)
        _wait(
            lambda: all(state != LISTEN for state, _, _ in _tcp_sockets(server.port)),
            "the server closing its listening socket at SIGTERM",
        )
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
