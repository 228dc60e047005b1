"""Batch decisions: the same answers as one decision per state, committed together or not at all."""

from __future__ import annotations

import asyncio
import json
from typing import Any

import numpy as np
import orjson
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import text

from service.config import Settings
from service.db import make_engine
from service.policies.batch_json import decisions_json
from service.policies.router import decision_body
from service.policies.schemas import DecisionBatchOut
from service.policies.writes import (
    Decide,
    DecideMany,
    DecisionMade,
    DecisionsMade,
    HeadChoice,
    apply_batch,
    json_texts,
)
from service.writes.transactions import WriterConnection
from service.writes.writer import Batcher, Writer
from tests.conftest import SharedApps
from tests.engines import engine_for
from tests.policies.conftest import snapshot as every_row


def snapshot(database_url: str) -> dict[str, Any]:
    """Every row, but the workers' presence (a worker of an earlier test's server may still beat)."""
    return {table: rows for table, rows in every_row(database_url).items() if table != "workers"}


PUCK_STATES = [[40.0, 60.0, 250.0, 250.0], [400.0, 10.0, 250.0, 250.0], [250.0, 490.0, 250.0, 250.0]] * 6


def _decisions(database_url: str, ids: list[str | None]) -> list[tuple[Any, ...]]:
    """The stored (state, actions, allowed, probability, deferred) of the decisions `ids`, in order."""
    with engine_for(database_url, plain=True).connect() as conn:
        rows = conn.execute(
            text("SELECT id, state, actions, allowed, probability, activated_at IS NULL FROM decisions")
        ).all()
    by_id = {r[0]: (*(_json(v) for v in r[1:4]), r[4], bool(r[5])) for r in rows}
    return [by_id[i] for i in ids if i is not None]


def _json(value: Any) -> Any:
    return json.loads(value) if isinstance(value, str) else value  # SQLite gives the text


def _one_by_one(database_url: str, ops: list[Decide], seed: int) -> list[DecisionMade]:
    """Each decision in a transaction of its own, drawing from one generator in turn."""
    connection, rng, out = WriterConnection(make_engine(database_url)), np.random.default_rng(seed), []
    for op in ops:
        with connection.transaction() as sql:
            (made,) = apply_batch([op], sql, rng)
        assert isinstance(made, DecisionMade)
        out.append(made)
    connection.close()
    return out


def _as_batch(database_url: str, op: DecideMany, seed: int) -> DecisionsMade:
    connection = WriterConnection(make_engine(database_url))
    with connection.transaction() as sql:
        (made,) = apply_batch([op], sql, np.random.default_rng(seed))
    connection.close()
    assert isinstance(made, DecisionsMade)
    return made


@pytest.mark.parametrize(
    "options",
    [
        {"template": "hello_world"},  # plain-Python floats one by one, numpy for the batch
        {"template": "puck_world"},
        {"template": "puck_world", "min_probability": 0.05},
        {"template": "puck_world", "min_probability": 0.02, "masks": True},
        {"template": "puck_world", "greedy": True, "activate": False},
    ],
    ids=["hello-world", "puck-world", "floor", "floor-and-masks", "greedy-deferred"],
)
def test_a_batch_answers_and_records_exactly_what_one_decision_per_state_would(
    options: dict[str, Any], client: TestClient, database_url: str
) -> None:
    template = options["template"]
    create = {"template": template, "init": {"seed": 3}, "min_probability": options.get("min_probability", 0)}
    twins = [client.post("/v1/policies", json=create).json()["id"] for _ in range(2)]
    states = [[1.0]] * 18 if template == "hello_world" else PUCK_STATES
    allowed: list[Any] | None = None
    if options.get("masks"):
        allowed = [None, {"horizontal": ["left", "none"]}, {"vertical": [2], "horizontal": ["right", 0]}] * 6
    greedy, activate = options.get("greedy", False), options.get("activate", True)
    singles = [
        Decide(twins[0], s, greedy=greedy, record=True, allowed=None if allowed is None else allowed[i],
               activate=activate)
        for i, s in enumerate(states)
    ]  # fmt: skip
    one_by_one = _one_by_one(database_url, singles, seed=11)
    batch = _as_batch(
        database_url, DecideMany(twins[1], states, greedy, True, allowed=allowed, activate=activate), seed=11
    )
    answers = orjson.loads(decisions_json(batch))["decisions"]
    assert len(answers) == len(one_by_one)
    for single, answer in zip(one_by_one, answers, strict=True):
        expected = decision_body(single)
        assert [h["index"] for h in answer["heads"]] == [h["index"] for h in expected["heads"]]  # same draws
        assert [h["label"] for h in answer["heads"]] == [h["label"] for h in expected["heads"]]
        for got, want in zip(answer["heads"], expected["heads"], strict=True):
            assert got["probabilities"] == pytest.approx(want["probabilities"], rel=1e-12, abs=1e-15)
        assert answer["probability"] == pytest.approx(expected["probability"], rel=1e-12)
        assert set(answer) == set(expected) and answer["recorded"] and answer["policy_version"] == 0
    DecisionBatchOut.model_validate_json(decisions_json(batch))
    rows = [_decisions(database_url, [m.id for m in one_by_one]), _decisions(database_url, batch.ids or [])]
    assert len(rows[1]) == len(states)
    assert [r[:3] for r in rows[0]] == [r[:3] for r in rows[1]]  # state, actions, mask
    assert [r[3] for r in rows[1]] == pytest.approx([r[3] for r in rows[0]], rel=1e-12)
    assert {r[4] for r in rows[1]} == {not activate}  # activated_at is NULL exactly when deferred


