"""A loop's safe rollout: applyFromEvaluation installs a candidate (its settings and the weights it
learned while it was scored) as a new version with an audit event, `POST rollback` puts back what
it replaced, `GET history` lists both, in both API shapes; refusals and crashes change nothing."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import event, select
from sqlalchemy.orm import Session

from service.personalizer import learning
from service.personalizer.apply_evaluation import apply_from_evaluation
from service.personalizer.evaluations import get_evaluation
from service.personalizer.models import ANONYMOUS_OWNER, PersonalizerEvent
from service.personalizer.offline import CandidateSpec
from service.personalizer.service import Personalizer
from service.rl import ranking
from service.rollout.models import RolloutEvent
from tests.personalizer.conftest import BASE, assert_error, run_one
from tests.personalizer.test_preview_admin import ROOT, Q, _evaluation, _simulate
from tests.policies.conftest import snapshot

CUSTOM = {"name": "custom", "arguments": "--cb_explore_adf --epsilon 0.1 -l 1 -b 12 -q ::"}
APPLY = {"evaluationId": "ev", "policyName": "custom"}


def _state(client: TestClient) -> dict[str, Any]:
    """What a champion is, as the API shows it: the configuration, the policy, the model (not when)."""
    model = client.get(f"{BASE}/model").json()
    configuration = client.get(f"{BASE}/configurations/service").json()
    del configuration["lastConfigurationEditDate"]  # an install is an edit: its time moves on
    return {
        "configuration": configuration,
        "policy": client.get(f"{BASE}/configurations/policy").json(),
        "theta": model["theta"],
        "settings": model["settings"],
    }


def _evaluated(client: TestClient, loops: Personalizer, rounds: int = 40) -> None:
    _simulate(client, rounds)
    assert client.put(f"{ROOT}/evaluations/ev{Q}", json=_evaluation(policies=[CUSTOM])).status_code == 200
    assert run_one(loops) is not None


def _relearned(loops: Personalizer) -> tuple[np.ndarray[Any, Any], float]:
    """The custom candidate learned again, directly: the loop's rule with its settings, from theta =
    0, over the window's events in time order, each with the reward it was learned from."""
    evaluation = get_evaluation(loops, ANONYMOUS_OWNER, "ev")
    spec = next(CandidateSpec.from_json(c) for c in evaluation.request["candidates"] if c["name"] == "custom")
    maths = spec.maths()
    theta, baseline = np.zeros(1 << maths.bits), 0.0
    with loops.sessions() as session:
        events = session.scalars(
            select(PersonalizerEvent).order_by(PersonalizerEvent.created_at, PersonalizerEvent.event_id)
        )
        for e in events:
            allowed = np.array([str(a["id"]) not in set(e.excluded) for a in e.actions])
            rows = learning.rows_of(maths, e.context, e.actions)
            floor = ranking.shared_floor(maths.exploration, int(allowed.sum()))
            baseline = learning.learn(
                maths, theta, baseline, rows, allowed, e.chosen, floor, float(e.applied_reward)
            )
    return theta, baseline


def test_apply_installs_the_learned_weights_and_rollback_restores_the_champion(
    client: TestClient, loops: Personalizer
) -> None:
    _evaluated(client, loops)
    before = _state(client)
    assert client.get(f"{BASE}/history").json() == {"value": []}
    assert client.post(f"{ROOT}/configurations/applyFromEvaluation{Q}", json=APPLY).status_code == 204

    installed = _state(client)
    assert installed["policy"]["name"] == "custom"
    assert (installed["configuration"]["bits"], installed["configuration"]["learningRate"]) == (12, 1.0)
    theta, baseline = _relearned(loops)
    dense = np.zeros(1 << 12)
    dense[installed["theta"]["indices"]] = installed["theta"]["values"]
    assert np.count_nonzero(theta) > 0
    np.testing.assert_allclose(dense, theta, rtol=1e-9, atol=1e-12)

    (promotion,) = client.get(f"{ROOT}/history{Q}").json()["value"]
    assert promotion["kind"] == "promotion" and promotion["trigger"] == "manual"
    assert promotion["actor"] == "anonymous" and promotion["createdAt"].endswith("Z")
    assert promotion["toVersion"] == promotion["fromVersion"] + 1
    details = promotion["details"]
    assert (details["evaluationId"], details["policyName"], details["policySource"]) == (
        "ev",
        "custom",
        "Custom",
    )
    assert (
        details["estimates"]["ips"]["estimate"] is not None and details["onlineEstimates"]["dr"] is not None
    )
    assert details["learnedWeights"] is True and details["events"] == 40
    assert promotion["previousPolicy"] == before["policy"]
    loop = loops.loop(ANONYMOUS_OWNER)
    assert loop.baseline_value == pytest.approx(baseline) and (loop.learner or {})["kind"] == "article"
    with loops.sessions() as session:
        row = session.scalars(select(RolloutEvent)).one()
        assert row.policy_id is None and row.loop_id == loop.id and row.previous_settings is not None
        assert row.previous_settings["learner"]["kind"] != "article"  # the new loop's learner, snapshotted

    rolled = client.post(f"{BASE}/rollback")
    assert rolled.status_code == 200, rolled.text
    body = rolled.json()
    assert body["kind"] == "rollback" and body["details"]["restored"] == promotion["id"]
    assert body["fromVersion"] == promotion["toVersion"] and body["toVersion"] == body["fromVersion"] + 1
    assert _state(client) == before  # settings, learner and model, exactly
    assert [e["kind"] for e in client.get(f"{BASE}/history").json()["value"]] == ["rollback", "promotion"]
    # A second rollback undoes the first: the candidate is back, weights and all.
    assert client.post(f"{ROOT}/rollback{Q}").status_code == 200
    assert _state(client) == installed


