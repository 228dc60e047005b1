"""A loop's challengers: a Personalizer `arguments` string that learns off-policy from the loop's
rank and reward log (weighted by pi / mu, clipped as /v1's), is scored with the same confidence
sequences, and is promoted by hand or, with `isAutoOptimizationEnabled`, by the workers' chore,
through the loop's install (a new version, an audit event, undone by `POST rollback`)."""

from __future__ import annotations

from datetime import timedelta
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import event, select
from sqlalchemy.orm import Session

from service.chores.schedule import worker_chores
from service.config import Settings
from service.db import transaction, utcnow
from service.personalizer import challengers, chores
from service.personalizer import theta as theta_store
from service.personalizer.challengers import LoopChallengerModel, LoopDecision, PromoteContract, events_after
from service.personalizer.models import ANONYMOUS_OWNER
from service.personalizer.service import Personalizer
from service.rollout.models import Challenger, RolloutEvent
from service.rollout.offpolicy import weight_of
from tests.personalizer.conftest import BASE, assert_error, rank_body
from tests.policies.conftest import snapshot

ROOT = "/personalizer"
Q = "?api-version=2022-09-01-preview"
BEST = {"a": "x", "b": "z"}


def sweep(loops: Personalizer) -> int:
    """One sweep of the loop challengers' chore, as the workers run it, with the settle time passed."""
    with transaction(loops.sessions) as session:
        return chores.learn_and_score(session, 10_000, clip=10.0, now=utcnow() + timedelta(seconds=60))


def play(client: TestClient, rounds: int, *, seed: int = 0, start: int = 0) -> None:
    """Two user types, each with one rewarded action: rank, then its reward, one event at a time."""
    rng = np.random.default_rng(seed)
    for i in range(start, start + rounds):
        user = "a" if rng.random() < 0.5 else "b"
        body = rank_body(eventId=f"e{i}", contextFeatures=[{"user": {"type": user}}])
        chosen = client.post(f"{BASE}/rank", json=body).json()["rewardActionId"]
        value = 1.0 if chosen == BEST[user] else 0.0
        assert client.post(f"{BASE}/events/e{i}/reward", json={"value": value}).status_code == 204


def test_a_challenger_with_the_loops_own_settings_follows_the_loop(
    client: TestClient, loops: Personalizer
) -> None:
    play(client, 5)
    arguments = client.get(f"{BASE}/configurations/policy").json()["arguments"]
    made = client.post(f"{BASE}/challengers", json={"name": "same", "arguments": arguments})
    assert made.status_code == 201, made.text
    body = made.json()
    assert (body["name"], body["arguments"], body["status"], body["learned"]) == (
        "same",
        arguments,
        "active",
        0,
    )
    play(client, 60, start=5)
    assert sweep(loops) == 60

    loop = loops.loop(ANONYMOUS_OWNER)
    with loops.sessions() as session:
        row = session.get(Challenger, body["id"])
        assert row is not None and row.learned == 60 and row.cursor_event == "e64"
        champion = theta_store.decode(session.get(type(loop), loop.id).theta, 1 << loop.bits)
        mine = theta_store.decode(row.theta, 1 << loop.bits)
    np.testing.assert_allclose(mine, champion, rtol=1e-9, atol=1e-12)  # every weight pi / mu was 1
    listed = client.get(f"{BASE}/challengers").json()
    (item,) = listed["value"]
    assert (listed["rule"], listed["confidence"], listed["isAutoOptimizationEnabled"]) == (
        "lower_vs_upper", 0.95, False
    )  # fmt: skip
    assert item["estimate"]["events"] == item["champion"]["events"] == 60
    assert item["estimate"]["effectiveSampleSize"] == pytest.approx(60.0)
    assert item["eligible"] is False  # A/A: its terms are the loop's, scaled by 1 / C
    assert sweep(loops) == 0  # nothing new: the cursor holds


