"""The rank path's pieces (service/personalizer/ranks.py, learning.serve_many): the same answers as
one request at a time, the feature cache, and many concurrent ranks through the writer."""

from __future__ import annotations

import asyncio
import random
import re
import time
import uuid
from typing import Any

import httpx
import numpy as np
import orjson
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import func, select

from service.app import create_app
from service.config import Settings
from service.personalizer import learning, ranks
from service.personalizer.errors import PersonalizerError
from service.personalizer.models import ANONYMOUS_OWNER, PersonalizerEvent
from service.personalizer.service import Personalizer
from service.rl.hashing import FeatureError, HashedFeatures, flatten
from service.writes.transactions import WriterConnection
from tests.personalizer.conftest import BASE, rank_body

MATHS = learning.LoopMaths(
    bits=12, interactions=(("*", "*"),), learning_rate=0.5, objective="probability",
    baseline_kind="running_mean", baseline_rate=0.05, exploration_percentage=20.0,
)  # fmt: skip


def _equal(a: HashedFeatures, b: HashedFeatures) -> bool:
    return (
        a.namespaces == b.namespaces
        and all(np.array_equal(x, y) for x, y in zip(a.hashes, b.hashes, strict=True))
        and all(np.array_equal(x, y) for x, y in zip(a.values, b.values, strict=True))
    )


@pytest.mark.parametrize(
    "features",
    [
        [{"item": {"kind": "shoes", "price": 40}}],
        [{"item": {"price": 40.0}}],  # 40.0 and 40 are the same feature, under different keys
        {"a": [1, 2.5], "b": True, "c": False},
        [{"user": {"type": "nullable"}}],  # "null" in the text: not kept, read as it comes
        [{"n": None}, {"m": 1}],
    ],
)
def test_cached_hashed_features_are_those_read_afresh(features: Any) -> None:
    for _ in range(2):  # the second time from the cache
        assert _equal(ranks.hashed(features), HashedFeatures.of(flatten(features)))


def test_a_non_finite_number_is_refused_even_when_a_null_in_its_place_was_cached() -> None:
    ranks.hashed([{"k": None, "j": 1}])
    with pytest.raises(FeatureError, match="finite"):
        ranks.hashed([{"k": float("inf"), "j": 1}])
    with pytest.raises(FeatureError, match="finite"):
        ranks.hashed([{"k": float("nan"), "j": 1}])


def test_cached_arrays_cannot_be_changed_by_a_caller() -> None:
    features = ranks.hashed([{"item": {"kind": "locked"}}])
    with pytest.raises(ValueError, match="read-only"):
        features.hashes[0][0] = 1


def test_the_event_keeps_the_request_as_json_text() -> None:
    body = rank_body(excludedActions=["y"])
    request = ranks.RankRequest(body["contextFeatures"], body["actions"], ["y"], None, False)
    context, actions, excluded = ranks.prepare("", request).json
    assert orjson.loads(context) == body["contextFeatures"]
    assert actions == orjson.dumps(body["actions"]).decode()
    assert orjson.loads(excluded) == ["y"]
    odd = [
        {"features": [{"a": 1}], "id": "b"},
        {"id": "c", "features": [{"n": 2**70}]},
    ]  # other order, huge int
    request = ranks.RankRequest([], odd, [], None, False)
    assert orjson.loads(ranks.prepare("", request).json[1].replace(str(2**70), "0")) == [
        {"features": [{"a": 1}], "id": "b"}, {"id": "c", "features": [{"n": 0}]},
    ]  # fmt: skip


def test_phi_from_the_kept_side_of_the_actions_is_phi_made_afresh() -> None:
    featurizer = MATHS.featurizer
    for context in (
        [{"user": {"type": "a", "age": 3}}],
        [{"user": {"type": "b", "age": 5}}],
        [{"u": {"n": None}}],
    ):
        body = rank_body()
        request = ranks.RankRequest(context, body["actions"], [], None, False)
        for _ in range(2):  # the second time, the actions' side comes from the cache
            rank = ranks.prepare("", request)
            assert rank.actions_text is not None
            phi, fresh = ranks._phi(featurizer, rank), featurizer.rows(rank.context, rank.actions, rank.ids)
            assert phi.indices.tolist() == fresh.indices.tolist()
            assert phi.values.tolist() == fresh.values.tolist()
            assert phi.starts.tolist() == fresh.starts.tolist()


