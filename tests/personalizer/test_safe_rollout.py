"""A loop's own safe-rollout settings (rule, confidence, reward range, rollback guard: /v1's, in
Personalizer's camelCase), its guard rolling the loop back by itself, and its challengers' scores
over time; on both databases, every refusal Personalizer's 400 and changing nothing."""

from __future__ import annotations

from datetime import timedelta
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.db import transaction, utcnow
from service.personalizer import chores
from service.personalizer.service import Personalizer
from service.rollout.score_history import ScoreSchedule
from tests.personalizer.conftest import BASE, assert_error, rank_body
from tests.policies.conftest import snapshot

ROOT = "/personalizer"
Q = "?api-version=2022-09-01-preview"
SOON = timedelta(seconds=60)  # past the chore's settle time


def sweep(loops: Personalizer, every: int = 50) -> None:
    """One round of the loop's rollout sweeps as the workers run them: challengers, then the guard."""
    with transaction(loops.sessions) as session:
        chores.learn_and_score(
            session, 10_000, clip=10.0, now=utcnow() + SOON, history=ScoreSchedule(every=every)
        )
    with transaction(loops.sessions) as session:
        chores.guard_loops(session, 10_000, clip=10.0, now=utcnow() + SOON)


def play(client: TestClient, rounds: int, *, start: int = 0, reward: float | None = None) -> None:
    """Rank, then reward each event on its own: `reward`, or 1 for action x and 0 otherwise."""
    rng = np.random.default_rng(start)
    for i in range(start, start + rounds):
        user = "a" if rng.random() < 0.5 else "b"
        body = rank_body(eventId=f"e{i}", contextFeatures=[{"user": {"type": user}}])
        chosen = client.post(f"{BASE}/rank", json=body).json()["rewardActionId"]
        value = reward if reward is not None else float(chosen == "x")
        assert client.post(f"{BASE}/events/e{i}/reward", json={"value": value}).status_code == 204


def history(client: TestClient) -> list[dict[str, Any]]:
    events: list[dict[str, Any]] = client.get(f"{BASE}/history").json()["value"]
    return events


def test_a_loop_starts_at_the_defaults_and_takes_v1s_settings_in_camel_case(client: TestClient) -> None:
    assert client.get(f"{BASE}/safe-rollout").json() == {
        "rule": "lower_vs_upper", "confidence": 0.95, "rewardRange": [0.0, 1.0], "rollbackGuard": None,
        "guardArmed": False,
    }  # fmt: skip
    body = {"rule": "lower_vs_lower", "confidence": 0.9, "rewardRange": [-1, 2],
            "rollbackGuard": {"window": 50}}  # fmt: skip
    changed = client.patch(f"{ROOT}/safe-rollout{Q}", json=body)  # the preview shape too
    assert changed.status_code == 200, changed.text
    expected = {"rule": "lower_vs_lower", "confidence": 0.9, "rewardRange": [-1.0, 2.0],
                "rollbackGuard": {"window": 50, "confidence": 0.95}, "guardArmed": False}  # fmt: skip
    assert changed.json() == expected
    assert client.get(f"{BASE}/safe-rollout").json() == expected
    assert client.patch(f"{BASE}/safe-rollout", json={"confidence": 0.99}).json()["rule"] == "lower_vs_lower"
    removed = client.patch(f"{BASE}/safe-rollout", json={"removeRollbackGuard": True}).json()
    assert removed["rollbackGuard"] is None and removed["confidence"] == 0.99

    client.post(f"{BASE}/challengers", json={"arguments": "--cb_explore_adf -b 12"})
    listed = client.get(f"{BASE}/challengers").json()
    assert (listed["rule"], listed["confidence"]) == ("lower_vs_lower", 0.99)
    assert listed["rewardRange"] == [-1.0, 2.0]
    assert listed["value"][0]["rewardRange"] == [-1.0, 2.0]


BAD_SETTINGS: list[tuple[dict[str, Any], str]] = [
    ({"rule": "lower_vs_whatever"}, "rule"),
    ({"confidence": 1.0}, "confidence"),
    ({"confidence": 0.4}, "confidence"),
    ({"rewardRange": [1, 0]}, "high must be above low"),
    ({"rewardRange": [0]}, "rewardRange"),
    ({"rollbackGuard": {"window": 5}}, "window"),
    ({"rollbackGuard": {"window": 50, "confidence": 1.5}}, "confidence"),
    ({"rollbackGuard": {"window": 50}, "removeRollbackGuard": True}, "not both"),
    ({"reward_range": [0, 1]}, "reward_range"),  # /v1's snake case is refused, not ignored
]


