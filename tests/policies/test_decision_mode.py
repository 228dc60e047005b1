"""A decision stores how its action was taken and the probability it was taken with.

A greedy decision's action was certain: its stored propensity is 1, whatever the sampling
distribution gave the action (which the answer still reports). A sampled one stores its joint
probability. The evaluation reader hands those propensities to the estimators, so a greedy
candidate scored on a log of the same policy's greedy decisions weighs every one of them by 1:
each estimate is the observed mean. Before, the weight of each was 1 / pr_a > 1."""

from __future__ import annotations

import statistics
from datetime import timedelta
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import create_engine, text

from service.db import make_engine, utcnow
from service.evaluation.engine import Candidate, evaluate
from service.evaluation.reader import LogReader, Window
from service.evaluation.task import shape_from

POLICY = {"features": 1, "heads": [{"name": "a", "actions": ["x", "y", "z"]}], "min_probability": 0.1}


def _rows(database_url: str, policy_id: str) -> dict[str, tuple[Any, float]]:
    engine = create_engine(database_url)
    with engine.connect() as conn:
        found = conn.execute(
            text("SELECT id, mode, probability FROM decisions WHERE policy_id = :p"), {"p": policy_id}
        ).all()
    engine.dispose()
    return {r[0]: (r[1], float(r[2])) for r in found}


def test_a_greedy_decision_stores_propensity_one_and_a_sampled_one_its_probability(
    client: TestClient, database_url: str
) -> None:
    pid = client.post("/v1/policies", json=POLICY).json()["id"]
    sampled = client.post(f"/v1/policies/{pid}/decisions", json={"state": [1.0]}).json()
    greedy = client.post(f"/v1/policies/{pid}/decisions", json={"state": [1.0], "mode": "greedy"}).json()
    batch = client.post(
        f"/v1/policies/{pid}/decisions/batch", json={"states": [[1.0], [0.5]], "mode": "greedy"}
    ).json()
    sampled_batch = client.post(f"/v1/policies/{pid}/decisions/batch", json={"states": [[2.0]]}).json()
    stored = _rows(database_url, pid)
    assert stored[sampled["id"]] == ("sample", pytest.approx(sampled["probability"], abs=0.0))
    assert stored[greedy["id"]] == ("greedy", 1.0)
    assert greedy["probability"] < 1.0  # the answer still reports the distribution's probability
    assert [stored[d["id"]] for d in batch["decisions"]] == [("greedy", 1.0), ("greedy", 1.0)]
    [one] = sampled_batch["decisions"]
    assert stored[one["id"]] == ("sample", pytest.approx(one["probability"], abs=0.0))


def test_a_greedy_candidate_on_a_log_of_its_own_greedy_decisions_weighs_each_by_one(
    client: TestClient, database_url: str
) -> None:
    policy = client.post("/v1/policies", json=POLICY).json()
    pid = policy["id"]
    # Greedy takes action x at state 1 and z at state -1 (phi = [s]); theta is fixed while the
    # decisions are made (every reward comes after), so the candidate is the policy that made them.
    theta = [[2.0, 0.0, -2.0]]
    put = client.put(f"/v1/policies/{pid}/theta", json={"theta": theta}, headers={"If-Match": "0"})
    assert put.status_code == 200, put.text
    states = [1.0, -1.0, -1.0, 1.0, -1.0, 1.0, 1.0, -1.0, 1.0, 1.0, -1.0, -1.0]
    made = [
        client.post(f"/v1/policies/{pid}/decisions", json={"state": [s], "mode": "greedy"}).json()
        for s in states
    ]
    assert {(s, d["heads"][0]["index"]) for s, d in zip(states, made, strict=True)} == {(1.0, 0), (-1.0, 2)}
    rewards = [float(i % 3) - 0.5 for i in range(len(made))]
    for d, reward in zip(made, rewards, strict=True):
        assert client.post(f"/v1/decisions/{d['id']}/reward", json={"reward": reward}).status_code == 200
    shape = shape_from({"shape": {
        "feature_map": policy["feature_map"], "bias": policy["bias"], "state_size": policy["features"],
        "n_features": policy["n_features"], "head_sizes": [3],
    }})  # fmt: skip
    engine = make_engine(database_url)
    try:
        later = utcnow() + timedelta(minutes=1)
        reader = LogReader(engine, Window(pid, None, later, later))
        candidate = Candidate("theta", "greedy", theta=np.asarray(theta))
        result = evaluate(shape, [candidate], reader.chunks)
    finally:
        engine.dispose()
    [scored] = result.candidates
    assert result.decisions == len(made)
    assert scored.max_weight == pytest.approx(1.0) and scored.effective_sample_size == pytest.approx(
        len(made)
    )
    for estimate in scored.estimates.values():
        assert estimate.estimate == pytest.approx(statistics.fmean(rewards), abs=1e-9)