@pytest.mark.parametrize(
    "actions",
    [
        rank_body()["actions"],
        [{"id": "x", "features": [{"item": {"kind": "shoes", "price": 40}}, {"m": [1, 2.5]}]},
         {"id": "7", "features": [{"item": {"price": 40.0}}, {"b": True, "c": False}]}],
        [{"id": "n", "features": [{"u": {"n": None}}]}, {"id": "o", "features": [{"u": {"n": 1}}]}],
        [{"id": "big", "features": [{"n": 2**70}]}],  # orjson cannot write it: not kept
    ],
)  # fmt: skip
def test_a_logged_events_phi_through_the_rank_caches_is_phi_made_afresh(
    actions: list[dict[str, Any]],
) -> None:
    for context in ([{"user": {"type": "a", "age": 3}}], [{"u": {"n": None}}, {"v": {"w": "x"}}]):
        for _ in range(2):  # the second time, the actions' half comes from the caches
            rows = ranks.logged_rows(MATHS, context, actions)
            fresh = learning.rows_of(MATHS, context, actions)
            assert rows.indices.tolist() == fresh.indices.tolist()
            assert rows.values.tolist() == fresh.values.tolist()
            assert rows.starts.tolist() == fresh.starts.tolist()


def test_a_reward_of_an_event_whose_actions_were_offered_lately_does_not_hash_them_again(
    loops: Personalizer, monkeypatch: pytest.MonkeyPatch
) -> None:
    actions = [{"id": f"cached-{i}", "features": [{"item": {"rank": i, "kind": "logged"}}]} for i in range(4)]
    context = [{"user": {"type": "a"}}]
    request = ranks.RankRequest(context, actions, [], f"lately-{uuid.uuid4().hex}", False)
    event_id = loops.rank(ANONYMOUS_OWNER, request).event_id  # its actions hashed and kept
    version = loops.loop(ANONYMOUS_OWNER).version
    read: list[Any] = []
    original = HashedFeatures.of

    def counted(features: Any) -> HashedFeatures:
        read.append(features)
        return original(features)

    monkeypatch.setattr(HashedFeatures, "of", counted)  # the class's, wherever it is called from
    loops.reward(ANONYMOUS_OWNER, event_id, 1.0)
    assert loops.loop(ANONYMOUS_OWNER).version == version + 1  # learned from
    assert len(read) == 1  # the context alone: the event's actions came from the rank's caches


def _prepared(actions: list[dict[str, Any]]) -> ranks.PreparedRank:
    return ranks.prepare("", ranks.RankRequest([{"user": {"type": "a"}}], actions, [], None, False))


def _fresh(rank: ranks.PreparedRank, actions: list[dict[str, Any]]) -> None:
    """`rank`'s actions are those read afresh, and so is its phi."""
    assert len(rank.actions) == len(actions)
    for kept, action in zip(rank.actions, actions, strict=True):
        assert _equal(kept, HashedFeatures.of(flatten(action["features"])))
    featurizer = MATHS.featurizer
    fresh = featurizer.rows(
        HashedFeatures.of(flatten(rank_body()["contextFeatures"])),
        [HashedFeatures.of(flatten(a["features"])) for a in actions],
        [a["id"] for a in actions],
    )
    phi = ranks._phi(featurizer, rank)
    assert (phi.indices.tolist(), phi.values.tolist()) == (fresh.indices.tolist(), fresh.values.tolist())


def test_an_offered_set_is_kept_by_its_whole_text_and_a_changed_one_is_read_afresh() -> None:
    def item(k: int, price: float) -> list[dict[str, Any]]:
        return [{"item": {"price": price, "kind": f"k{k}"}}]

    offer = [{"id": f"kept-{k}", "features": item(k, k + 1.5)} for k in range(4)]
    first = _prepared(offer)
    again = _prepared([{"id": f"kept-{k}", "features": item(k, k + 1.5)} for k in range(4)])  # equal objects
    assert again.actions_text == first.actions_text
    assert all(a is b for a, b in zip(again.actions, first.actions, strict=True))  # from the cache
    _fresh(again, offer)
    one_feature = [*offer[:2], {"id": "kept-2", "features": item(2, 9.0)}, offer[3]]
    one_id = [*offer[:3], {"id": "other", "features": offer[3]["features"]}]
    integer = [*offer[:3], {"id": "kept-3", "features": item(3, 4)}]  # 4, not 4.5
    fewer = offer[:3]
    for changed in (one_feature, one_id, integer, fewer):
        rank = _prepared(changed)
        assert rank.actions_text != first.actions_text
        _fresh(rank, changed)
        _fresh(_prepared(changed), changed)  # and from the cache, the second time