def test_batch_decisions_are_recorded_rewardable_and_ordered(client: TestClient, database_url: str) -> None:
    policy = client.post("/v1/policies", json={"template": "puck_world"}).json()["id"]
    answer = client.post(f"/v1/policies/{policy}/decisions/batch", json={"states": PUCK_STATES})
    assert answer.status_code == 201
    decisions = answer.json()["decisions"]
    assert len({d["id"] for d in decisions}) == len(PUCK_STATES)
    stored = _decisions(database_url, [d["id"] for d in decisions])
    assert [row[0] for row in stored] == PUCK_STATES  # the answer keeps the order of the states
    reward = client.post(f"/v1/decisions/{decisions[5]['id']}/reward", json={"reward": 1.0})
    assert reward.status_code == 200 and reward.json()["policy_version"] == 1


def test_a_dry_run_batch_records_nothing(client: TestClient, database_url: str) -> None:
    policy = client.post("/v1/policies", json={"template": "hello_world"}).json()["id"]
    before = snapshot(database_url)
    answer = client.post(
        f"/v1/policies/{policy}/decisions/batch", json={"states": [[1]] * 5, "record": False}
    )
    assert answer.status_code == 201
    assert all(d["id"] is None and not d["recorded"] for d in answer.json()["decisions"])
    assert snapshot(database_url) == before


BAD_BATCHES: dict[str, tuple[dict[str, Any], list[str]]] = {
    "no states": ({"states": []}, ["body", "states"]),
    "a state of the wrong length among many": ({"states": [[1, 2, 3, 4]] * 3 + [[1, 2, 3]] + [[1, 2, 3, 4]]},
                                                ["body", "states", "3"]),
    "an empty state": ({"states": [[1, 2, 3, 4], []]}, ["body", "states", "1"]),
    "NaN in one state": ({"states": [[1, 2, 3, 4], [1, float("nan"), 3, 4]]}, ["body", "states", "1", "1"]),
    "a state that overflows": ({"states": [[1, 2, 3, 4]] * 2 + [[1e308, -1e308, 1e308, 1e308]]},
                               ["body", "states", "2"]),
    "a bad mask among many": ({"states": [[1, 2, 3, 4]] * 3,
                               "allowed": [None, None, {"vertical": ["sideways"]}]},
                              ["body", "allowed", "2", "vertical"]),
    "a mask of an unknown head": ({"states": [[1, 2, 3, 4]] * 2, "allowed": [{"diagonal": [0]}, None]},
                                  ["body", "allowed", "0", "diagonal"]),
    "fewer masks than states": ({"states": [[1, 2, 3, 4]] * 3, "allowed": [None]}, ["body"]),
    "more states than PGS_MAX_BATCH": ({"states": [[1, 2, 3, 4]] * 9}, ["body", "states"]),
    "a state that is not a list": ({"states": [[1, 2, 3, 4], 7]}, ["body", "states", "1"]),
    "an unknown field": ({"states": [[1, 2, 3, 4]], "mood": "calm"}, ["body", "mood"]),
}  # fmt: skip


@pytest.mark.parametrize("case", list(BAD_BATCHES))
def test_a_bad_batch_is_refused_whole_naming_the_state_and_records_nothing(
    case: str, database_url: str, shared_apps: SharedApps
) -> None:
    body, loc = BAD_BATCHES[case]
    with shared_apps.use(Settings(database_url=database_url, max_batch=8)) as client:
        policy = client.post("/v1/policies", json={"template": "puck_world"}).json()["id"]
        before = snapshot(database_url)
        answer = client.post(f"/v1/policies/{policy}/decisions/batch", content=_dumps(body),
                             headers={"content-type": "application/json"})  # fmt: skip
    assert answer.status_code == 422, answer.text
    assert answer.headers["content-type"] == "application/problem+json"
    assert answer.json()["errors"][0]["loc"] == loc, answer.json()
    assert snapshot(database_url) == before


