"""The schema is made by the migrations, and it is the schema the models describe."""

from __future__ import annotations

import threading
from functools import partial
from typing import Any

import numpy as np
import pytest
from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext
from fastapi.testclient import TestClient
from sqlalchemy import create_engine, inspect, text

from service.chores.runner import Chore, run
from service.config import Settings
from service.migrate import downgrade, head_revision, upgrade
from service.models import Base
from service.queue.worker import Worker
from service.rl.learner import LearnerState
from service.rollout.chore import learn_and_score
from service.rollout.score_history import ScoreSchedule
from service.tasks import WORKER_TASKS
from tests.engines import engine_for


def _diff(url: str) -> list[object]:
    engine = create_engine(url)
    with engine.connect() as conn:
        diff = compare_metadata(MigrationContext.configure(conn, opts={"compare_type": True}), Base.metadata)
    engine.dispose()
    return list(diff)


def test_migrated_schema_matches_the_models(database_url: str) -> None:
    assert _diff(database_url) == []


def test_upgrade_downgrade_to_base_and_upgrade_again(database_url: str) -> None:
    downgrade(database_url, "base")
    engine = create_engine(database_url)
    assert set(inspect(engine).get_table_names()) <= {"alembic_version"}
    upgrade(database_url)
    assert {t.name for t in Base.metadata.sorted_tables} <= set(inspect(engine).get_table_names())
    with engine.connect() as conn:
        assert MigrationContext.configure(conn).get_current_revision() == head_revision(database_url)
    engine.dispose()
    assert _diff(database_url) == []


def _work(database_url: str) -> int:
    """Every claimable job, by a real worker (`pgs worker`'s tasks) in a thread of its own."""
    worker = Worker(Settings(database_url=database_url), WORKER_TASKS, name="migration-worker")
    done: list[int] = []
    thread = threading.Thread(target=lambda: done.append(worker.run(burst=True)))
    thread.start()
    thread.join()
    return done[0]


def _answers(client: TestClient, job_id: str, evaluation_id: str) -> dict[str, Any]:
    return {
        "job": client.get(f"/v1/jobs/{job_id}").json(),
        "history": client.get(f"/v1/jobs/{job_id}/history").json(),
        "jobs": client.get("/v1/jobs").json(),
        "evaluation": client.get(f"/v1/evaluations/{evaluation_id}").json(),
        "personalizer": client.get("/personalizer/v1.0/evaluations").json(),
    }


def test_the_generic_queue_migration_keeps_every_job_its_history_and_evaluations_both_ways(
    client: TestClient, database_url: str
) -> None:
    """Rows of every kind at the head; down to 0016 they are where that schema kept them (training
    columns in `jobs`, a Personalizer evaluation's status in its own row), and up again every answer
    is the same as before."""
    job = client.post("/v1/jobs", json={"environment": "hello_world", "epochs": 12, "seed": 5}).json()
    queued = client.post("/v1/jobs", json={"environment": "hello_world", "epochs": 3, "seed": 6}).json()
    assert client.post(f"/v1/jobs/{queued['id']}/cancel").status_code == 200
    policy = client.post("/v1/policies", json={"template": "hello_world", "min_probability": 0.05}).json()
    for _ in range(8):
        d = client.post(f"/v1/policies/{policy['id']}/decisions", json={"state": [1]}).json()
        client.post(f"/v1/decisions/{d['id']}/reward", json={"reward": float(d["heads"][0]["index"] == 1)})
    body = {"candidates": [{"kind": "current"}, {"kind": "uniform"}], "seed": 3}
    evaluation = client.post(f"/v1/policies/{policy['id']}/evaluations", json=body).json()
    window = {"startTime": "2026-01-01T00:00:00Z", "endTime": "2036-01-01T00:00:00Z", "policies": []}
    done = client.post("/personalizer/v1.0/evaluations", json={"name": "done", **window}).json()
    assert _work(database_url) == 3
    pending = client.post("/personalizer/v1.0/evaluations", json={"name": "pending", **window}).json()
    before = _answers(client, job["id"], evaluation["id"])
    assert before["job"]["status"] == "succeeded" and before["history"]["count"] == 12
    assert (
        before["evaluation"]["status"] == "succeeded" and before["evaluation"]["candidates"][0]["estimates"]
    )
    assert [e["status"] for e in before["personalizer"]] == ["pending", "completed"]

    downgrade(database_url, "0016")
    engine = create_engine(database_url)
    with engine.connect() as conn:
        trained = conn.execute(text("SELECT * FROM jobs WHERE id = :j"), {"j": job["id"]}).one()
        assert (trained.kind, trained.policy_id, trained.progress_epoch, trained.epochs, trained.seed) == (
            "training",
            job["policy_id"],
            12,
            12,
            5,
        )
        assert trained.elapsed_seconds == pytest.approx(before["job"]["elapsed_seconds"])
        assert conn.scalar(text("SELECT status FROM jobs WHERE id = :j"), {"j": queued["id"]}) == "cancelled"
        evaluated = conn.execute(text("SELECT * FROM jobs WHERE id = :j"), {"j": evaluation["id"]}).one()
        assert (evaluated.kind, evaluated.policy_id, evaluated.seed) == ("evaluation", policy["id"], 3)
        assert conn.scalar(text("SELECT count(*) FROM evaluations WHERE result IS NOT NULL")) == 1
        assert conn.scalar(text("SELECT count(*) FROM job_history WHERE job_id = :j"), {"j": job["id"]}) == 12
        assert conn.scalar(text("SELECT count(*) FROM job_executions")) == 2  # the Personalizer one went
        statuses = conn.execute(text("SELECT id, status FROM personalizer_evaluations")).all()
        assert dict(statuses) == {done["id"]: "completed", pending["id"]: "pending"}
    engine.dispose()

    upgrade(database_url)
    assert _answers(client, job["id"], evaluation["id"]) == before
    assert _diff(database_url) == []
    assert _work(database_url) == 1  # the pending Personalizer evaluation is a queue job again
    assert client.get(f"/personalizer/v1.0/evaluations/{pending['id']}").json()["status"] == "completed"


