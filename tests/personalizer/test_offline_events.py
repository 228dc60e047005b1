"""The offline evaluation's reader of logged events (service/personalizer/offline_events.py) makes
what the loop's own readings make: ``flatten`` then ``HashedFeatures.of`` for a context, the served
ranking and the mask of each offered action, whatever texts it has seen before."""

from __future__ import annotations

import gc
import json
import math
import random
from datetime import UTC, datetime, timedelta
from typing import Any

import numpy as np
import orjson
import pytest

from service.personalizer.offline import YOUNG_COLLECTIONS_EVERY, CandidateSpec, evaluate_events
from service.personalizer.offline_events import _NO_FORM, EventReader, EventRows, LoggedEvent
from service.rl.hashing import FeatureError, HashedFeatures, flatten

START = datetime(2026, 3, 1, tzinfo=UTC)


def _value(rng: random.Random, depth: int) -> Any:
    r = rng.random()
    if r < 0.25:
        return rng.choice(["x", "y", "z=1", ""])
    if r < 0.5:
        return rng.choice([0, 0.0, -0.0, 1, 2.5, -3, 10**20, 1e-300])
    if r < 0.6:
        return rng.choice([True, False, None])
    if r < 0.7:
        return rng.choice([[1.0, 0.0, 2.0], ["p", "q"], [{"a": 1.0}], []])
    if r < 0.9 and depth < 2:
        return {f"{rng.choice('abc')}{i}": _value(rng, depth + 1) for i in range(rng.randint(0, 3))}
    return rng.random()


def _context(rng: random.Random) -> Any:
    items = [
        {f"{rng.choice(['u', 'v', 'w', ''])}{i}": _value(rng, 0) for i in range(rng.randint(0, 3))}
        for _ in range(rng.randint(0, 3))
    ]
    return items[0] if items and rng.random() < 0.2 else items


def _grouped(features: HashedFeatures) -> tuple[Any, list[int], list[float]]:
    return (
        features.shape,
        [int(h) for hashes in features.hashes for h in hashes],
        [float(v) for values in features.values for v in values],
    )


def test_a_context_is_read_as_flatten_and_hashed_features_read_it() -> None:
    rng = random.Random(4)
    reader = EventReader(START, timedelta(days=1), served=False)
    contexts = [_context(rng) for _ in range(3000)]
    contexts += [[{"u": {"bad": math.nan}}], [{"u": {"bad": [math.inf]}}], [{"n": math.nan}], ["text"]]
    read = 0
    for context in contexts:
        text = json.dumps(context)
        try:
            want = _grouped(HashedFeatures.of(flatten(context)))
        except FeatureError:
            with pytest.raises(FeatureError):
                reader._context(text)
            continue
        got = reader._context(text)
        assert (got.shape, got.hashes, got.values) == want, context
        read += 1
    assert read > 2500
    fast = sum(reader._features(c) is not None for c in contexts)  # the common shape, read without flatten
    assert 1000 < fast < read, fast


def _event(rng: random.Random, t: int) -> LoggedEvent:
    ids = rng.choice([["x", "y", "z"], ["x", "w"], ["a", "b", "c", "d"]])
    excluded = rng.choice([[], [ids[0]], [ids[-1], "not offered"]])
    served = {i: 0.0 if i in excluded else rng.random() for i in ids}
    ranking = [{"id": i, "probability": p} for i, p in sorted(served.items(), key=lambda kv: -kv[1])]
    return LoggedEvent(
        created_at=START + timedelta(hours=7 * t),
        context=[{"u": {"age": rng.random(), "kind": rng.choice("ab")}}]
        if t % 9
        else [{"u": {"x": math.nan}}],
        actions=[{"id": i, "features": [{"topic": i}]} for i in ids],
        excluded=excluded,
        ranking=ranking[:-1] if t % 5 == 0 else ranking,  # a ranking that leaves an action out: 0
        chosen=rng.randrange(len(ids)),
        probability=0.5,
        reward=rng.random(),
    )


