"""Hashed JSON features (service/rl/hashing.py): the reading rules, the hash, phi(context, a)."""

from __future__ import annotations

import hashlib
import os
import random
import subprocess
import sys

import numpy as np
import pytest

from service.rl.hashing import (
    ACTION_NAMESPACE,
    FeatureError,
    Featurizer,
    HashedFeatures,
    feature_hash,
    flatten,
)


def test_flatten_reads_namespaces_strings_numbers_bools_and_arrays() -> None:
    features = flatten(
        [
            {"user": {"type": "new", "age": 31, "vip": True, "banned": False, "note": None}},
            {"device": {"screen": {"w": 390}}, "hour": 7, "tags": ["a", "b"], "xy": [0.5, 2]},
            {"history": [{"clicked": "shoes"}]},
        ]
    )
    assert features == [
        ("user", "type=new", 1.0),
        ("user", "age", 31.0),
        ("user", "vip", 1.0),
        ("device.screen", "w", 390.0),
        ("", "hour", 7.0),
        ("", "tags=a", 1.0),
        ("", "tags=b", 1.0),
        ("", "xy[0]", 0.5),
        ("", "xy[1]", 2.0),
        ("history", "clicked=shoes", 1.0),
    ]


def test_zero_numbers_are_dropped_and_one_object_is_read_like_a_list_of_one() -> None:
    assert flatten({"a": {"x": 0, "y": 0.0, "z": 2}}) == flatten([{"a": {"x": 0, "y": 0.0, "z": 2}}])
    assert flatten({"a": {"x": 0}}) == []


@pytest.mark.parametrize(
    ("objects", "message"),
    [
        ([{"a": {"x": float("nan")}}], "finite"),
        ([{"a": {"x": float("inf")}}], "finite"),
        (["not an object"], r"features\[0\] must be a JSON object"),
        ([{"a": {"x": {1, 2}}}], "unreadable"),
    ],
)
def test_unreadable_features_are_refused(objects: list[object], message: str) -> None:
    with pytest.raises(FeatureError, match=message):
        flatten(objects)  # type: ignore[arg-type]