def test_the_current_model_and_an_experimentation_candidate_go_through_the_same_install(
    client: TestClient, loops: Personalizer
) -> None:
    _simulate(client, 30)
    scored = _state(client)
    body = _evaluation(enablePolicyOptimization=True)
    assert client.put(f"{ROOT}/evaluations/opt{Q}", json=body).status_code == 200
    assert run_one(loops) is not None
    name = "Offline experimentation -l 0.1"
    url = f"{BASE}/configurations/applyFromEvaluation"
    assert client.post(url, json={"evaluationId": "opt", "policyName": name}).status_code == 204
    assert _state(client)["theta"]["indices"]  # its learned weights
    assert client.post(url, json={"evaluationId": "opt", "policyName": "Current model"}).status_code == 204
    assert _state(client)["theta"] == scored["theta"]
    assert client.post(url, json={"evaluationId": "opt", "policyName": "Online policy"}).status_code == 204
    kinds = [(e["kind"], e["details"]["policySource"]) for e in client.get(f"{BASE}/history").json()["value"]]
    assert kinds == [
        ("promotion", "CurrentModel"),
        ("promotion", "OfflineExperimentation"),
    ]  # Online: no event
    assert client.post(f"{BASE}/rollback").status_code == 200
    assert _state(client)["policy"]["name"] == name


def test_a_rollback_with_nothing_to_roll_back_is_a_400_that_changes_nothing(
    client: TestClient, database_url: str
) -> None:
    client.get(f"{BASE}/configurations/service")  # the loop exists
    before = snapshot(database_url)
    for url in (f"{BASE}/rollback", f"{ROOT}/rollback{Q}"):
        assert_error(client.post(url), 400, "BadRequest", "no promotion to roll back")
    assert snapshot(database_url) == before
    assert client.post(f"{ROOT}/rollback").status_code == 404  # the preview without its api-version


@pytest.mark.parametrize(
    "body",
    [
        {"evaluationId": "ev", "policyName": "other"},
        {"evaluationId": "ev", "policyName": "Baseline"},
        {"evaluationId": "nope", "policyName": "custom"},
    ],
)
def test_a_refused_apply_writes_no_event(
    client: TestClient, loops: Personalizer, database_url: str, body: dict[str, str]
) -> None:
    _evaluated(client, loops, 10)
    before = snapshot(database_url)
    assert client.post(f"{BASE}/configurations/applyFromEvaluation", json=body).status_code in (400, 404)
    assert snapshot(database_url) == before


class Crash(Exception):
    """The fault injected just before COMMIT."""


def test_a_fault_before_the_installs_commit_leaves_the_loop(
    client: TestClient, loops: Personalizer, database_url: str
) -> None:
    _evaluated(client, loops)
    before, seen = snapshot(database_url), _state(client)

    def crash(session: Session, _context: Any) -> None:  # the install's writes made, not committed
        if any(isinstance(o, RolloutEvent) for o in session.new):
            raise Crash

    event.listen(loops.sessions, "after_flush", crash)
    try:
        with pytest.raises(Crash):
            apply_from_evaluation(loops, ANONYMOUS_OWNER, "ev", "custom")
    finally:
        event.remove(loops.sessions, "after_flush", crash)
    assert snapshot(database_url) == before and _state(client) == seen
    assert client.post(f"{BASE}/configurations/applyFromEvaluation", json=APPLY).status_code == 204
    assert len(client.get(f"{BASE}/history").json()["value"]) == 1


KILLED_APPLY = """
import sys
from sqlalchemy import event
import service.models  # every table, as a process of the service has them
from service.db import make_engine
from service.personalizer.apply_evaluation import apply_from_evaluation
from service.personalizer.models import ANONYMOUS_OWNER
from service.personalizer.service import Personalizer
from service.rollout.models import RolloutEvent

loops = Personalizer(make_engine(sys.argv[1]))

@event.listens_for(loops.sessions, "after_flush")
def hold(session, context):
    if any(isinstance(o, RolloutEvent) for o in session.new):
        print("flushed", flush=True)  # the install's writes are in the database's transaction
        sys.stdin.read()  # until killed: the commit never comes

apply_from_evaluation(loops, ANONYMOUS_OWNER, "ev", "custom")
"""


@pytest.mark.slow  # a child process killed mid-promotion: about 2 s
def test_a_sigkill_before_the_installs_commit_leaves_one_champion(
    client: TestClient, loops: Personalizer, database_url: str
) -> None:
    _evaluated(client, loops)
    before, seen = snapshot(database_url), _state(client)
    child = subprocess.Popen(
        [sys.executable, "-c", KILLED_APPLY, database_url],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, env={**os.environ, "PGS_LOG_LEVEL": "warning"},
    )  # fmt: skip
    try:
        assert child.stdout is not None
        assert child.stdout.readline().strip() == b"flushed"
        child.send_signal(signal.SIGKILL)
        assert child.wait(30) == -signal.SIGKILL
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
    assert snapshot(database_url) == before and _state(client) == seen
    assert client.post(f"{BASE}/configurations/applyFromEvaluation", json=APPLY).status_code == 204
    assert _state(client)["policy"]["name"] == "custom"
    assert len(client.get(f"{BASE}/history").json()["value"]) == 1