def test_a_non_finite_feature_is_refused_even_when_the_set_with_a_null_in_its_place_was_served() -> None:
    offer = [{"id": "a", "features": [{"p": None, "q": 1.0}]}, {"id": "b", "features": [{"q": 2.0}]}]
    for _ in range(2):
        _fresh(_prepared(offer), offer)
    for bad in (float("nan"), float("inf"), -float("inf")):
        with pytest.raises(PersonalizerError, match="finite"):
            _prepared([{"id": "a", "features": [{"p": bad, "q": 1.0}]}, offer[1]])
    quoted = [{"id": "a", "features": [{"p": "null"}]}, offer[1]]  # "null" in a string: read as it comes
    for _ in range(2):
        _fresh(_prepared(quoted), quoted)


def test_an_offered_set_with_a_text_too_long_to_keep_is_read_afresh_each_time() -> None:
    long = [
        {"id": "a", "features": [{"t": "x" * ranks.OFFERED_MAX_TEXT}]},
        {"id": "b", "features": [{"n": 1}]},
    ]
    rank = _prepared(long)
    assert rank.actions_text is not None and len(rank.actions_text) > ranks.OFFERED_MAX_TEXT
    _fresh(rank, long)
    assert rank.actions_text not in ranks._OFFERED._items


def test_an_offered_set_orjson_cannot_write_is_read_action_by_action() -> None:
    huge = [{"id": "a", "features": [{"n": 2**70}]}, {"id": "b", "features": [{"n": 1}]}]
    rank = _prepared(huge)
    assert rank.actions_text is None
    _fresh(rank, huge)
    assert orjson.loads(rank.json[1].replace(str(2**70), "0"))[0]["features"] == [{"n": 0}]


def test_serving_many_requests_together_gives_each_what_it_gets_alone() -> None:
    rng = random.Random(3)
    theta = np.random.default_rng(4).normal(size=1 << MATHS.bits)
    context = ranks.hashed([{"user": {"type": "a", "age": 3}}])
    prepared = []
    for n in range(30):
        k = rng.choice([2, 3, 5])
        actions = [ranks.hashed({"item": {"kind": f"k{j}", "price": j + 1}}) for j in range(k)]
        allowed = np.array([rng.random() < 0.7 for _ in range(k)])
        allowed[0] = True
        rows = MATHS.featurizer.rows(context, actions, [f"a{j}" for j in range(k)])
        prepared.append((rows, allowed, f"event-{n}"))
    for mode in (learning.ONLINE, learning.APPRENTICE):
        together = learning.serve_many(
            MATHS, theta, [p[0] for p in prepared], [p[1] for p in prepared], mode, [p[2] for p in prepared]
        )
        for (rows, allowed, event_id), served in zip(prepared, together, strict=True):
            alone = learning.serve(MATHS, theta, rows, allowed, mode, event_id)
            assert served.probabilities.tolist() == alone.probabilities.tolist()
            assert (served.chosen, served.probability, served.order) == (
                alone.chosen,
                alone.probability,
                alone.order,
            )
            assert (served.policy_choice, served.min_probability) == (
                alone.policy_choice,
                alone.min_probability,
            )
            expected = _reference(
                rows.dot(theta), allowed, alone.min_probability, learning.event_draw(event_id), mode
            )
            assert (served.chosen, np.round(served.probabilities, 12).tolist(), served.order) == expected


def _reference(
    z: np.ndarray, allowed: np.ndarray, floor: float, u: float, mode: str
) -> tuple[int, list[float], list[int]]:
    """The ranking computed directly: the masked softmax with its floor, inverse CDF at `u` (or the
    first allowed action), then the others by (excluded, probability, the policy's, position)."""
    e = np.where(allowed, np.exp(z - z[allowed].max()), 0.0)
    policy = np.where(allowed, (1 - allowed.sum() * floor) * e / e.sum() + floor, 0.0)
    if mode == learning.ONLINE:
        chosen = int(np.flatnonzero(np.cumsum(policy) > u)[0])
        shown = policy
    else:
        chosen = int(np.flatnonzero(allowed)[0])
        shown = np.where(np.arange(len(z)) == chosen, 1.0, 0.0)
    others = sorted(
        (i for i in range(len(z)) if i != chosen), key=lambda i: (not allowed[i], -shown[i], -policy[i], i)
    )
    return chosen, np.round(shown, 12).tolist(), [chosen, *others]


