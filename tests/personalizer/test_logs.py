"""`GET logs/properties`, `DELETE logs`, `GET apprentice`, and the retention chore."""

from __future__ import annotations

import argparse
from datetime import timedelta

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import select, update

from service.auth.cli import run as keys_cli
from service.auth.keys import create_key
from service.chores.runner import once, run
from service.chores.schedule import WORKER_CHORES, run_chores, worker_chores
from service.config import Settings
from service.db import make_sessionmaker, transaction, utcnow
from service.personalizer.chores import apply_due_rewards, delete_expired_events
from service.personalizer.logs import loops_by_owner
from service.personalizer.models import PersonalizerEvent, PersonalizerLoop
from service.personalizer.service import Personalizer
from tests.personalizer.conftest import BASE, configure, rank_body


def _event_ids(loops: Personalizer) -> set[str]:
    with loops.sessions() as session:
        return set(session.scalars(select(PersonalizerEvent.event_id)))


def _age(loops: Personalizer, event_id: str, days: float) -> None:
    with transaction(loops.sessions) as session:
        session.execute(
            update(PersonalizerEvent)
            .where(PersonalizerEvent.event_id == event_id)
            .values(created_at=utcnow() - timedelta(days=days))
        )


def test_log_properties_give_the_date_range_of_the_kept_events(client: TestClient) -> None:
    assert client.get(f"{BASE}/logs/properties").json() == {"dateRange": {"from": None, "to": None}}
    client.post(f"{BASE}/rank", json=rank_body(eventId="a"))
    client.post(f"{BASE}/rank", json=rank_body(eventId="b"))
    span = client.get(f"{BASE}/logs/properties").json()["dateRange"]
    assert span["from"] is not None and span["from"] < span["to"]
    assert span["from"].endswith("Z")


def test_delete_logs_removes_every_event_even_open_ones_and_keeps_what_theta_learned(
    client: TestClient, loops: Personalizer
) -> None:
    client.post(f"{BASE}/rank", json=rank_body(eventId="closed"))
    client.post(f"{BASE}/events/closed/reward", json={"value": 1.0})
    client.post(f"{BASE}/rank", json=rank_body(eventId="open"))
    client.post(f"{BASE}/rank", json=rank_body(eventId="deferred", deferActivation=True))
    learned = client.get(f"{BASE}/model").json()["theta"]
    assert client.delete(f"{BASE}/logs").status_code == 204
    assert _event_ids(loops) == set()
    assert client.get(f"{BASE}/logs/properties").json()["dateRange"] == {"from": None, "to": None}
    late = client.post(f"{BASE}/events/open/reward", json={"value": 1.0})
    assert late.status_code == 404 and late.json()["error"]["code"] == "ResourceNotFound"
    assert client.get(f"{BASE}/model").json()["theta"] == learned
    assert client.post(f"{BASE}/rank", json=rank_body(eventId="closed")).status_code == 201  # id free again


def test_retention_deletes_old_closed_events_and_keeps_open_ones_until_they_close(
    client: TestClient, loops: Personalizer
) -> None:
    configure(client, logRetentionDays=30, rewardWaitTime="PT1H")
    for event_id in ("old-rewarded", "old-open", "old-deferred", "new-rewarded"):
        client.post(
            f"{BASE}/rank", json=rank_body(eventId=event_id, deferActivation=event_id == "old-deferred")
        )
    client.post(f"{BASE}/events/old-rewarded/reward", json={"value": 1.0})
    client.post(f"{BASE}/events/new-rewarded/reward", json={"value": 1.0})
    for event_id in ("old-rewarded", "old-open", "old-deferred"):
        _age(loops, event_id, 31)
    assert once(loops.engine, delete_expired_events, 100) == 2
    # old-open is still in its reward window (it was activated an hour ago at most): kept
    assert _event_ids(loops) == {"old-open", "new-rewarded"}
    # Its window closed but no worker applied the default yet: still kept; once applied, deleted.
    later = utcnow() + timedelta(hours=2)
    assert once(loops.engine, delete_expired_events, 100, now=later) == 0
    assert once(loops.engine, apply_due_rewards, 10, now=later) == 1
    assert once(loops.engine, delete_expired_events, 100, now=later) == 1
    assert _event_ids(loops) == {"new-rewarded"}


def test_retention_of_minus_one_keeps_every_event(client: TestClient, loops: Personalizer) -> None:
    configure(client, logRetentionDays=-1)
    client.post(f"{BASE}/rank", json=rank_body(eventId="ancient"))
    client.post(f"{BASE}/events/ancient/reward", json={"value": 1.0})
    _age(loops, "ancient", 3650)
    assert once(loops.engine, delete_expired_events, 100) == 0
    assert _event_ids(loops) == {"ancient"}