def test_the_arrays_by_output_migration_reorders_large_policies_and_back(
    client: TestClient, database_url: str
) -> None:
    """0024 stores the arrays of a policy above one page (512 numbers) by output, with its safe
    rollout's copies; down to 0023 they are in C order again (what that code reads), a small
    policy's bytes never move, and up again every answer is the same."""
    heads = [{"name": "action", "actions": [f"a{i}" for i in range(10)]}]
    large = client.post("/v1/policies", json={"features": 59, "bias": True, "heads": heads}).json()["id"]
    small = client.post("/v1/policies", json={"template": "puck_world"}).json()["id"]
    states = [[0.01 * (i + j) for i in range(59)] for j in range(6)]
    for policy, state in [(large, s) for s in states] + [(small, [40.0, 60.0, 250.0, 250.0])] * 3:
        d = client.post(f"/v1/policies/{policy}/decisions", json={"state": state}).json()
        assert client.post(f"/v1/decisions/{d['id']}/reward", json={"reward": 1.0}).status_code == 200
    original = client.get(f"/v1/policies/{large}/theta").json()
    promoted = client.post(f"/v1/policies/{large}/challengers", json={"start": "zeros"}).json()
    r = client.post(f"/v1/policies/{large}/challengers/{promoted['id']}/promote", json={"force": True})
    assert r.status_code == 200, r.text
    d = client.post(f"/v1/policies/{large}/decisions", json={"state": states[0]}).json()
    assert client.post(f"/v1/decisions/{d['id']}/reward", json={"reward": -1.0}).status_code == 200
    copy = {"start": "champion", "learner": {"kind": "softmax_regression"}}  # the champion's state too
    challenger = client.post(f"/v1/policies/{large}/challengers", json=copy).json()["id"]

    def answers() -> dict[str, Any]:
        return {
            "large": client.get(f"/v1/policies/{large}/theta").json(),
            "small": client.get(f"/v1/policies/{small}/theta").json(),
            "challenger": client.get(f"/v1/policies/{large}/challengers/{challenger}/theta").json(),
        }

    def stored() -> dict[str, Any]:
        engine = create_engine(database_url)
        with engine.connect() as conn:
            rows = {
                # ORDER BY: PostgreSQL returns a table's rows in storage order, which the migrations'
                # UPDATEs change (a row's new version goes elsewhere in the heap)
                "policies": conn.execute(
                    text("SELECT id, theta, learner_state FROM policies ORDER BY id")
                ).all(),
                "challengers": conn.execute(
                    text("SELECT id, theta, learner_state FROM challengers ORDER BY id")
                ).all(),
                "events": conn.execute(
                    text("SELECT previous_theta, previous_learner_state FROM rollout_events ORDER BY id")
                ).all(),
            }
        engine.dispose()
        return {k: [tuple(None if v is None else bytes(v) if not isinstance(v, str) else v for v in row)
                    for row in rows_] for k, rows_ in rows.items()}  # fmt: skip

    def c_order(theta: list[list[float]], state: dict[str, Any] | None) -> tuple[bytes, bytes | None]:
        array = np.asarray(theta, dtype="<f8")
        learner = None if state is None else LearnerState.from_dict(state, array.size).to_bytes()
        return array.tobytes(), learner

    before, at_head = answers(), stored()
    assert before["large"]["learner_state"] is not None and before["challenger"]["learner_state"] is not None
    downgrade(database_url, "0023")
    old = stored()
    policies = {row[0]: row[1:] for row in old["policies"]}
    assert policies[large] == c_order(before["large"]["theta"], before["large"]["learner_state"])
    assert policies[large] != {row[0]: row[1:] for row in at_head["policies"]}[large]  # it was reordered
    assert policies[small] == {row[0]: row[1:] for row in at_head["policies"]}[small]  # 12 numbers: as it was
    kept = {row[0]: row[1:] for row in old["challengers"]}[challenger]
    assert kept == c_order(before["challenger"]["theta"], before["challenger"]["learner_state"])
    ((previous, previous_state),) = old["events"]
    assert (previous, previous_state) == c_order(original["theta"], original["learner_state"])

    upgrade(database_url)
    assert stored() == at_head and answers() == before
    assert _diff(database_url) == []
    r = client.post(f"/v1/policies/{large}/rollback")  # restores the champion the promotion replaced
    assert r.status_code == 200, r.text
    restored = client.get(f"/v1/policies/{large}/theta").json()
    assert (restored["theta"], restored["learner_state"]) == (original["theta"], original["learner_state"])


