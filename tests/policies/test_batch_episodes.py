"""A batch decision may step several episodes (`episode_ids`, one per state): the sub-envs of a
vectorised environment in one request. Each episode takes its steps in the order of `states`, and
its end makes the same update as if its steps had come one decision at a time."""

from __future__ import annotations

import numpy as np
import pytest
from fastapi.testclient import TestClient

from tests.policies.episode_helpers import THETA, Step, expected_theta, make_policy, start, theta_of
from tests.policies.test_episodes import REWARDS, STATES, close


def batch(client: TestClient, policy: str, body: dict[str, object]) -> list[dict[str, object]]:
    r = client.post(f"/v1/policies/{policy}/decisions/batch", json=body)
    assert r.status_code == 201, r.text
    decisions: list[dict[str, object]] = r.json()["decisions"]
    return decisions


def test_one_batch_steps_several_episodes_in_order_and_each_end_makes_its_update(client: TestClient) -> None:
    policy = make_policy(client, trajectories_per_update=2)
    first, second = start(client, policy), start(client, policy)
    states = STATES[:3]
    played: dict[str, list[Step]] = {first: [], second: []}
    for state in states:  # two sub-envs stepping together, and one lone decision beside them
        out = batch(client, policy, {"states": [state, state, state], "episode_ids": [first, second, None]})
        assert [(d["episode_id"], d["step"]) for d in out] == [
            (first, len(played[first])), (second, len(played[second])), (None, None)
        ]  # fmt: skip
        for d, episode in zip(out[:2], (first, second), strict=True):
            heads = d["heads"]
            assert isinstance(heads, list)
            played[episode].append(Step(state, [h["index"] for h in heads]))
    one = client.post(f"/v1/episodes/{first}/end", json={"rewards": REWARDS[:3]}).json()
    assert (one["status"], one["steps"], one["update_version"]) == ("ended", 3, None)  # waits for K = 2
    two = client.post(f"/v1/episodes/{second}/end", json={"rewards": REWARDS[3:6]}).json()
    assert (two["status"], two["steps"], two["update_version"]) == ("applied", 3, 1)
    want = expected_theta(
        np.array(THETA), [(played[first], REWARDS[:3], True, 1.0), (played[second], REWARDS[3:6], True, 1.0)],
        "none",
    )  # fmt: skip
    close(theta_of(client, policy), want)


def test_episode_ids_must_be_one_per_state_of_open_episodes_of_the_policy(client: TestClient) -> None:
    policy, other = make_policy(client), make_policy(client)
    episode, foreign = start(client, policy), start(client, other)
    path = f"/v1/policies/{policy}/decisions/batch"
    before = client.get(f"/v1/episodes/{episode}").json()
    r = client.post(path, json={"states": [STATES[0], STATES[1]], "episode_ids": [episode]})
    assert r.status_code == 422 and "episode_ids has 1 entries for 2 states" in r.json()["detail"]
    r = client.post(path, json={"states": [STATES[0], STATES[1]], "episode_ids": [episode, foreign]})
    assert r.status_code == 404 and foreign in r.json()["detail"]
    r = client.post(path, json={"states": [STATES[0]], "episode_ids": [episode], "record": False})
    assert r.status_code == 422 and r.json()["errors"][0]["loc"] == ["body", "record"]
    assert client.get(f"/v1/episodes/{episode}").json() == before  # nothing joined it
    batch(client, policy, {"states": [STATES[0]], "episode_ids": [episode]})
    assert client.post(f"/v1/episodes/{episode}/end", json={"rewards": [1.0]}).status_code == 200
    r = client.post(path, json={"states": [STATES[0]], "episode_ids": [episode]})
    assert r.status_code == 409, r.text  # an ended episode takes no more steps


@pytest.mark.parametrize("n", [1, 5])
def test_a_batch_without_episode_ids_answers_them_null(client: TestClient, n: int) -> None:
    policy = make_policy(client)
    out = batch(client, policy, {"states": STATES[:n]})
    assert [(d["episode_id"], d["step"]) for d in out] == [(None, None)] * n
