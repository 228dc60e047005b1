"""An episode's life: bad ends change nothing, an episode ends once, decisions join only open ones,
its steps get no default reward, idle episodes are abandoned (and their decisions closed), and retention
keeps what an update still needs."""

from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor
from datetime import timedelta
from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import create_engine, text

from service.app import create_app
from service.chores.runner import once
from service.config import Settings
from service.db import make_engine, utcnow
from service.policies.abandonment import abandon_idle_episodes
from service.policies.defaults import apply_due_defaults
from service.policies.retention import prune_closed_decisions
from tests.policies.conftest import set_decision_times, snapshot
from tests.policies.episode_helpers import make_policy, play, start

STATES = [[0.5, -1.0], [1.5, 0.25], [-0.75, 2.0]]
JSON = {"content-type": "application/json"}


def idle_for(database_url: str, seconds: float, episode: str | None = None) -> None:
    """The episodes' (or one's) last activity was `seconds` ago."""
    engine = create_engine(database_url)
    at = utcnow() - timedelta(seconds=seconds)
    param = at.strftime("%Y-%m-%d %H:%M:%S.%f") if engine.dialect.name == "sqlite" else at
    where, args = ("WHERE id = :id", {"id": episode}) if episode else ("", {})
    with engine.begin() as conn:
        conn.execute(text(f"UPDATE episodes SET last_activity_at = :t {where}"), {"t": param, **args})
    engine.dispose()


BAD_ENDS: dict[str, tuple[dict[str, Any] | bytes, str]] = {
    "too few rewards": ({"rewards": [1.0, 2.0]}, "takes 3 rewards"),
    "too many rewards": ({"rewards": [1.0, 2.0, 3.0, 4.0]}, "takes 3 rewards"),
    "no rewards at all": ({}, "have no reward"),
    "NaN": (b'{"rewards": [1.0, NaN, 0.0]}', "rewards"),
    "Infinity": (b'{"rewards": [1.0, Infinity, 0.0]}', "rewards"),
    "an overflowing number": (b'{"rewards": [1.0, 1e400, 0.0]}', "rewards"),
    "above 1e6": ({"rewards": [1.0, 2e6, 0.0]}, "rewards"),
    "a string": ({"rewards": [1.0, "x", 0.0]}, "rewards"),
    "a bad gamma": ({"rewards": [1.0, 1.0, 0.0], "gamma": 1.5}, "gamma"),
    "a bad baseline": ({"rewards": [1.0, 1.0, 0.0], "episode_baseline": "median"}, "episode_baseline"),
}


@pytest.mark.parametrize("case", list(BAD_ENDS))
def test_a_bad_end_gets_422_changes_nothing_and_the_episode_can_still_end(
    case: str, client: TestClient, database_url: str
) -> None:
    policy = make_policy(client)
    episode = start(client, policy)
    play(client, policy, episode, STATES)
    before = snapshot(database_url)
    body, words = BAD_ENDS[case]
    if isinstance(body, bytes):
        r = client.post(f"/v1/episodes/{episode}/end", content=body, headers=JSON)
    else:
        r = client.post(f"/v1/episodes/{episode}/end", json=body)
    assert r.status_code == 422 and r.headers["content-type"] == "application/problem+json", r.text
    assert words in r.text
    assert snapshot(database_url) == before
    good = client.post(f"/v1/episodes/{episode}/end", json={"rewards": [1.0, 0.0, -1.0]})
    assert good.status_code == 200 and good.json()["status"] == "applied"


def test_a_diverging_update_gets_422_and_changes_nothing(client: TestClient, database_url: str) -> None:
    # phi = 1e300 keeps z finite (theta is 0), but alpha * R * grad pr_a = 1e6 * 1e6 * 1e299 overflows.
    zeros = [[0.0] * 5 for _ in range(3)]
    policy = make_policy(client, learning_rate=1e6, reward_to_go=False, theta=zeros)
    episode = start(client, policy)
    play(client, policy, episode, [[1e300, 0.0], [0.0, 1e300]])
    before = snapshot(database_url)
    r = client.post(f"/v1/episodes/{episode}/end", json={"rewards": [1e6, 1e6]})
    assert r.status_code == 422 and "non-finite" in r.json()["detail"], r.text
    assert snapshot(database_url) == before
    assert client.get(f"/v1/episodes/{episode}").json()["status"] == "open"


