"""Episode updates over HTTP against a direct computation in the test (tests/policies/episode_helpers.py):
returns to go or not, gamma, the three baselines, K episodes averaged, two heads, masks and floors,
both objectives, and both of the service's paths (plain Python for a few steps, numpy for more)."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from tests.policies.episode_helpers import THETA, expected_theta, make_policy, play, start, theta_of

RNG = np.random.default_rng(5)
STATES = RNG.uniform(-2, 2, size=(40, 2)).round(3).tolist()
REWARDS = RNG.uniform(-1, 1, size=40).round(3).tolist()
OPTIONS = [  # (reward_to_go, gamma, baseline)
    (True, 1.0, "none"),  # the policy's defaults
    (True, 0.9, "mean"),
    (True, 0.5, "normalize"),
    (False, 1.0, "none"),  # the article's rule: each step weighed by its own reward
    (False, 1.0, "mean"),
    (False, 0.3, "normalize"),  # gamma has no effect without returns to go
]
TOLERANCE = {"rtol": 1e-6, "atol": 1e-8}


def close(actual: np.ndarray, expected: np.ndarray) -> None:
    assert not np.allclose(expected, THETA)  # the update did something
    np.testing.assert_allclose(actual, expected, **TOLERANCE)


@pytest.mark.parametrize("options", OPTIONS, ids=lambda o: f"to_go={o[0]}-gamma={o[1]}-{o[2]}")
@pytest.mark.parametrize("steps", [5, 13], ids=["5 steps (plain path)", "13 steps (numpy path)"])
def test_an_episode_update_is_the_direct_computation_of_its_policys_options(
    client: TestClient, options: tuple[bool, float, str], steps: int
) -> None:
    to_go, gamma, baseline = options
    policy = make_policy(client, reward_to_go=to_go, gamma=gamma, episode_baseline=baseline)
    episode = start(client, policy)
    played, _ = play(client, policy, episode, STATES[:steps])
    r = client.post(f"/v1/episodes/{episode}/end", json={"rewards": REWARDS[:steps]})
    assert r.status_code == 200, r.text
    out = r.json()
    assert (out["status"], out["steps"], out["update_version"]) == ("applied", steps, 1)
    assert out["return"] == pytest.approx(sum(REWARDS[:steps]))
    assert (out["reward_to_go"], out["gamma"], out["episode_baseline"]) == options
    want = expected_theta(np.array(THETA), [(played, REWARDS[:steps], to_go, gamma)], baseline)
    close(theta_of(client, policy), want)
    assert client.get(f"/v1/policies/{policy}").json()["version"] == 1


@pytest.mark.parametrize("options", OPTIONS[1:4], ids=lambda o: f"to_go={o[0]}-gamma={o[1]}-{o[2]}")
def test_the_end_overrides_the_policys_options_for_its_episode(
    client: TestClient, options: tuple[bool, float, str]
) -> None:
    to_go, gamma, baseline = options
    policy = make_policy(client)  # the defaults: to go, gamma 1, no baseline
    episode = start(client, policy)
    played, _ = play(client, policy, episode, STATES[:6])
    body = {"rewards": REWARDS[:6], "reward_to_go": to_go, "gamma": gamma, "episode_baseline": baseline}
    r = client.post(f"/v1/episodes/{episode}/end", json=body)
    assert r.status_code == 200, r.text
    assert (r.json()["reward_to_go"], r.json()["gamma"], r.json()["episode_baseline"]) == options
    close(
        theta_of(client, policy),
        expected_theta(np.array(THETA), [(played, REWARDS[:6], to_go, gamma)], baseline),
    )
    seen = client.get(f"/v1/policies/{policy}").json()  # the policy's own options are unchanged
    assert (seen["reward_to_go"], seen["gamma"], seen["episode_baseline"]) == (True, 1.0, "none")


@pytest.mark.parametrize("baseline", ["none", "mean", "normalize"])
def test_k_episodes_are_averaged_into_one_update_made_by_the_kth_end(
    client: TestClient, baseline: str
) -> None:
    policy = make_policy(client, trajectories_per_update=3, episode_baseline=baseline, gamma=0.8)
    lengths, episodes, at = [2, 5, 3], [], 0
    for n, length in enumerate(lengths):
        episode = start(client, policy)
        played, _ = play(client, policy, episode, STATES[at : at + length])
        rewards = REWARDS[at : at + length]
        at += length
        # the second episode asks for its own returns: R_t alone
        body: dict[str, Any] = {"rewards": rewards, **({"reward_to_go": False} if n == 1 else {})}
        out = client.post(f"/v1/episodes/{episode}/end", json=body).json()
        episodes.append((episode, played, rewards, n != 1, 0.8))
        if n < 2:  # it waits for the others: no update yet
            assert (out["status"], out["update_version"]) == ("ended", None)
            np.testing.assert_array_equal(theta_of(client, policy), THETA)
            assert client.get(f"/v1/policies/{policy}").json()["version"] == 0
    assert (out["status"], out["update_version"]) == ("applied", 1)
    for episode, *_ in episodes:  # all three were applied by that one update
        seen = client.get(f"/v1/episodes/{episode}").json()
        assert (seen["status"], seen["update_version"]) == ("applied", 1)
    want = expected_theta(np.array(THETA), [e[1:] for e in episodes], baseline)
    close(theta_of(client, policy), want)
    assert client.get(f"/v1/policies/{policy}").json()["version"] == 1


def test_lowering_k_makes_the_next_end_apply_every_episode_waiting(client: TestClient) -> None:
    policy = make_policy(client, trajectories_per_update=4)
    episodes = []
    for n in range(3):
        episode = start(client, policy)
        played, _ = play(client, policy, episode, STATES[3 * n : 3 * n + 3])
        if n < 2:
            client.post(
                f"/v1/episodes/{episode}/end", json={"rewards": REWARDS[3 * n : 3 * n + 3]}
            ).raise_for_status()
        episodes.append((episode, played, REWARDS[3 * n : 3 * n + 3], True, 1.0))
    assert client.patch(f"/v1/policies/{policy}", json={"trajectories_per_update": 2}).status_code == 200
    out = client.post(f"/v1/episodes/{episodes[2][0]}/end", json={"rewards": episodes[2][2]}).json()
    assert (out["status"], out["update_version"]) == ("applied", 1)
    close(theta_of(client, policy), expected_theta(np.array(THETA), [e[1:] for e in episodes], "none"))


@pytest.mark.parametrize("floor", [0.0, 0.08])
@pytest.mark.parametrize("kind", ["probability", "log_probability"])
def test_masks_and_the_floor_shape_an_episode_update(client: TestClient, floor: float, kind: str) -> None:
    policy = make_policy(client, min_probability=floor, objective=kind, episode_baseline="mean", gamma=0.95)
    episode = start(client, policy)
    masks = [{"h": ["left", "right"]}, None, {"v": ["down"]}, {"h": ["none"], "v": ["up", "down"]}, None]
    played, _ = play(client, policy, episode, STATES[:5], masks)
    assert played[0].actions[0] in (0, 2) and played[2].actions[1] == 1 and played[3].actions[0] == 1
    client.post(f"/v1/episodes/{episode}/end", json={"rewards": REWARDS[:5]}).raise_for_status()
    want = expected_theta(
        np.array(THETA), [(played, REWARDS[:5], True, 0.95)], "mean", floor=floor, kind=kind
    )
    close(theta_of(client, policy), want)


def test_rewards_attached_to_the_steps_make_no_update_until_the_end_takes_them(client: TestClient) -> None:
    policy = make_policy(client, gamma=0.9)
    episode = start(client, policy)
    played, ids = play(client, policy, episode, STATES[:4])
    for decision, reward in zip(ids[:3], REWARDS[:3], strict=True):
        r = client.post(f"/v1/decisions/{decision}/reward", json={"reward": reward})
        assert r.status_code == 200 and r.json()["policy_version"] == 0, r.text
    batch = [{"decision_id": ids[3], "reward": REWARDS[3]}]  # the batch form attaches too
    assert (
        client.post(f"/v1/policies/{policy}/rewards", json={"rewards": batch}).json()["policy_version"] == 0
    )
    np.testing.assert_array_equal(theta_of(client, policy), THETA)
    twice = client.post(f"/v1/decisions/{ids[0]}/reward", json={"reward": 1.0})
    assert twice.status_code == 409
    both = client.post(f"/v1/episodes/{episode}/end", json={"rewards": REWARDS[:4]})  # attached and sent
    assert both.status_code == 422 and "carry rewards already" in both.json()["detail"]
    out = client.post(f"/v1/episodes/{episode}/end", json={}).json()
    assert (out["status"], out["return"]) == ("applied", pytest.approx(sum(REWARDS[:4])))
    close(
        theta_of(client, policy), expected_theta(np.array(THETA), [(played, REWARDS[:4], True, 0.9)], "none")
    )
    history = client.get(f"/v1/policies/{policy}/rewards").json()
    assert history["count"] == 4 and history["by_source"] == {"client": 0, "default": 0, "episode": 4}


def test_an_end_without_rewards_needs_every_step_rewarded(client: TestClient) -> None:
    policy = make_policy(client)
    episode = start(client, policy)
    _, ids = play(client, policy, episode, STATES[:3])
    client.post(f"/v1/decisions/{ids[1]}/reward", json={"reward": 1.0}).raise_for_status()
    r = client.post(f"/v1/episodes/{episode}/end", json={})
    assert r.status_code == 422 and "steps 0, 2" in r.json()["detail"], r.text
    assert client.get(f"/v1/episodes/{episode}").json()["status"] == "open"


def test_a_lone_decision_and_an_episodes_step_cannot_share_a_reward_batch(client: TestClient) -> None:
    policy = make_policy(client)
    episode = start(client, policy)
    _, ids = play(client, policy, episode, STATES[:1])
    lone = client.post(f"/v1/policies/{policy}/decisions", json={"state": STATES[1]}).json()["id"]
    batch = [{"decision_id": ids[0], "reward": 1.0}, {"decision_id": lone, "reward": 1.0}]
    r = client.post(f"/v1/policies/{policy}/rewards", json={"rewards": batch})
    assert r.status_code == 422 and "mix" in r.json()["detail"]
    assert client.get(f"/v1/policies/{policy}").json()["version"] == 0