def test_the_weights_are_pi_over_mu_at_the_challengers_theta(client: TestClient, loops: Personalizer) -> None:
    """The weight is checked against a direct computation: the challenger's softmax over the
    event's allowed actions, floored by its epsilon shared among them, over the logged probability."""
    other = "--cb_explore_adf --epsilon 0.5 -b 18 -q ::"
    made = client.post(f"{BASE}/challengers", json={"arguments": other, "start": "zeros"}).json()
    play(client, 3)
    with transaction(loops.sessions) as session:
        loop = loops.loop(ANONYMOUS_OWNER)
        decisions = events_after(session, loop.id, (None, None), utcnow() + timedelta(seconds=60), 10)
        row = session.get(Challenger, made["id"])
        assert row is not None and row.settings is not None
        model = LoopChallengerModel(row.settings, row.theta, row.learner_state)
    assert [d.event_id for d in decisions] == ["e0", "e1", "e2"]
    for d in decisions:  # theta = 0: uniform over the three actions, whatever the floor
        assert isinstance(d, LoopDecision) and d.sampled
        assert weight_of(model, d) == pytest.approx((1 / 3) / d.probability, rel=1e-12)


@pytest.mark.slow  # hundreds of ranks and rewards until the bound allows: about 2.5-3 s
def test_a_better_challenger_is_promoted_by_itself_and_rolled_back_by_hand(
    client: TestClient, loops: Personalizer
) -> None:
    uniform = {"name": "uniform", "arguments": "--cb_explore_adf --epsilon 1 -b 16 -q ::"}
    assert client.put(f"{BASE}/configurations/policy", json=uniform).status_code == 200
    before = client.get(f"{BASE}/configurations/policy").json()
    better = {"name": "greedy", "arguments": "--cb_explore_adf --epsilon 0.05 -b 16 -q ::"}
    made = client.post(f"{ROOT}/challengers{Q}", json=better).json()
    url = f"{ROOT}/configurations/service{Q}"
    configuration = client.get(url).json()
    assert client.put(url, json={**configuration, "isAutoOptimizationEnabled": True}).status_code == 200
    rounds = 0
    while rounds < 2000 and not client.get(f"{BASE}/history").json()["value"]:
        play(client, 100, seed=rounds, start=rounds)
        rounds += 100
        sweep(loops)
    (promotion,) = client.get(f"{BASE}/history").json()["value"]
    assert (promotion["kind"], promotion["trigger"], promotion["actor"]) == ("promotion", "auto", "worker")
    assert promotion["challengerId"] == made["id"] and promotion["previousPolicy"] == before
    bound = promotion["details"]["bound"]
    assert bound["challengerLower"] > bound["championUpper"]  # the rule that allowed it
    assert client.get(f"{BASE}/configurations/policy").json()["name"] == "greedy"
    assert client.get(f"{BASE}/challengers").json()["value"] == []  # promoted: listed no more
    assert client.get(f"{BASE}/challengers/{made['id']}").json()["status"] == "promoted"

    assert client.post(f"{BASE}/rollback").status_code == 200
    assert client.get(f"{BASE}/configurations/policy").json() == before


def test_a_challenger_is_promoted_by_hand_only_when_eligible_or_forced(
    client: TestClient, loops: Personalizer, database_url: str
) -> None:
    made = client.post(f"{BASE}/challengers", json={"arguments": "--cb_explore_adf -b 12"}).json()
    play(client, 20)
    sweep(loops)
    before = snapshot(database_url)
    promote = f"{BASE}/challengers/{made['id']}/promote"
    assert_error(client.post(promote), 400, "BadRequest", "not eligible")
    assert_error(client.post(promote, json={"force": False}), 400, "BadRequest", "not eligible")
    assert snapshot(database_url) == before
    forced = client.post(f"{ROOT}/challengers/{made['id']}/promote{Q}", json={"force": True})
    assert forced.status_code == 200, forced.text
    event = forced.json()
    assert event["details"]["forced"] is True and event["details"]["eligible"] is False
    assert client.get(f"{BASE}/configurations/service").json()["bits"] == 12
    assert_error(client.post(promote, json={"force": True}), 400, "BadRequest", "already promoted")