def test_the_loop_rollout_migration_gives_a_loop_with_challengers_its_row(
    client: TestClient, database_url: str
) -> None:
    """0027 makes `loop_rollouts` a row for each loop with challengers, at the settings they were
    scored under until then: lower_vs_upper, 0.95, no guard, the widest range a challenger had
    widened its own to (each had one of its own before)."""
    import sqlalchemy as sa

    base = "/personalizer/v1.0"
    made = [
        client.post(f"{base}/challengers", json={"arguments": args}).json()["id"]
        for args in ("--cb_explore_adf", "--cb_explore_adf -b 12")
    ]
    downgrade(database_url, "0026")
    engine = create_engine(database_url)
    challengers = sa.table("challengers", sa.column("id", sa.String()), sa.column("score", sa.JSON()))
    with engine.begin() as conn:
        assert "loop_rollouts" not in inspect(conn).get_table_names()
        conn.execute(challengers.update().where(challengers.c.id == made[0]).values(score={"range": [-1, 1]}))
    upgrade(database_url)
    with engine.connect() as conn:
        rows = conn.execute(
            text("SELECT rule, confidence, reward_low, reward_high, reward_range_declared, guard_window "
                 "FROM loop_rollouts")
        ).all()  # fmt: skip
    engine.dispose()
    assert [tuple(r) for r in rows] == [("lower_vs_upper", 0.95, -1.0, 1.0, False, None)]
    assert client.get(f"{base}/safe-rollout").json()["rewardRange"] == [-1.0, 1.0]
    assert _diff(database_url) == []


def test_the_challenger_control_variates_migration_gives_the_defaults_both_ways(
    client: TestClient, database_url: str
) -> None:
    """0029 gives a challenger the policy's defaults (no baseline, no reward model) and an event no
    snapshot of them: down to 0028 a challenger's reward model and an event's kept baseline are
    dropped (that code has neither), up again the challenger has none and the event's rollback
    restores theta and the learner but keeps the policy's baseline and reward model, as it did."""
    policy = client.post(
        "/v1/policies", json={"template": "hello_world", "baseline": {"kind": "running_mean"}}
    ).json()["id"]
    for reward in (1.0, 0.0, 1.0):
        d = client.post(f"/v1/policies/{policy}/decisions", json={"state": [1.0]}).json()
        assert client.post(f"/v1/decisions/{d['id']}/reward", json={"reward": reward}).status_code == 200
    original = client.get(f"/v1/policies/{policy}/theta").json()
    body = {"learner": {"kind": "article"}, "reward_model": {"kind": "linear"}, "start": "zeros"}
    made = client.post(f"/v1/policies/{policy}/challengers", json=body).json()
    assert made["reward_model"]["kind"] == "linear"
    r = client.post(f"/v1/policies/{policy}/challengers/{made['id']}/promote", json={"force": True})
    assert r.status_code == 200, r.text
    promoted = client.get(f"/v1/policies/{policy}").json()
    assert promoted["reward_model"]["kind"] == "linear" and promoted["baseline"]["kind"] == "none"
    downgrade(database_url, "0028")
    engine = create_engine(database_url)
    columns = {
        t: {c["name"] for c in inspect(engine).get_columns(t)} for t in ("challengers", "rollout_events")
    }
    engine.dispose()
    assert "reward_model_kind" not in columns["challengers"]
    assert "previous_baseline" not in columns["rollout_events"]
    upgrade(database_url)
    assert _diff(database_url) == []
    again = client.get(f"/v1/policies/{policy}/challengers/{made['id']}").json()
    assert again["reward_model"]["kind"] == "none" and again["baseline"]["kind"] == "none"
    r = client.post(f"/v1/policies/{policy}/rollback")
    assert r.status_code == 200, r.text
    restored = client.get(f"/v1/policies/{policy}/theta").json()
    assert restored["theta"] == original["theta"] and restored["learner"] == original["learner"]
    assert restored["options"]["reward_model"]["kind"] == "linear"  # the policy's own, kept