@pytest.mark.parametrize(("body", "words"), BAD_SETTINGS)
def test_bad_settings_are_a_400_that_changes_nothing(
    client: TestClient, database_url: str, body: dict[str, Any], words: str
) -> None:
    client.patch(f"{BASE}/safe-rollout", json={"rewardRange": [0, 5]})  # the loop has its row
    before = snapshot(database_url)
    assert_error(client.patch(f"{BASE}/safe-rollout", json=body), 400, "BadRequest", words)
    assert snapshot(database_url) == before


def test_a_declared_range_is_kept_and_an_undeclared_one_widens(
    client: TestClient, loops: Personalizer
) -> None:
    made = client.post(f"{BASE}/challengers", json={"arguments": "--cb_explore_adf -b 12"}).json()
    play(client, 10, reward=3.0)
    sweep(loops)
    item = client.get(f"{BASE}/challengers/{made['id']}").json()
    assert item["rewardRange"] == [0.0, 3.0] and item["outOfRange"] == 0  # the observed range
    assert client.get(f"{BASE}/safe-rollout").json()["rewardRange"] == [0.0, 3.0]

    client.patch(f"{BASE}/safe-rollout", json={"rewardRange": [0, 1]})
    item = client.get(f"{BASE}/challengers/{made['id']}").json()
    assert item["estimate"]["events"] == 0  # a new range: its scores start afresh
    play(client, 10, start=10, reward=3.0)
    sweep(loops)
    item = client.get(f"{BASE}/challengers/{made['id']}").json()
    assert item["rewardRange"] == [0.0, 1.0] and item["outOfRange"] == 10  # cut into it, counted
    assert item["champion"]["estimate"] == pytest.approx(1.0)


def test_the_loops_rule_and_confidence_decide_and_are_recorded(
    client: TestClient, loops: Personalizer, database_url: str
) -> None:
    client.patch(f"{BASE}/safe-rollout", json={"rule": "lower_vs_lower", "confidence": 0.8})
    made = client.post(f"{BASE}/challengers", json={"arguments": "--cb_explore_adf -b 12"}).json()
    play(client, 20)
    sweep(loops)
    before = snapshot(database_url)
    refused = client.post(f"{BASE}/challengers/{made['id']}/promote")
    assert_error(refused, 400, "BadRequest", "not eligible under lower_vs_lower")
    assert "the loop's lower bound" in refused.json()["error"]["message"]
    assert snapshot(database_url) == before
    event = client.post(f"{BASE}/challengers/{made['id']}/promote", json={"force": True}).json()
    assert (event["details"]["rule"], event["details"]["confidence"]) == ("lower_vs_lower", 0.8)


@pytest.mark.slow  # 70 ranks and rewards: about 3-5 s
def test_the_guard_rolls_a_promoted_challenger_back_by_itself(
    client: TestClient, loops: Personalizer
) -> None:
    """Every reward is 1 under the old champion, so its lower bound over the challenger's 30 events is
    high; after the (forced) promotion every reward is 0, and the first full window of 20 rolls back."""
    client.patch(f"{BASE}/safe-rollout", json={"rollbackGuard": {"window": 20, "confidence": 0.95}})
    before = client.get(f"{BASE}/configurations/policy").json()
    made = client.post(f"{BASE}/challengers", json={"name": "b12", "arguments": "--cb_explore_adf -b 12"})
    play(client, 30, reward=1.0)
    sweep(loops)
    promotion = client.post(f"{BASE}/challengers/{made.json()['id']}/promote", json={"force": True}).json()
    assert client.get(f"{BASE}/safe-rollout").json()["guardArmed"] is True
    assert client.get(f"{BASE}/configurations/service").json()["bits"] == 12
    play(client, 19, start=30, reward=0.0)
    sweep(loops)
    assert [e["kind"] for e in history(client)] == ["promotion"]  # 19 events: no full window yet
    play(client, 1, start=49, reward=0.0)
    sweep(loops)
    rollback, _ = history(client)
    assert (rollback["kind"], rollback["trigger"], rollback["actor"]) == ("rollback", "guard", "worker")
    details = rollback["details"]
    assert details["restored"] == promotion["id"] and details["windowsLookedAt"] == 1
    assert details["windowUpper"] < details["previousChampionLower"]
    assert details["previousChampionLower"] == pytest.approx(promotion["details"]["champion"]["lower"])
    assert client.get(f"{BASE}/configurations/policy").json() == before  # the old champion is back
    assert client.get(f"{BASE}/safe-rollout").json()["guardArmed"] is False
    play(client, 20, start=50, reward=0.0)
    sweep(loops)
    assert len(history(client)) == 2  # disarmed: it rolls back once
    assert 'pgs_rollout_events_total{kind="rollback",trigger="guard"} 1' in client.get("/metrics").text


