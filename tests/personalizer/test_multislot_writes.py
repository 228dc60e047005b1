"""A multi-slot event is written whole or not at all, and each slot is learned from exactly once:
partial rewards, then the default for the rest, under workers and clients racing."""

from __future__ import annotations

import asyncio
import threading
from datetime import timedelta
from typing import Any

import httpx
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import select, update

from service.chores.runner import run
from service.chores.schedule import worker_chores
from service.config import Settings
from service.db import make_engine, utcnow
from service.personalizer import ranks
from service.personalizer.models import PersonalizerLoop, PersonalizerSlotEvent
from service.personalizer.multislot import events
from service.personalizer.service import Personalizer
from service.writes.sql import WriteSql
from service.writes.transactions import WriterConnection
from tests.personalizer.conftest import configure
from tests.personalizer.multislot_helpers import SHAPES, slot_body, slot_event_count, slot_events

EVENTS = 30
WORKERS = 4
V11 = SHAPES[0][0]


def test_partial_rewards_then_the_default_for_the_rest_exactly_once_under_racing_workers(
    client: TestClient, loops: Personalizer, database_url: str
) -> None:
    """Each event's hero slot is rewarded by the client before its window closes; then four
    workers close the windows while two clients reward every event's side slot at the same time.
    Every slot is learned from once: by the client's reward or by the default, never both, and the
    loop counts exactly one update per slot."""
    configure(client, defaultReward=-1.0, rewardWaitTime="PT1S")
    ids = [f"race-{i}" for i in range(EVENTS)]
    for event_id in ids:
        assert client.post(f"{V11}/multislot/rank", json=slot_body(eventId=event_id)).status_code == 201
        hero = {"reward": [{"slotId": "hero", "value": 1.0}]}
        assert client.post(f"{V11}/multislot/events/{event_id}/reward", json=hero).status_code == 204
    engine = make_engine(database_url)
    chore = {c.name: c for c in worker_chores(Settings(database_url=database_url, default_reward_batch=4))}
    start = threading.Barrier(WORKERS + 2)
    errors: list[BaseException] = []

    def worker() -> None:
        start.wait()
        try:
            while run(engine, chore["default_rewards"]) > 0:
                pass
        except BaseException as exc:  # a deadlock or a lost update: the test reports it
            errors.append(exc)

    def client_rewards(order: list[str]) -> None:
        racing = Personalizer(engine)
        start.wait()
        try:
            for event_id in order:
                events.reward(racing, "", event_id, [("side", 0.5)])
        except BaseException as exc:
            errors.append(exc)

    threads = [threading.Thread(target=worker) for _ in range(WORKERS)]
    threads += [threading.Thread(target=client_rewards, args=(o,)) for o in (ids, ids[::-1])]
    _close_windows(loops)
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    engine.dispose()
    assert errors == []
    logged = slot_events(loops)
    assert all(e.applied_at is not None for e in logged.values())
    for event in logged.values():
        hero, side, foot = event.rewards
        assert (hero["applied"], hero["source"]) == (1.0, "client")
        assert (side["applied"], side["source"]) in ((0.5, "client"), (-1.0, "default"))
        assert (foot["applied"], foot["source"]) == (-1.0, "default")
        assert not any(r["open"] for r in event.rewards)
    with loops.sessions() as session:
        applied = session.scalar(select(PersonalizerLoop.rewards_applied))
    assert applied == 3 * EVENTS  # one update per slot, whoever applied it


def _close_windows(loops: Personalizer) -> None:
    """Every event's window closed (its due time moved into the past), as time passing would."""
    with loops.sessions.begin() as session:
        session.execute(update(PersonalizerSlotEvent).values(due_at=utcnow() - timedelta(seconds=1)))


def test_a_crash_between_the_ranks_compute_and_its_commit_leaves_nothing_half_logged(
    client: TestClient, loops: Personalizer, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The INSERT of the event (all its slots) has run when the transaction dies: nothing of it
    stays, the client is told it failed, and the eventId is free for the retry."""
    assert client.post(f"{V11}/multislot/rank", json=slot_body(eventId="before")).status_code == 201
    insert = ranks.insert_events

    def insert_then_crash(sql: WriteSql, rows: list[tuple[Any, ...]], statement: Any) -> set[tuple[str, str]]:
        inserted = insert(sql, rows, statement)
        assert inserted  # the rows are in the transaction...
        raise RuntimeError("the process died before COMMIT")  # ...which never commits

    monkeypatch.setattr(ranks, "insert_events", insert_then_crash)
    response = client.post(f"{V11}/multislot/rank", json=slot_body(eventId="lost"))
    assert response.status_code in (500, 503), response.text
    assert response.json()["error"]["code"] == "InternalServerError"
    monkeypatch.undo()
    assert set(slot_events(loops)) == {"before"}
    assert client.post(f"{V11}/multislot/rank", json=slot_body(eventId="lost")).status_code == 201


def test_a_failed_commit_is_answered_as_failed_and_logs_no_slot(
    client: TestClient, loops: Personalizer, monkeypatch: pytest.MonkeyPatch
) -> None:
    def fail(self: WriterConnection) -> None:
        raise RuntimeError("the disk went away during COMMIT")

    monkeypatch.setattr(WriterConnection, "commit", fail)
    response = client.post(f"{V11}/multislot/rank", json=slot_body(eventId="lost"))
    assert response.status_code == 503
    monkeypatch.undo()
    assert slot_event_count(loops) == 0


def test_concurrent_ranks_share_batches_and_each_is_logged_whole(
    client: TestClient, loops: Personalizer
) -> None:
    """Many multi-slot ranks in flight at once (the writer batches them with each other and with
    single-slot ranks); every answer is the event logged."""
    app = client.app

    async def main() -> list[dict[str, Any]]:
        transport = httpx.ASGITransport(app=app)
        async with httpx.AsyncClient(transport=transport, base_url="http://test") as http:
            calls = [http.post(f"{V11}/multislot/rank", json=slot_body(eventId=f"c{i}")) for i in range(60)]
            calls += [
                http.post("/personalizer/v1.0/rank", json={"actions": [{"id": "x", "features": []}]})
                for _ in range(20)
            ]
            answers = await asyncio.gather(*calls)
        assert all(a.status_code == 201 for a in answers)
        return [a.json() for a in answers[:60]]

    answered = asyncio.run(main())
    logged = slot_events(loops)
    assert len(logged) == 60
    for body in answered:
        event = logged[body["eventId"]]
        assert [event.actions[s["chosen"]]["id"] for s in event.slots] == [
            s["rewardActionId"] for s in body["slots"]
        ]