def _dumps(body: dict[str, Any]) -> bytes:
    return json.dumps(body).encode()  # NaN as the token NaN, as a careless client would send it


def test_another_policy_or_an_unknown_one_is_not_found(client: TestClient, database_url: str) -> None:
    answer = client.post("/v1/policies/nope/decisions/batch", json={"states": [[1]]})
    assert answer.status_code == 404 and answer.headers["content-type"] == "application/problem+json"


def test_json_texts_are_each_rows_own_json() -> None:
    rows: list[list[float]] = [[1.0], [-0.0, 2.5e-300, 1e300], [3.141592653589793, -7.0, 0.1], [12345678.9]]
    assert json_texts(rows) == [orjson.dumps(r).decode() for r in rows]
    pairs = [(0, 2), (1, 1), (2, 0)]  # actions per state, as the columns zip them
    assert json_texts(pairs) == [orjson.dumps(list(p)).decode() for p in pairs]


def test_a_transaction_takes_operations_until_the_decisions_of_pgs_max_batch(database_url: str) -> None:
    """A batch decision is one operation; a transaction holds at most PGS_WRITE_BATCH_MAX operations
    and max(PGS_WRITE_BATCH_MAX, PGS_MAX_BATCH) decisions, and always at least one operation."""

    async def takes() -> list[list[int]]:
        writer = Writer(make_engine(database_url), batch_max=4, max_batch=10)
        batcher = Batcher(writer, asyncio.get_running_loop())
        sizes = [6, 3, 2, 12, 1, 1, 1, 1, 1, 1]
        for size in sizes:
            op = DecideMany("p", [[1.0]] * size, False, True) if size > 1 else Decide("p", [1.0], False, True)
            batcher.pending.append((op, asyncio.get_running_loop().create_future(), None))
            batcher.pending_weight += size
        out = []
        while batcher.pending:
            out.append([op.weight for op, _, _ in batcher._take()])
        assert batcher.pending_weight == 0
        batcher.close()
        return out

    assert asyncio.run(takes()) == [[6, 3], [2], [12], [1, 1, 1, 1], [1, 1]]


def _one_by_one_of(made: DecisionsMade) -> list[DecisionMade]:
    """A batch's decisions as single ones, read off its columns."""

    def at(values: list[Any] | None, i: int) -> Any:
        return None if values is None else values[i]

    return [
        DecisionMade(
            at(made.ids, i), made.policy_id, made.policy_version, made.recorded,
            [HeadChoice(name, a[i], labels[a[i]], pr[i].tolist())
             for (name, labels), a, pr in zip(made.heads, made.actions, made.probabilities, strict=True)],
            made.joint[i], at(made.episode_ids, i), at(made.steps, i),
        )
        for i in range(len(made.joint))
    ]  # fmt: skip


def _made(
    n: int, heads: list[tuple[str, list[str]]], *, ids: bool, episodes: bool, seed: int
) -> DecisionsMade:
    rng = np.random.default_rng(seed)
    prs = [rng.dirichlet(np.ones(len(labels)), size=n) for _, labels in heads]
    actions = [rng.integers(0, len(labels), size=n).tolist() for _, labels in heads]
    joint = np.prod([pr[np.arange(n), a] for pr, a in zip(prs, actions, strict=True)], axis=0).tolist()
    episode_ids = [None if i % 3 == 0 else f"ep-{i % 2}" for i in range(n)] if episodes else None
    steps = [None if e is None else i for i, e in enumerate(episode_ids)] if episode_ids else None
    return DecisionsMade(
        [f"{i:08x}-0000-7000-8000-000000000000" for i in range(n)] if ids else None, "pol_1", 7, ids,
        heads, prs, actions, joint, episode_ids, steps,
    )  # fmt: skip


@pytest.mark.parametrize(
    ("n", "heads", "ids", "episodes"),
    [
        (1, [("action", ["left", "right"])], True, False),
        (256, [("action", ["left", "right"])], True, False),
        (40, [("vertical", ["up", "down", "none"]), ("h\u00e9 \"q\"", ["\u00e0", "b\\", "c"]),
              ("one", ["x"])], True, True),
        (5, [("action", ["a", "b", "c", "d"])], False, False),
        (9, [("action", ["a", "b"]), ("other", ["c", "d"])], False, True),
    ],
    ids=["one", "hello-world-256", "three-heads-with-episodes", "dry-run", "dry-run-with-episodes"],
)  # fmt: skip
def test_a_batchs_json_is_byte_for_byte_orjsons_of_each_decisions_body(
    n: int, heads: list[tuple[str, list[str]]], ids: bool, episodes: bool
) -> None:
    made = _made(n, heads, ids=ids, episodes=episodes, seed=n)
    expected = orjson.dumps({"decisions": [decision_body(d) for d in _one_by_one_of(made)]})
    assert decisions_json(made) == expected