def test_a_chunk_holds_each_kept_events_actions_mask_ranking_and_day_as_the_loop_reads_them() -> None:
    rng = random.Random(5)
    events = [_event(rng, t) for t in range(200)]
    reader = EventReader(START, timedelta(days=1), served=True)
    kept, ids = [], {}
    for lo in range(0, len(events), 64):  # the same action sets and exclusions again and again
        chunk, skipped = reader.chunk(EventRows.of(events[lo : lo + 64]))
        assert chunk is not None
        batch = [e for e in events[lo : lo + 64] if not math.isnan(e.context[0]["u"].get("x", 0.0))]
        assert skipped == 64 - len(batch) if lo + 64 <= 200 else skipped == len(events[lo:]) - len(batch)
        kept += batch
        for i, e in enumerate(batch):
            lo_i, hi_i = int(chunk.offsets[i]), int(chunk.offsets[i + 1])
            by_id = {str(r["id"]): float(r["probability"]) for r in e.ranking}
            action_ids = [str(a["id"]) for a in e.actions]
            assert chunk.served is not None
            assert chunk.served[lo_i:hi_i].tolist() == [by_id.get(a, 0.0) for a in action_ids]
            assert chunk.allowed[lo_i:hi_i].tolist() == [a not in set(e.excluded) for a in action_ids]
            assert chunk.groups[lo_i:hi_i].tolist() == [ids.setdefault(a, len(ids)) for a in action_ids]
            assert int(chunk.chosen[i]) == lo_i + e.chosen
            assert int(chunk.day[i]) == (e.created_at - START) // timedelta(days=1)
            assert _grouped(chunk.context_of(i)) == _grouped(HashedFeatures.of(flatten(e.context)))
    assert reader.ids == ids and len(kept) < len(events)