BAD_CHALLENGERS: list[tuple[dict[str, Any], str, str]] = [
    ({"arguments": "--cats 4"}, "InvalidPolicyConfiguration", "--cats"),
    ({"arguments": "--cb_explore_adf -q ab"}, "InvalidPolicyConfiguration", "-q"),
    ({"arguments": "--epsilon 0.1"}, "InvalidPolicyConfiguration", "--cb_explore_adf"),
    ({}, "BadRequest", "arguments"),
    ({"arguments": "--cb_explore_adf", "name": "n" * 257}, "BadRequest", "name"),
    ({"arguments": "--cb_explore_adf", "start": "somewhere"}, "BadRequest", "start"),
]


@pytest.mark.parametrize(("body", "code", "words"), BAD_CHALLENGERS)
def test_a_bad_challenger_is_a_400_that_changes_nothing(
    client: TestClient, database_url: str, body: dict[str, Any], code: str, words: str
) -> None:
    client.get(f"{BASE}/configurations/service")  # the loop exists
    before = snapshot(database_url)
    assert_error(client.post(f"{BASE}/challengers", json=body), 400, code, words)
    assert snapshot(database_url) == before


def test_unknown_challengers_are_404_and_the_eleventh_is_refused(
    client: TestClient, database_url: str
) -> None:
    for _ in range(10):
        assert client.post(f"{BASE}/challengers", json={"arguments": "--cb_explore_adf"}).status_code == 201
    before = snapshot(database_url)
    assert_error(
        client.post(f"{BASE}/challengers", json={"arguments": "--cb_explore_adf"}), 400, "BadRequest", "10"
    )
    for method, path in (("GET", ""), ("DELETE", ""), ("POST", "/promote")):
        answer = client.request(method, f"{BASE}/challengers/nope{path}")
        assert_error(answer, 404, "ResourceNotFound", "nope")
    assert client.get(f"{ROOT}/challengers{Q}").status_code == 200
    assert client.get(f"{ROOT}/challengers").status_code == 404  # the preview without its api-version
    assert snapshot(database_url) == before
    first = client.get(f"{BASE}/challengers").json()["value"][0]["id"]
    assert client.delete(f"{ROOT}/challengers/{first}{Q}").status_code == 204
    assert len(client.get(f"{BASE}/challengers").json()["value"]) == 9


class Crash(Exception):
    """The fault injected after the promotion's writes, before COMMIT."""


def test_a_fault_in_a_promotion_leaves_the_loop_and_its_challenger(
    client: TestClient, loops: Personalizer, database_url: str
) -> None:
    made = client.post(f"{BASE}/challengers", json={"arguments": "--cb_explore_adf -b 12"}).json()
    play(client, 10)
    sweep(loops)
    before = snapshot(database_url)

    def crash(session: Session, _context: Any) -> None:
        if any(isinstance(o, RolloutEvent) for o in session.new):
            raise Crash

    event.listen(loops.sessions, "after_flush", crash)
    try:
        with pytest.raises(Crash):
            challengers.promote(loops, ANONYMOUS_OWNER, made["id"], PromoteContract(force=True), clip=10.0)
    finally:
        event.remove(loops.sessions, "after_flush", crash)
    assert snapshot(database_url) == before  # one champion, the challenger still active
    assert client.post(f"{BASE}/challengers/{made['id']}/promote", json={"force": True}).status_code == 200
    with loops.sessions() as session:
        assert session.scalars(select(RolloutEvent)).one().challenger_id == made["id"]


def test_the_workers_run_the_loops_challengers() -> None:
    (rollout,) = [c for c in worker_chores(Settings()) if c.name == "rollout"]
    assert any(getattr(s, "func", None) is chores.learn_and_score for s in rollout.sweeps)