def test_an_episode_ends_once(client: TestClient, database_url: str) -> None:
    policy = make_policy(client)
    episode = start(client, policy)
    play(client, policy, episode, STATES)
    assert client.post(f"/v1/episodes/{episode}/end", json={"rewards": [1, 2, 3]}).status_code == 200
    before = snapshot(database_url)
    again = client.post(f"/v1/episodes/{episode}/end", json={"rewards": [1, 2, 3]})
    assert again.status_code == 409 and "ends once" in again.json()["detail"]
    late = client.post(f"/v1/policies/{policy}/decisions", json={"state": STATES[0], "episode_id": episode})
    assert late.status_code == 409
    assert snapshot(database_url) == before
    assert client.post("/v1/episodes/nope/end", json={"rewards": [1]}).status_code == 404
    assert client.get("/v1/episodes/nope").status_code == 404


def test_decisions_join_only_their_policys_open_episodes_and_only_when_recorded(client: TestClient) -> None:
    policy, other = make_policy(client), make_policy(client)
    episode = start(client, policy)
    url = f"/v1/policies/{other}/decisions"
    wrong = client.post(url, json={"state": STATES[0], "episode_id": episode})
    assert wrong.status_code == 404 and f"no episode {episode} of policy {other}" in wrong.json()["detail"]
    dry = client.post(
        f"/v1/policies/{policy}/decisions", json={"state": STATES[0], "episode_id": episode, "record": False}
    )
    assert dry.status_code == 422 and "dry run" in dry.json()["detail"]
    empty = client.post(f"/v1/episodes/{episode}/end", json={"rewards": []})
    assert empty.status_code == 422 and "no decisions" in empty.json()["detail"]
    play(client, policy, episode, STATES)  # the steps are 0, 1, 2 (play checks)
    assert client.get(f"/v1/episodes/{episode}").json()["steps"] == 3
    greedy = client.post(
        f"/v1/policies/{policy}/decisions", json={"state": STATES[0], "episode_id": episode, "mode": "greedy"}
    )
    assert greedy.json()["step"] == 3


def test_an_episodes_steps_get_no_reward_window_and_cannot_be_activated(
    client: TestClient, database_url: str
) -> None:
    policy = make_policy(client, reward_wait_seconds=60, default_reward=-1.0)
    episode = start(client, policy)
    _, ids = play(client, policy, episode, STATES)
    lone = client.post(f"/v1/policies/{policy}/decisions", json={"state": STATES[0]}).json()["id"]
    set_decision_times(database_url, "created_at", utcnow() - timedelta(hours=1))
    engine = make_engine(database_url)
    assert (
        once(engine, apply_due_defaults, 100) == 0
    )  # nothing active is due yet: close the lone one's window
    set_decision_times(
        database_url, "activated_at", utcnow() - timedelta(hours=1), where="activated_at IS NOT NULL"
    )
    assert once(engine, apply_due_defaults, 100) == 1  # the lone decision only
    engine.dispose()
    r = client.post(f"/v1/decisions/{ids[0]}/activate")
    assert r.status_code == 409 and "no reward window" in r.json()["detail"]
    assert (
        client.post(f"/v1/decisions/{lone}/reward", json={"reward": 1}).status_code == 409
    )  # its default came
    assert (
        client.post(f"/v1/episodes/{episode}/end", json={"rewards": [1, 1, 1]}).json()["status"] == "applied"
    )


