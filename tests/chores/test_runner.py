"""The chore runner: batches until a short one, the total it returns, batch sizes from Settings,
a failing chore that does not stop the round, and parents' counts added in id order."""

from __future__ import annotations

import logging
from collections import Counter
from datetime import timedelta
from typing import Any

import pytest
from sqlalchemy import Engine, event, func, insert, select
from sqlalchemy.orm import Session

from service.chores.runner import Chore, run, run_all
from service.chores.schedule import worker_chores
from service.config import Settings
from service.db import add_counts, make_engine, make_sessionmaker, transaction, utcnow
from service.idempotency.models import IdempotencyKey
from service.idempotency.store import prune_expired
from service.personalizer.chores import (
    apply_due_rewards,
    apply_due_slot_rewards,
    delete_expired_events,
    guard_loops,
)
from service.personalizer.chores import learn_and_score as learn_loop_challengers
from service.policies.defaults import apply_due_defaults
from service.policies.models import Policy
from service.policies.retention import prune_closed_decisions
from service.rollout.chore import guard_champions, learn_and_score
from service.rollout.score_history import prune_score_history

keys = IdempotencyKey.__table__


def expired_keys(engine: Engine, n: int, prefix: str) -> None:
    past = utcnow() - timedelta(hours=1)
    rows = [
        {"owner": "", "key": f"{prefix}{i}", "fingerprint": "f", "request": "POST /v1/policies", "token": "t",
         "locked_until": past, "created_at": past, "expires_at": past + timedelta(seconds=i)}
        for i in range(n)
    ]  # fmt: skip
    with engine.begin() as conn:
        conn.execute(insert(keys), rows)


def key_count(engine: Engine) -> int:
    with engine.connect() as conn:
        return int(conn.execute(select(func.count()).select_from(keys)).scalar_one())


@pytest.fixture
def engine(database_url: str) -> Any:
    engine = make_engine(database_url)
    yield engine
    engine.dispose()


def test_a_chore_runs_batches_until_a_short_one_and_returns_the_total(engine: Engine) -> None:
    sessions = make_sessionmaker(engine)
    commits: list[int] = []
    event.listen(sessions, "after_commit", lambda _session: commits.append(key_count(engine)))
    pruning = Chore("idempotency_keys", 5, (prune_expired,))

    expired_keys(engine, 12, "a")
    assert run(sessions, pruning) == 12
    assert commits == [7, 2, 0]  # 5, 5, then 2 < 5: done
    commits.clear()
    expired_keys(engine, 10, "b")
    assert run(sessions, pruning) == 10
    assert commits == [5, 0, 0]  # a full last batch is followed by an empty one, which ends it
    commits.clear()
    assert run(sessions, pruning) == 0
    assert commits == [0]


def test_every_batch_size_comes_from_settings(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("PGS_DEFAULT_REWARD_BATCH", "7")
    monkeypatch.setenv("PGS_EPISODE_ABANDON_BATCH", "4")
    monkeypatch.setenv("PGS_RETENTION_BATCH", "3")
    monkeypatch.setenv("PGS_ROLLOUT_BATCH", "6")
    chores = {chore.name: chore for chore in worker_chores(Settings())}
    assert {name: chore.batch for name, chore in chores.items()} == {
        "default_rewards": 7, "rollout": 6, "abandonment": 4, "retention": 3, "idempotency_keys": 3,
    }  # fmt: skip
    rollout = chores["rollout"].sweeps
    # a loop's challengers, then its guard: the third and fourth
    sweeps = [learn_and_score, guard_champions, learn_loop_challengers, guard_loops]
    assert [getattr(s, "func", s) for s in rollout] == sweeps
    # One chore per kind, serving both APIs: the Personalizer events' retention takes
    # PGS_RETENTION_BATCH too (it had a constant of its own, 5,000).
    assert chores["default_rewards"].sweeps == (apply_due_defaults, apply_due_rewards, apply_due_slot_rewards)
    retention = chores["retention"].sweeps
    assert [getattr(s, "func", s) for s in retention] == [
        prune_closed_decisions, delete_expired_events, prune_score_history,
    ]  # fmt: skip


def test_a_failing_chore_is_logged_and_the_other_chores_still_run(
    engine: Engine, caplog: pytest.LogCaptureFixture
) -> None:
    def broken(session: Session, batch: int) -> int:
        raise RuntimeError("this chore is broken")

    expired_keys(engine, 3, "c")
    with caplog.at_level(logging.INFO, logger="service.chores"):
        done = run_all(
            engine, [Chore("broken", 5, (broken,)), Chore("idempotency_keys", 5, (prune_expired,))]
        )
    assert done == 3 and key_count(engine) == 0
    messages = [r.getMessage() for r in caplog.records]
    assert any("chore broken failed (this chore is broken)" in m for m in messages)
    assert "chore idempotency_keys: 3 in" in " ".join(messages)


def test_parents_counts_are_added_one_parent_at_a_time_in_id_order(engine: Engine) -> None:
    ids = [f"policy-{i:02d}" for i in range(10)]
    updated: list[str] = []

    def record(_conn: Any, _cursor: Any, statement: str, parameters: Any, *_: Any) -> None:
        if statement.startswith("UPDATE policies"):
            values = parameters.values() if isinstance(parameters, dict) else parameters
            updated.extend(p for p in values if isinstance(p, str))  # the id; the count is an int

    event.listen(engine, "before_cursor_execute", record)
    with transaction(make_sessionmaker(engine)) as session:  # no such policies: the order is the point
        add_counts(session, Policy.__table__.c.pruned_decisions, Counter({i: 1 for i in reversed(ids)}))
    assert updated == ids
