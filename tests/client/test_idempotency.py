"""Retries with idempotency keys against a real server, through a proxy that drops the connection
after the server answered: the write was applied, the client saw no answer, and its retry (the same
Idempotency-Key) gets the first answer replayed instead of applying it twice."""

from __future__ import annotations

import contextlib
import socket
import threading
from collections.abc import Iterator

import httpx
import pytest

import pgs_client as pc
from pgs_client import Client
from tests.client.conftest import QUICK, Live

pytestmark = pytest.mark.slow  # a real server


class DroppingProxy:
    """127.0.0.1 TCP proxy to `upstream`; the first `drops` answers are swallowed and the
    connection closed, as a network that fails between the server's commit and the client."""

    def __init__(self, upstream: int, drops: int) -> None:
        self.upstream, self.drops = upstream, drops
        self.listener = socket.create_server(("127.0.0.1", 0))
        self.port = self.listener.getsockname()[1]
        self.lock = threading.Lock()
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        while True:
            try:
                client, _ = self.listener.accept()
            except OSError:
                return
            upstream = socket.create_connection(("127.0.0.1", self.upstream))
            threading.Thread(target=self._pump, args=(client, upstream, False), daemon=True).start()
            threading.Thread(target=self._pump, args=(upstream, client, True), daemon=True).start()

    def _pump(self, source: socket.socket, sink: socket.socket, answers: bool) -> None:
        try:
            while data := source.recv(65536):
                if answers:
                    with self.lock:
                        drop = self.drops > 0
                        self.drops -= drop
                    if drop:  # the server answered (so it committed): the client never hears it
                        break
                sink.sendall(data)
        except OSError:
            pass
        for s in (source, sink):
            # shutdown first: a close() alone, while the other pump is blocked in recv() on the same
            # socket, sends nothing, and the client would only notice at its own timeout (30 s).
            with contextlib.suppress(OSError):
                s.shutdown(socket.SHUT_RDWR)
            s.close()

    def close(self) -> None:
        self.listener.close()


@pytest.fixture
def proxy(live: Live) -> Iterator[DroppingProxy]:
    proxy = DroppingProxy(live.server.port, drops=0)
    yield proxy
    proxy.close()


def through(proxy: DroppingProxy, live: Live, retry: pc.Retry = QUICK) -> tuple[Client, list[httpx.Response]]:
    answers: list[httpx.Response] = []
    http = httpx.Client(event_hooks={"response": [answers.append]}, timeout=30)
    url = f"http://127.0.0.1:{proxy.port}"
    return Client(url, api_key=live.api_key, retry=retry, http_client=http), answers


def test_a_reward_whose_answer_was_lost_is_applied_once_and_answered_on_retry(
    live: Live, proxy: DroppingProxy
) -> None:
    pgs, answers = through(proxy, live)
    policy = pgs.create_policy({"template": "hello_world"})
    decision = pgs.create_decision(policy.id, {"state": [1.0]})
    assert decision.id is not None
    proxy.drops = 1
    reward = pgs.reward_decision(decision.id, {"reward": 1.0})  # first try applied, its answer dropped
    assert reward.policy_version == 1
    assert answers[-1].headers.get("idempotent-replayed") == "true"
    assert pgs.get_policy(policy.id).version == 1  # one update, not two
    # Without the key's replay, the same retry would have been refused as a second reward:
    with pytest.raises(pc.Conflict, match="already rewarded"):
        pgs.reward_decision(decision.id, {"reward": 1.0})


def test_a_decision_whose_answer_was_lost_is_recorded_once(live: Live, proxy: DroppingProxy) -> None:
    pgs, answers = through(proxy, live)
    policy = pgs.create_policy({"template": "hello_world"})
    proxy.drops = 1
    decision = pgs.create_decision(policy.id, {"state": [1.0]})
    assert answers[-1].headers.get("idempotent-replayed") == "true"
    assert pgs.reward_history(policy.id).decisions == 1
    batch = pgs.create_decisions(policy.id, {"states": [[1.0]] * 3})
    assert pgs.reward_history(policy.id).decisions == 4 and decision.id not in [d.id for d in batch.decisions]


def test_without_retries_the_lost_answer_is_a_connection_failure(live: Live, proxy: DroppingProxy) -> None:
    pgs, _ = through(proxy, live, pc.Retry(attempts=1))
    policy = pgs.create_policy({"template": "hello_world"})
    proxy.drops = 1
    with pytest.raises(pc.ConnectionFailed):
        pgs.create_decision(policy.id, {"state": [1.0]}, idempotency_key="step-1")
    # The caller retries by hand with the same key: the decision made then is the answer.
    again = pgs.create_decision(policy.id, {"state": [1.0]}, idempotency_key="step-1")
    assert pgs.reward_history(policy.id).decisions == 1 and again.id is not None
    with pytest.raises(pc.UnprocessableContent):  # the same key with another body
        pgs.create_decision(policy.id, {"state": [0.5]}, idempotency_key="step-1")