def test_an_idle_episode_is_abandoned_with_no_update_and_its_decisions_closed(
    client: TestClient, database_url: str
) -> None:
    policy = make_policy(client)
    idle, busy = start(client, policy), start(client, policy)
    _, idle_ids = play(client, policy, idle, STATES)
    client.post(f"/v1/decisions/{idle_ids[0]}/reward", json={"reward": 1.0}).raise_for_status()  # attached
    play(client, policy, busy, STATES[:1])
    engine = make_engine(database_url)
    assert once(engine, abandon_idle_episodes, 10, timeout_seconds=60) == 0  # both were active just now
    idle_for(database_url, 120, idle)
    assert once(engine, abandon_idle_episodes, 10, timeout_seconds=60) == 1
    assert once(engine, abandon_idle_episodes, 10, timeout_seconds=60) == 0  # once
    seen = client.get(f"/v1/episodes/{idle}").json()
    assert seen["status"] == "abandoned" and seen["ended_at"] is not None and seen["update_version"] is None
    assert client.get(f"/v1/episodes/{busy}").json()["status"] == "open"
    p = client.get(f"/v1/policies/{policy}").json()
    assert (p["abandoned_episodes"], p["version"]) == (1, 0)
    # it takes nothing more: no end, no decision, no reward (each 409 says why)
    for r in (
        client.post(f"/v1/episodes/{idle}/end", json={"rewards": [1, 1, 1]}),
        client.post(f"/v1/policies/{policy}/decisions", json={"state": STATES[0], "episode_id": idle}),
        client.post(f"/v1/decisions/{idle_ids[1]}/reward", json={"reward": 1.0}),
    ):
        assert r.status_code == 409 and "abandoned" in r.json()["detail"], r.text
    # retention deletes its decisions like closed ones; the open episode's stay, however old
    set_decision_times(database_url, "created_at", utcnow() - timedelta(days=400))
    assert once(engine, prune_closed_decisions, 100, retention_days=30) == 3
    engine.dispose()
    assert client.post(f"/v1/episodes/{busy}/end", json={"rewards": [0.5]}).json()["status"] == "applied"


def test_an_ended_episode_waiting_for_k_keeps_its_steps_through_retention(
    client: TestClient, database_url: str
) -> None:
    policy = make_policy(client, trajectories_per_update=2)
    first, second = start(client, policy), start(client, policy)
    play(client, policy, first, STATES)
    client.post(f"/v1/episodes/{first}/end", json={"rewards": [1, 0, 1]}).raise_for_status()
    set_decision_times(database_url, "created_at", utcnow() - timedelta(days=400))
    engine = make_engine(database_url)
    assert once(engine, prune_closed_decisions, 100, retention_days=30) == 0
    play(client, policy, second, STATES[:1])
    assert client.post(f"/v1/episodes/{second}/end", json={"rewards": [1]}).json()["update_version"] == 1
    set_decision_times(database_url, "created_at", utcnow() - timedelta(days=400))
    assert once(engine, prune_closed_decisions, 100, retention_days=30) == 4  # applied: closed now
    engine.dispose()
    history = client.get(f"/v1/policies/{policy}/rewards").json()
    assert (history["count"], history["decisions"]) == (4, 4)  # the reward log keeps them


def test_two_api_processes_ending_one_episode_at_once_one_wins(
    settings: Settings, client: TestClient
) -> None:
    """Two apps on one database (two writers, two connections: the database's locks decide)."""
    policy = make_policy(client)
    episodes = [start(client, policy) for _ in range(6)]
    for episode in episodes:
        play(client, policy, episode, STATES[:2])
    with TestClient(create_app(settings)) as other:
        for episode in episodes:
            barrier = threading.Barrier(2)

            def end(c: TestClient, episode: str = episode, barrier: threading.Barrier = barrier) -> int:
                barrier.wait()
                return c.post(f"/v1/episodes/{episode}/end", json={"rewards": [1.0, -0.5]}).status_code

            with ThreadPoolExecutor(2) as pool:
                assert sorted(pool.map(end, [client, other])) == [200, 409]
    p = client.get(f"/v1/policies/{policy}").json()
    assert p["version"] == 6
    assert client.get(f"/v1/policies/{policy}/rewards").json()["count"] == 12