@pytest.mark.slow  # 50 ranks and rewards
def test_a_manual_rollback_disarms_the_guard(client: TestClient, loops: Personalizer) -> None:
    client.patch(f"{BASE}/safe-rollout", json={"rollbackGuard": {"window": 20}})
    made = client.post(f"{BASE}/challengers", json={"arguments": "--cb_explore_adf -b 12"}).json()
    play(client, 30, reward=1.0)
    sweep(loops)
    client.post(f"{BASE}/challengers/{made['id']}/promote", json={"force": True})
    assert client.post(f"{BASE}/rollback").status_code == 200
    assert client.get(f"{BASE}/safe-rollout").json()["guardArmed"] is False
    play(client, 20, start=30, reward=0.0)
    sweep(loops)
    assert [e["trigger"] for e in history(client)] == ["manual", "manual"]


@pytest.mark.slow  # 70 ranks and rewards
def test_a_loops_scores_over_time(client: TestClient, loops: Personalizer) -> None:
    made = client.post(f"{BASE}/challengers", json={"name": "b12", "arguments": "--cb_explore_adf -b 12"})
    other = client.post(f"{BASE}/challengers", json={"arguments": "--cb_explore_adf --epsilon 0.5"})
    play(client, 25)
    sweep(loops, every=10)
    play(client, 25, start=25)
    sweep(loops, every=10)
    answer = client.get(f"{ROOT}/score-history{Q}").json()
    assert answer["rewardRange"] == [0.0, 1.0] and answer["championVersion"] >= 50
    first, second = answer["value"]
    assert (first["challengerId"], first["name"], first["status"]) == (made.json()["id"], "b12", "active")
    assert second["challengerId"] == other.json()["id"]
    points = first["points"]
    # A row each 10 events, also within one batch (a batch's end adds one only after a quiet minute).
    assert [p["estimate"]["events"] for p in points] == [10, 20, 30, 40, 50]
    assert [p["champion"]["events"] for p in points] == [10, 20, 30, 40, 50]
    times = [p["logTime"] for p in points]
    assert times == sorted(times) and all(p["segment"] == 0 for p in points)
    last = client.get(f"{BASE}/challengers/{made.json()['id']}").json()
    assert points[-1]["estimate"]["events"] <= last["estimate"]["events"]
    only = client.get(f"{BASE}/score-history", params={"challengerId": other.json()["id"]}).json()
    assert [c["challengerId"] for c in only["value"]] == [other.json()["id"]]
    unknown = client.get(f"{BASE}/score-history", params={"challengerId": "nope"})
    assert_error(unknown, 404, "ResourceNotFound")

    client.post(f"{BASE}/challengers/{other.json()['id']}/promote", json={"force": True})
    play(client, 20, start=50)
    sweep(loops, every=10)
    after = client.get(f"{BASE}/score-history").json()["value"][0]["points"]
    assert after[-1]["segment"] == 1  # the board started afresh against the new champion
    assert after[-1]["estimate"]["events"] == 20


def test_pgs_challengers_lists_the_loops(client: TestClient, loops: Personalizer) -> None:
    """`pgs challengers --loop` (service/rollout/cli.py): the key's loop's challengers as /v1's table,
    the arguments in the learner's column; 2 with a message for no target, or both."""
    import argparse
    import io

    from service.rollout.cli import challengers as pgs_challengers

    client.patch(f"{BASE}/safe-rollout", json={"confidence": 0.9})
    client.post(f"{BASE}/challengers", json={"name": "b12", "arguments": "--cb_explore_adf -b 12"})
    play(client, 10)
    sweep(loops)
    out, err = io.StringIO(), io.StringIO()
    args = argparse.Namespace(policy_id=None, loop=True, url=None, api_key=None)
    assert pgs_challengers(args, out=out, err=err, client=client) == 0
    lines = out.getvalue().splitlines()
    assert "rule lower_vs_upper, confidence 0.9, reward range [0, 1], auto-optimization off" in lines[0]
    assert lines[1].split()[:3] == ["challenger", "learner", "events"]
    assert lines[2].split()[:4] == ["b12", "--cb_explore_adf", "-b", "12"] and lines[2].split()[4] == "10"
    for policy_id, loop in ((None, False), ("p", True)):
        args = argparse.Namespace(policy_id=policy_id, loop=loop, url=None, api_key=None)
        assert pgs_challengers(args, out=out, err=err, client=client) == 2
    assert "give a POLICY_ID, or --loop" in err.getvalue()
