"""A loop deleted under a running API (its rows gone, as a restore of an older database leaves it)."""

from __future__ import annotations

from fastapi.testclient import TestClient
from sqlalchemy import delete, func, select

from service.personalizer.models import PersonalizerEvent, PersonalizerLoop
from service.personalizer.service import Personalizer
from tests.personalizer.conftest import BASE, rank_body


def test_a_rank_on_a_loop_deleted_under_the_api_creates_it_anew_and_is_logged_once(
    client: TestClient, loops: Personalizer
) -> None:
    assert client.post(f"{BASE}/rank", json=rank_body(eventId="before")).status_code == 201
    with loops.sessions() as session, session.begin():  # the API process still knows the loop
        session.execute(delete(PersonalizerEvent))
        session.execute(delete(PersonalizerLoop))

    response = client.post(f"{BASE}/rank", json=rank_body(eventId="after"))

    assert response.status_code == 201, response.text
    assert response.json()["eventId"] == "after"
    with loops.sessions() as session:
        assert session.scalar(select(func.count()).select_from(PersonalizerLoop)) == 1
        assert session.scalars(select(PersonalizerEvent.event_id)).all() == ["after"]