def test_retention_deletes_in_batches_until_none_is_left(client: TestClient, loops: Personalizer) -> None:
    configure(client, logRetentionDays=1)
    for i in range(5):
        client.post(f"{BASE}/rank", json=rank_body(eventId=f"e{i}"))
        client.post(f"{BASE}/events/e{i}/reward", json={"value": 0.0})
        _age(loops, f"e{i}", 2)
    assert once(loops.engine, delete_expired_events, 2) == 2
    assert once(loops.engine, delete_expired_events, 2) == 2
    assert once(loops.engine, delete_expired_events, 2) == 1
    assert _event_ids(loops) == set()


def test_apprentice_agreement_counts_the_events_where_the_policy_chose_the_baseline(
    client: TestClient, loops: Personalizer
) -> None:
    empty = client.get(f"{BASE}/apprentice").json()
    assert (empty["events"], empty["agreementRate"]) == (0, None)
    assert (empty["rewardedEvents"], empty["baselineAverageReward"]) == (0, None)
    for i in range(10):  # online first: the policy learns to prefer y, which is not the baseline (x)
        body = client.post(f"{BASE}/rank", json=rank_body(eventId=f"o{i}")).json()
        client.post(
            f"{BASE}/events/o{i}/reward", json={"value": 1.0 if body["rewardActionId"] == "y" else 0.0}
        )
    configure(client, learningMode="Apprentice")
    for i in range(8):
        client.post(f"{BASE}/rank", json=rank_body(eventId=f"a{i}"))
        client.post(f"{BASE}/events/a{i}/reward", json={"value": 1.0 if i % 2 else 0.5})
    with loops.sessions() as session:
        events = list(
            session.scalars(select(PersonalizerEvent).where(PersonalizerEvent.learning_mode == "Apprentice"))
        )
    agreed = sum(e.policy_choice == e.chosen for e in events)
    report = client.get(f"{BASE}/apprentice").json()
    assert report["learningMode"] == "Apprentice"
    assert (report["events"], report["agreements"], report["rewardedEvents"]) == (
        8,
        agreed,
        8,
    )  # online ones not counted
    assert report["agreementRate"] == agreed / 8
    assert report["baselineAverageReward"] == pytest.approx(0.75)
    future = (utcnow() + timedelta(days=1)).isoformat().replace("+00:00", "Z")
    assert client.get(f"{BASE}/apprentice", params={"startTime": future}).json()["events"] == 0
    backwards = client.get(
        f"{BASE}/apprentice", params={"startTime": future, "endTime": "2020-01-01T00:00:00Z"}
    )
    assert backwards.status_code == 400


def test_keys_list_names_each_keys_personalizer_loop(
    database_url: str, loops: Personalizer, capsys: pytest.CaptureFixture[str]
) -> None:
    with transaction(make_sessionmaker(loops.engine)) as session:
        shop, idle = create_key(session, "shop"), create_key(session, "idle")
    from service.app import create_app

    with TestClient(create_app(Settings(database_url=database_url, auth="required"))) as client:
        ranked = client.post(
            f"{BASE}/rank", json=rank_body(), headers={"Ocp-Apim-Subscription-Key": shop.token}
        )
        assert ranked.status_code == 201
    with loops.sessions() as session:
        loop_id = session.scalars(
            select(PersonalizerLoop.id).where(PersonalizerLoop.owner == shop.key.id)
        ).one()
        assert loops_by_owner(session) == {shop.key.id: loop_id}
    assert keys_cli(argparse.Namespace(keys_command="list"), database_url, loops_of=loops_by_owner) == 0
    lines = {line.split()[0]: line for line in capsys.readouterr().out.splitlines()[1:]}
    assert loop_id in lines[f"pgs_{shop.key.id}"]
    assert lines[f"pgs_{idle.key.id}"].split()[-2:] == ["-", "-"]  # no loop, not revoked


def test_the_workers_run_the_retention_chore_until_no_expired_event_is_left(
    client: TestClient, loops: Personalizer, database_url: str
) -> None:
    settings = Settings(database_url=database_url, retention_batch=2)
    retention = {chore.name: chore for chore in worker_chores(settings)}["retention"]
    assert run_chores in WORKER_CHORES and delete_expired_events in retention.sweeps
    configure(client, logRetentionDays=1)
    for i in range(5):
        client.post(f"{BASE}/rank", json=rank_body(eventId=f"c{i}"))
        client.post(f"{BASE}/events/c{i}/reward", json={"value": 1.0})
        _age(loops, f"c{i}", 2)
    assert run(loops.engine, retention) == 5
    assert _event_ids(loops) == set()


def test_apprentice_events_with_no_reward_yet_have_no_average_reward(client: TestClient) -> None:
    configure(client, learningMode="Apprentice")
    for i in range(3):
        assert client.post(f"{BASE}/rank", json=rank_body(eventId=f"a{i}")).status_code == 201
    report = client.get(f"{BASE}/apprentice").json()
    assert (report["events"], report["rewardedEvents"], report["baselineAverageReward"]) == (3, 0, None)
