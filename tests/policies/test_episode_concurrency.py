"""Episodes under concurrency, through a real server: two ends of one episode race and one wins;
many episodes of a K-episode policy end at once and each update takes K of them exactly once;
the workers abandon idle episodes on their own."""

from __future__ import annotations

import threading
from collections import Counter
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

import httpx
import pytest

from tests.conftest import Server, WorkerProcess
from tests.waiting import wait_until

pytestmark = pytest.mark.slow  # real servers and workers

POLICY = {
    "name": "race",
    "features": 2,
    "heads": [{"name": "h", "actions": ["a", "b", "c"]}],
    "init": {"seed": 1},
}


def episode_with_steps(c: httpx.Client, policy: str, steps: int) -> str:
    episode: str = c.post(f"/v1/policies/{policy}/episodes", json={}).json()["id"]
    for t in range(steps):
        r = c.post(f"/v1/policies/{policy}/decisions", json={"state": [t, 1], "episode_id": episode})
        assert r.status_code == 201, r.text
    return episode


def test_two_ends_of_one_episode_race_and_one_wins(server: Server) -> None:
    with httpx.Client(base_url=server.url, timeout=30) as c:
        policy = c.post("/v1/policies", json=POLICY).json()["id"]
        episodes = [episode_with_steps(c, policy, 3) for _ in range(10)]
    for episode in episodes:
        barrier = threading.Barrier(2)

        def end(episode: str = episode, barrier: threading.Barrier = barrier) -> int:
            with httpx.Client(base_url=server.url, timeout=30) as c:
                barrier.wait()
                return c.post(f"/v1/episodes/{episode}/end", json={"rewards": [1, 0, 1]}).status_code

        with ThreadPoolExecutor(2) as pool:
            assert sorted(pool.map(lambda _: end(), range(2))) == [200, 409]
    with httpx.Client(base_url=server.url, timeout=30) as c:
        assert c.get(f"/v1/policies/{policy}").json()["version"] == 10  # one update per episode
        assert c.get(f"/v1/policies/{policy}/rewards", params={"window": 100}).json()["count"] == 30


def test_episodes_ending_at_once_make_each_update_from_k_of_them_exactly_once(server: Server) -> None:
    k, n = 3, 24
    with httpx.Client(base_url=server.url, timeout=30) as c:
        policy = c.post("/v1/policies", json={**POLICY, "trajectories_per_update": k}).json()["id"]
        episodes = [episode_with_steps(c, policy, 2) for _ in range(n)]
    barrier = threading.Barrier(8)

    def end_all(chunk: list[str]) -> list[int]:
        with httpx.Client(base_url=server.url, timeout=30) as c:
            barrier.wait()
            return [c.post(f"/v1/episodes/{e}/end", json={"rewards": [1, -1]}).status_code for e in chunk]

    with ThreadPoolExecutor(8) as pool:
        statuses = [s for chunk in pool.map(end_all, [episodes[i::8] for i in range(8)]) for s in chunk]
    assert statuses == [200] * n
    with httpx.Client(base_url=server.url, timeout=30) as c:
        seen = [c.get(f"/v1/episodes/{e}").json() for e in episodes]
        assert c.get(f"/v1/policies/{policy}").json()["version"] == n // k
        assert Counter(e["status"] for e in seen) == {"applied": n}
        assert sorted(Counter(e["update_version"] for e in seen).values()) == [k] * (n // k)


def test_a_worker_abandons_an_idle_episode_on_its_own(
    server: Server, start_worker: Callable[..., WorkerProcess]
) -> None:
    with httpx.Client(base_url=server.url, timeout=30) as c:
        policy = c.post("/v1/policies", json=POLICY).json()["id"]
        idle = episode_with_steps(c, policy, 2)
        start_worker(env={"PGS_EPISODE_TIMEOUT_SECONDS": "0.5", "PGS_DEFAULT_REWARD_INTERVAL_SECONDS": "0.1"})
        wait_until(
            lambda: c.get(f"/v1/episodes/{idle}").json()["status"] == "abandoned",
            "the worker abandoning the idle episode",
            interval=0.1,
        )
        assert c.get(f"/v1/policies/{policy}").json()["abandoned_episodes"] == 1
        assert c.post(f"/v1/episodes/{idle}/end", json={"rewards": [1, 1]}).status_code == 409