def _count(loops: Personalizer) -> int:
    with loops.sessions() as session:
        return int(session.scalar(select(func.count()).select_from(PersonalizerEvent)) or 0)


def test_many_concurrent_ranks_each_answered_event_is_logged_exactly_once(
    database_url: str, loops: Personalizer
) -> None:
    """200 ranks at once through the ASGI app (the writer batches them), a tenth of them repeating
    an eventId: every 201 is one committed event with what was answered, every repeat a 400."""
    app = create_app(Settings(database_url=database_url))
    bodies = [rank_body(eventId=f"c{i % 180}") for i in range(200)]

    async def run() -> list[httpx.Response]:
        async with app.router.lifespan_context(app):
            transport = httpx.ASGITransport(app=app)
            async with httpx.AsyncClient(transport=transport, base_url="http://test") as client:
                return list(await asyncio.gather(*(client.post(f"{BASE}/rank", json=b) for b in bodies)))

    responses = asyncio.run(run())
    answered = [r.json() for r in responses if r.status_code == 201]
    refused = [r for r in responses if r.status_code != 201]
    assert len(answered) == 180 and len(refused) == 20
    assert all(r.status_code == 400 and "already used" in r.json()["error"]["message"] for r in refused)
    with loops.sessions() as session:
        events = {e.event_id: e for e in session.scalars(select(PersonalizerEvent))}
    assert len(events) == 180 == _count(loops)
    for body in answered:
        event = events[body["eventId"]]
        assert event.ranking == body["ranking"]
        assert event.actions[event.chosen]["id"] == body["rewardActionId"]


def test_generated_event_ids_are_uuids_of_version_7_in_the_order_they_were_made(
    client: TestClient, loops: Personalizer
) -> None:
    """A rank without an eventId gets 32 hex characters, a time-ordered UUID (the events' key index
    is then written at its end, not at random places), each later one greater, whether made in one
    millisecond or across several; an eventId given is kept as it is."""
    made = [ranks.new_event_id() for _ in range(2_000)]
    assert made == sorted(made) and len(set(made)) == len(made)
    answered = []
    for _ in range(3):
        answered.append(client.post(f"{BASE}/rank", json=rank_body()).json()["eventId"])
    assert answered == sorted(answered)
    for event_id in (*made[:3], *answered):
        assert re.fullmatch("[0-9a-f]{32}", event_id)
        assert (uuid.UUID(event_id).version, uuid.UUID(event_id).variant) == (7, uuid.RFC_4122)
        assert abs((uuid.UUID(event_id).int >> 80) - time.time() * 1000) < 60_000  # its time, in ms
    assert client.post(f"{BASE}/rank", json=rank_body(eventId="mine")).json()["eventId"] == "mine"
    with loops.sessions() as session:
        logged = sorted(session.scalars(select(PersonalizerEvent.event_id)))
    assert logged == sorted([*answered, "mine"])


def test_the_synchronous_rank_and_the_route_serve_the_same_event_alike(
    client: TestClient, loops: Personalizer
) -> None:
    """Personalizer.rank (a transaction of its own) and the route (the writer's batch) run the same
    code: the same event id on two fresh loops of the same theta gets the same answer."""
    body = client.post(f"{BASE}/rank", json=rank_body(eventId="same")).json()
    request = ranks.RankRequest(
        context=rank_body()["contextFeatures"], actions=rank_body()["actions"], excluded=[], event_id="same",
        defer_activation=False,
    )  # fmt: skip
    result = loops.rank("another-owner", request)
    assert (result.ranking, result.reward_action_id) == (body["ranking"], body["rewardActionId"])


def test_a_rank_whose_commit_fails_is_answered_as_failed_and_leaves_no_event(
    client: TestClient, loops: Personalizer, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The answer is made from the writer's outcome, which exists only once COMMIT returned: a 201
    cannot precede its commit, and a failed commit is rolled back and answered as a failure."""
    assert client.post(f"{BASE}/rank", json=rank_body(eventId="before")).status_code == 201

    def fail(self: WriterConnection) -> None:
        raise RuntimeError("the disk went away during COMMIT")

    monkeypatch.setattr(WriterConnection, "commit", fail)
    response = client.post(f"{BASE}/rank", json=rank_body(eventId="lost"))
    assert response.status_code == 503
    assert response.json()["error"]["code"] == "InternalServerError"
    monkeypatch.undo()
    assert _count(loops) == 1  # "lost" was rolled back
    assert client.post(f"{BASE}/rank", json=rank_body(eventId="lost")).status_code == 201  # its id is free
    assert _count(loops) == 2