def test_the_logs_rows_and_the_events_as_objects_make_the_same_chunk() -> None:
    """The rows as SQLite hands them: times as the text of the UTC time, JSON as str or bytes."""
    rng = random.Random(6)
    events = [_event(rng, t) for t in range(1, 9)]
    rows = [
        (e.created_at.strftime("%Y-%m-%d %H:%M:%S.%f"), json.dumps(e.context).encode(), json.dumps(e.actions),
         json.dumps(e.excluded), json.dumps(e.ranking).encode(), e.chosen, e.probability, e.reward,
         f"event-{k}")
        for k, e in enumerate(events)
    ]  # fmt: skip
    a, _ = EventReader(START, timedelta(days=1), served=True).chunk(EventRows.of(events))
    b, _ = EventReader(START, timedelta(days=1), served=True).chunk(EventRows.of_rows(rows))
    assert a is not None and b is not None
    for name in ("offsets", "allowed", "groups", "served", "chosen", "rewards", "day", "context_hashes"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name


def test_an_evaluation_collects_its_young_garbage_less_often_and_puts_the_threshold_back() -> None:
    seen: list[int] = []

    def watch() -> bool:
        seen.append(gc.get_threshold()[0])
        return False

    before = gc.get_threshold()
    events = [_event(random.Random(7), t) for t in range(1, 40)]
    spec = CandidateSpec("Random", "", "Random", "uniform")
    evaluate_events(events, [spec], seed=1, start=START, end=START + timedelta(days=30), should_stop=watch)
    assert seen and set(seen) == {max(YOUNG_COLLECTIONS_EVERY, before[0])}
    assert gc.get_threshold() == before


def _rows(contexts: list[Any], rankings: list[Any] | None = None) -> EventRows:
    """Rows of these context texts (str or bytes, as given), each offering the actions x, y, z."""
    n = len(contexts)
    actions = orjson.dumps([{"id": i, "features": [{"topic": i}]} for i in ("x", "y", "z")]).decode()
    return EventRows(
        created_at=[START] * n, context=contexts, actions=[actions] * n, excluded=["[]"] * n,
        ranking=rankings or ["[]"] * n, chosen=[0] * n, probability=[0.5] * n, reward=[1.0] * n,
    )  # fmt: skip


# Texts orjson does not write but a log might hold: what a context's form cannot stand for.
_ODD_TEXTS = [
    '{"a":1,"b":2,"a":3}',  # a key twice: its first number lands nowhere
    '{"k\\\\":5,"s":"x\\":7,"}',  # escapes: a string with ": in it
    '{"s":"x\\":7,"}',
    '{"u":{"a":1e-400,"b":2}}',  # reads as zero
    '{"u":{"a":1e400}}',  # not finite
    '{"a":-0.0,"b":0e5,"c":0.5}',
    '{"a" : 1.5, "b":2}',  # spaces: the first number stays in the form
    '{"u":{"a":18446744073709551617,"b":1}}',  # beyond orjson's integers
    '[{"u":{"v":{"w":1}}}]',  # deeper than the common shape
    '{"t":[1,2.5,0],"n":3}',
]


def test_contexts_as_orjson_writes_them_are_read_from_their_forms_as_flatten_reads_them() -> None:
    """Texts of the rank path (orjson) whose numbers differ share a form, read once it comes again;
    whatever the text (zeros, escapes, a key twice, str and bytes), the chunk holds flatten's
    features."""
    rng = random.Random(8)
    contexts = [_context(rng) for _ in range(2000)]
    texts: list[Any] = []
    for k, context in enumerate(contexts):
        try:
            text = orjson.dumps(context)
        except TypeError:  # an integer beyond 64 bits: the rank path writes it with json.dumps
            text = json.dumps(context, separators=(",", ":")).encode()
        texts.append(text if k % 3 else text.decode())
    texts += _ODD_TEXTS * 3
    texts += [orjson.dumps([{"u": {"age": rng.random(), "kind": "ab"[k % 2]}}]) for k in range(300)]
    reader = EventReader(START, timedelta(days=1), served=False)
    for lo in range(0, len(texts), 250):
        as_bytes = [t if isinstance(t, bytes) else t.encode() for t in texts[lo : lo + 250]]
        for batch in (texts[lo : lo + 250], as_bytes, texts[lo : lo + 250], as_bytes):  # each form twice
            chunk, skipped = reader.chunk(_rows(batch))
            assert chunk is not None
            read = 0
            for text in batch:
                try:
                    want = _grouped(HashedFeatures.of(flatten(json.loads(text))))
                except FeatureError:
                    continue
                assert _grouped(chunk.context_of(read)) == want, text
                read += 1
            assert read == chunk.n and skipped == len(batch) - read
    forms = [c for c in reader._forms.values() if getattr(c, "slots", None)]
    assert len(forms) > 100  # the fast reading was used: forms with numbers of their own
    age_kind = [c for c in forms if [ns for ns, _ in c.shape] == ["u"] and c.shape[0][1] == 2]
    assert age_kind  # the 300 contexts of one shape: a form each for "a" and "b", and their str twins
    assert reader._form('{"s":"x\\\x01,"}') is _NO_FORM  # from {"s":"x\\":7,"}: a mark in a string


def test_a_ranking_gives_each_offered_action_its_probability_as_a_lookup_of_its_ids_would() -> None:
    """Any order, an action left out (0), an id given twice (its last), an id not offered, a number
    as an id (read as its text), str and bytes."""
    rng = random.Random(9)
    rankings: list[Any] = []
    for k in range(500):
        ids: list[Any] = rng.sample(["x", "y", "z", "w"], rng.randint(0, 4))
        ids += rng.sample(ids, rng.randint(0, len(ids)))  # some twice
        ids = [1 if i == "w" and k % 7 == 0 else i for i in ids]
        ranking = [{"id": i, "probability": rng.choice([0.0, 1.0, 1, rng.random()])} for i in ids]
        rankings.append(orjson.dumps(ranking) if k % 2 else orjson.dumps(ranking).decode())
    reader = EventReader(START, timedelta(days=1), served=True)
    contexts = [orjson.dumps({"a": rng.random()}).decode() for _ in rankings]
    chunk, _ = reader.chunk(_rows(contexts, rankings))
    assert chunk is not None and chunk.served is not None
    for i, text in enumerate(rankings):
        by_id = {str(r["id"]): float(r["probability"]) for r in json.loads(text)}
        assert chunk.served[3 * i : 3 * i + 3].tolist() == [by_id.get(a, 0.0) for a in ("x", "y", "z")]