def test_the_hash_is_blake2b_of_namespace_and_name_and_the_same_in_every_process() -> None:
    expected = int.from_bytes(hashlib.blake2b(b"user\0type=new", digest_size=8).digest(), "little")
    assert feature_hash("user", "type=new") == expected
    code = "from service.rl.hashing import feature_hash; print(feature_hash('user', 'type=new'))"
    for seed in ("0", "1", "random"):
        env = {**os.environ, "PYTHONHASHSEED": seed}
        out = subprocess.run(
            [sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True
        )
        assert int(out.stdout) == expected


def _expected_dense(
    featurizer: Featurizer, context: list[tuple[str, str, float]], action: list[tuple[str, str, float]]
) -> np.ndarray:
    """phi(context, a) built term by term from the documented rules, independently of the module."""
    mask = featurizer.dimension - 1
    out = np.zeros(featurizer.dimension)
    for ns, name, value in action:
        out[feature_hash(ns, name) & mask] += value
    for c_ns, c_name, c_value in context:
        for a_ns, a_name, a_value in action:
            if featurizer._crossed(c_ns, a_ns):
                mixed = ((feature_hash(c_ns, c_name) * 16777619) % 2**64) ^ feature_hash(a_ns, a_name)
                out[mixed & mask] += c_value * a_value
    return out


CONTEXT = [{"user": {"type": "new", "age": 31}}, {"device": {"mobile": True}}]
ACTIONS = {
    "shoes": {"item": {"kind": "shoes", "price": 40}},
    "hats": {"item": {"kind": "hats"}, "promo": {"on": 1}},
}


@pytest.mark.parametrize(
    "interactions", [(("*", "*"),), (("user", "item"),), (("device", "*"), ("*", "promo")), ()]
)
@pytest.mark.parametrize("action_ids", [True, False])
def test_rows_are_the_action_features_and_the_chosen_interactions(
    interactions: tuple[tuple[str, str], ...], action_ids: bool
) -> None:
    featurizer = Featurizer(bits=12, interactions=interactions, action_ids=action_ids)
    context = flatten(CONTEXT)
    rows = featurizer.rows(
        HashedFeatures.of(context), [HashedFeatures.of(flatten(f)) for f in ACTIONS.values()], list(ACTIONS)
    )
    dense = rows.dense(featurizer.dimension)
    for k, (action_id, features) in enumerate(ACTIONS.items()):
        action = flatten(features)
        if action_ids:
            action.append((ACTION_NAMESPACE, f"id={action_id}", 1.0))
        np.testing.assert_allclose(dense[k], _expected_dense(featurizer, context, action))
    theta = np.random.default_rng(3).normal(size=featurizer.dimension)
    np.testing.assert_allclose(rows.dot(theta), dense @ theta)


def test_colliding_indices_add_up_and_an_empty_row_scores_zero() -> None:
    featurizer = Featurizer(bits=1, interactions=(), action_ids=False)  # two slots: collisions certain
    rows = featurizer.rows(
        HashedFeatures.of([]),
        [HashedFeatures.of(flatten({"a": {f"f{i}": 1 for i in range(5)}})), HashedFeatures.of([])],
        ["x", "y"],
    )
    assert rows.dense(2)[0].sum() == pytest.approx(5.0)
    assert rows.dot(np.array([1.0, 1.0])).tolist() == [5.0, 0.0]


def test_bits_out_of_range_are_refused() -> None:
    for bits in (0, 29):
        with pytest.raises(ValueError, match="bits"):
            Featurizer(bits=bits)


def test_the_indices_of_a_few_features_are_pinned_so_that_stored_theta_stays_valid() -> None:
    """Computed once with the first implementation (one action at a time, before the layouts and
    the caches): a loop's stored theta is indexed by these, so they must never change."""
    featurizer = Featurizer(bits=18)
    rows = featurizer.rows(
        HashedFeatures.of(flatten([{"user": {"type": "new", "age": 31}}])),
        [
            HashedFeatures.of(flatten([{"item": {"kind": "shoes", "price": 40}}])),
            HashedFeatures.of(flatten({"kind": "hat"})),
        ],
        ["shoes", "hat"],
    )
    assert rows.indices.tolist() == [
        12096, 40504, 121145, 89834, 126866, 11521, 40057, 43155, 121720,
        22235, 159836, 75633, 21658, 197110, 160285,
    ]  # fmt: skip
    assert rows.values.tolist() == [
        1.0, 40.0, 1.0, 1.0, 40.0, 31.0, 1240.0, 1.0, 31.0, 1.0, 1.0, 1.0, 31.0, 1.0, 31.0
    ]  # fmt: skip
    assert rows.starts.tolist() == [0, 9, 15]


def _rows_one_by_one(
    featurizer: Featurizer, context: HashedFeatures, actions: list[HashedFeatures], ids: list[str]
) -> tuple[list[int], list[float], list[int]]:
    """The rows as the first implementation built them, action by action, term by term in order:
    the action's features (then its id), then each crossed (context, action) namespace pair's
    products, context-major."""
    mask = featurizer.dimension - 1
    indices: list[int] = []
    values: list[float] = []
    starts = [0]
    for action, action_id in zip(actions, ids, strict=True):
        side = action.with_action_id(action_id) if featurizer.action_ids else action
        for h, v in zip(side.hashes, side.values, strict=True):
            indices += [int(x) & mask for x in h]
            values += v.tolist()
        for c_ns, c_h, c_v in zip(context.namespaces, context.hashes, context.values, strict=True):
            for a_ns, a_h, a_v in zip(side.namespaces, side.hashes, side.values, strict=True):
                if featurizer._crossed(c_ns, a_ns):
                    for ch, cv in zip(c_h.tolist(), c_v.tolist(), strict=True):
                        for ah, av in zip(a_h.tolist(), a_v.tolist(), strict=True):
                            indices.append((((ch * 16777619) % 2**64) ^ ah) & mask)
                            values.append(cv * av)
        starts.append(len(indices))
    return indices, values, starts


def _random_object(rng: random.Random, depth: int = 0) -> dict[str, object]:
    out: dict[str, object] = {}
    for i in range(rng.randint(0, 4)):
        key, r = f"{rng.choice('abcde')}{i}", rng.random()
        if r < 0.3:
            out[key] = rng.choice(["x", "y", "z"])
        elif r < 0.6:
            out[key] = rng.choice([0, 1.5, -2, 3])
        elif r < 0.7:
            out[key] = [1.0, 2.0]
        elif r < 0.8 and depth < 2:
            out[key] = _random_object(rng, depth + 1)
        else:
            out[key] = True
    return out


def _random_request(rng: random.Random) -> tuple[HashedFeatures, list[HashedFeatures]]:
    """A random context (0-3 objects) and 1-6 random actions (0-2 objects each), hashed."""
    context = HashedFeatures.of(flatten([_random_object(rng) for _ in range(rng.randint(0, 3))]))
    actions = [
        HashedFeatures.of(flatten([_random_object(rng) for _ in range(rng.randint(0, 2))]))
        for _ in range(rng.randint(1, 6))
    ]
    return context, actions


def test_rows_are_the_same_entries_in_the_same_order_as_built_one_action_at_a_time() -> None:
    rng = random.Random(1)
    interactions = [(("*", "*"),), (), (("a0", "*"),), (("*", "b1"), ("c2", "*")), (("*", "_action"),)]
    for _ in range(150):
        featurizer = Featurizer(
            bits=rng.choice([3, 12, 18]), interactions=rng.choice(interactions), action_ids=rng.random() < 0.7
        )
        context, actions = _random_request(rng)
        ids = [f"a{k}" for k in range(len(actions))]
        rows = featurizer.rows(context, actions, ids)
        indices, values, starts = _rows_one_by_one(featurizer, context, actions, ids)
        assert rows.indices.tolist() == indices
        assert rows.values.tolist() == values
        assert rows.starts.tolist() == starts


def test_rows_many_stacks_the_rows_of_each_request_as_rows_with_makes_them() -> None:
    rng = random.Random(2)
    featurizer = Featurizer(bits=12, interactions=(("*", "*"),))
    contexts, sides, one_by_one = [], [], []
    for _ in range(40):
        context, actions = _random_request(rng)
        side = featurizer.action_side(context.shape, actions, [f"a{k}" for k in range(len(actions))])
        contexts.append(context)
        sides.append(side)
        one_by_one.append(featurizer.rows_with(context, side))
    stacked = featurizer.rows_many(contexts, sides)
    assert stacked.n_rows == sum(r.n_rows for r in one_by_one)
    row = 0
    for rows in one_by_one:
        for k in range(rows.n_rows):
            for got, want in zip(stacked.row(row), rows.row(k), strict=True):
                assert got.tolist() == want.tolist()
            row += 1
    with pytest.raises(ValueError, match="context of shape"):
        featurizer.rows_many([HashedFeatures.of(flatten([{"q": {"z": 1.0, "y": 2.0}}]))], sides[:1])


def test_scores_with_are_the_dot_of_rows_with_bit_for_bit_empty_rows_included() -> None:
    rng = random.Random(4)
    for featurizer in (Featurizer(bits=12), Featurizer(bits=1, interactions=(), action_ids=False)):
        theta = np.random.default_rng(1).normal(size=featurizer.dimension)
        for _ in range(40):
            context, actions = _random_request(rng)
            side = featurizer.action_side(context.shape, actions, [f"a{k}" for k in range(len(actions))])
            want = featurizer.rows_with(context, side).dot(theta)
            assert featurizer.scores_with(theta, context, side).tolist() == want.tolist()
    empty = Featurizer(bits=4, interactions=(), action_ids=False)
    offered = [HashedFeatures.of(flatten({"a": {"f": 2.0}})), HashedFeatures.of([])]
    side = empty.action_side((), offered, ["x", "y"])
    theta = np.arange(16.0)
    assert empty.scores_with(theta, HashedFeatures.of([]), side).tolist() == [
        empty.rows_with(HashedFeatures.of([]), side).dot(theta)[0], 0.0
    ]  # fmt: skip
    with pytest.raises(ValueError, match="context of shape"):
        empty.scores_with(theta, HashedFeatures.of(flatten({"q": {"z": 1.0}})), side)


def test_rows_alike_are_rows_many_of_requests_sharing_one_side_bit_for_bit() -> None:
    rng = random.Random(3)
    for interactions in ((("*", "*"),), (), (("u", "*"),)):
        featurizer = Featurizer(bits=10, interactions=interactions)
        actions = [
            HashedFeatures.of(flatten([{"t": {"k": float(k + 1)}, "s": "ab"[k % 2]}])) for k in range(4)
        ]
        contexts = [
            HashedFeatures.of(
                flatten([{"u": {"a": rng.random(), "b": rng.choice(["x", "y"])}, "c": 1.0 + i}])
            )
            for i in range(30)
        ]
        side = featurizer.action_side(contexts[0].shape, actions, ["w", "x", "y", "z"])
        hashes = np.stack([np.concatenate(c.hashes) for c in contexts])
        values = np.stack([np.concatenate(c.values) for c in contexts])
        alike, many = featurizer.rows_alike(hashes, values, side), featurizer.rows_many(contexts, [side] * 30)
        for got, want in (
            (alike.indices, many.indices),
            (alike.values, many.values),
            (alike.starts, many.starts),
        ):
            assert got.tolist() == want.tolist()
        theta = np.random.default_rng(0).normal(size=featurizer.dimension)
        assert alike.dot(theta).tolist() == many.dot(theta).tolist()
    with pytest.raises(ValueError, match="context of shape"):
        featurizer.rows_alike(hashes[:, :1], values[:, :1], side)