def test_the_challenger_learning_rate_migration_gives_null_both_ways(
    client: TestClient, database_url: str
) -> None:
    """0030 gives a challenger and an event no learning rate: down to 0029 both columns are
    dropped (that code has neither), up again an article challenger shows null (it learns with the
    champion's alpha, as it did) and its promotion keeps the policy's; the older event's rollback
    restores theta and the learner and keeps the policy's alpha, as it did."""
    policy = client.post("/v1/policies", json={"template": "hello_world"}).json()["id"]
    original = client.get(f"/v1/policies/{policy}/theta").json()
    body = {"learner": {"kind": "article"}, "learning_rate": 0.7, "start": "zeros"}
    made = client.post(f"/v1/policies/{policy}/challengers", json=body).json()
    waiting = client.post(f"/v1/policies/{policy}/challengers", json={**body, "learning_rate": 0.3}).json()
    assert (made["learning_rate"], waiting["learning_rate"]) == (0.7, 0.3)
    r = client.post(f"/v1/policies/{policy}/challengers/{made['id']}/promote", json={"force": True})
    assert r.status_code == 200, r.text
    assert client.get(f"/v1/policies/{policy}").json()["learning_rate"] == 0.7
    downgrade(database_url, "0029")
    engine = create_engine(database_url)
    columns = {
        t: {c["name"] for c in inspect(engine).get_columns(t)} for t in ("challengers", "rollout_events")
    }
    engine.dispose()
    assert "learning_rate" not in columns["challengers"]
    assert "previous_learning_rate" not in columns["rollout_events"]
    upgrade(database_url)
    assert _diff(database_url) == []
    assert client.get(f"/v1/policies/{policy}/challengers/{waiting['id']}").json()["learning_rate"] is None
    r = client.post(f"/v1/policies/{policy}/rollback")
    assert r.status_code == 200, r.text
    restored = client.get(f"/v1/policies/{policy}/theta").json()
    assert restored["theta"] == original["theta"] and restored["learner"] == original["learner"]
    assert client.get(f"/v1/policies/{policy}").json()["learning_rate"] == 0.7  # the policy's own, kept
    r = client.post(f"/v1/policies/{policy}/challengers/{waiting['id']}/promote", json={"force": True})
    assert r.status_code == 200, r.text
    assert client.get(f"/v1/policies/{policy}").json()["learning_rate"] == 0.7


def test_the_challenger_migrations_keep_every_challengers_score_history_both_ways(
    client: TestClient, database_url: str
) -> None:
    """On SQLite a batch rebuild of `challengers` drops the old table, and with foreign keys on
    (service.db) that deletes every row referencing it: each challenger's score history
    (challenger_scores, ON DELETE CASCADE). Down from the head to 0025, where the history begins,
    and up again, a policy's challenger keeps every score row of its history."""
    policy = client.post("/v1/policies", json={"template": "hello_world"}).json()["id"]
    client.post(f"/v1/policies/{policy}/challengers", json={"learner": {"kind": "article"}})
    for _ in range(120):
        d = client.post(f"/v1/policies/{policy}/decisions", json={"state": [1.0]}).json()
        reward = 1.0 if d["heads"][0]["label"] == "middle" else 0.0
        assert client.post(f"/v1/decisions/{d['id']}/reward", json={"reward": reward}).status_code == 200
    every_50 = ScoreSchedule(every=50, seconds=3600.0, points=500)
    run(
        engine_for(database_url),
        Chore("rollout", 500, (partial(learn_and_score, clip=10.0, history=every_50),)),
    )

    def history() -> list[tuple[Any, ...]]:
        with engine_for(database_url, plain=True).connect() as conn:
            rows = conn.execute(
                text("SELECT id, challenger_id, seq, events FROM challenger_scores ORDER BY id")
            )
            return [tuple(r) for r in rows]

    kept = history()
    assert len(kept) == 2  # a point at 50 and at 100 events
    for revision in ("0029", "0028", "0027", "0026", "0025"):
        downgrade(database_url, revision)
        assert history() == kept, revision
    upgrade(database_url)
    assert history() == kept
    assert _diff(database_url) == []
