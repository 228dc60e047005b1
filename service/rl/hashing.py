"""Hashed features of JSON objects: the feature map of rank-and-reward policies.

A rank request (Personalizer's shape) carries context features and, per action, action features as
JSON objects. This module turns them into sparse vectors of a fixed dimension ``2**bits``:
``phi(context, a)``, the features of action ``a`` in that context, so that a linear score
``z_a = theta . phi(context, a)`` can prefer different actions in different contexts.

Reading the JSON (the rules of Vowpal Wabbit's JSON input, which Personalizer fed to VW):

* a top-level key whose value is an object is a **namespace**; other top-level keys belong to the
  default namespace ``""``. A nested object opens a namespace named by the path (``"user.device"``).
* a string value is a categorical feature, present with value 1: name ``key=value``;
* a number is a numeric feature ``key`` with that value (0 is dropped: it adds nothing to a dot
  product); ``true`` is ``key`` with value 1, ``false`` and ``null`` are absent;
* an array of numbers is the numeric features ``key[0]``, ``key[1]``...; an array of strings is one
  categorical feature per element; an array of objects is read object by object under ``key``.

Non-finite numbers are refused (``FeatureError``): they would poison theta.

What ``phi(context, a)`` holds, every term's value being the product of its parts' values:

* each feature of the action (linear terms);
* the action's id, as a categorical feature ``id=<id>`` of the namespace ``_action`` when
  ``action_ids`` is on (the default): with it, the interactions below give every action its own
  weights on the context, which is what the per-head theta of the other policies does;
* **interactions** (Vowpal Wabbit's ``-q``): for every pair ``(context namespace, action namespace)``
  listed in ``interactions`` (``"*"`` matches any namespace), the product of each context feature of
  the first with each action feature of the second. The default ``[["*", "*"]]`` crosses everything.

Context features alone are not in ``phi``: they add the same amount to every action's score, which
the softmax cancels.

The hash: BLAKE2b (``hashlib``, 8-byte digest) of ``namespace \\0 name``, read little-endian; an
interaction's index mixes its two hashes as Vowpal Wabbit does (``h1 * 16777619 XOR h2``, the FNV
prime); the index is the low ``bits`` bits. BLAKE2b because it is in the standard library (no
dependency), implemented in C, the same on every platform and process (Python's ``hash()`` is salted
per process, so it cannot index stored weights), and well mixed, so collisions are as rare as
``2**bits`` allows. Indices of one vector may repeat (collisions, or a feature given twice): their
values add up, as they would in a dense vector.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from functools import cached_property, lru_cache
from typing import Any

import numpy as np
from numpy.typing import NDArray

MIN_BITS = 1
MAX_BITS = 28
"""``2**28`` float64 weights are 2 GiB: the most a policy may ask for."""
DEFAULT_BITS = 18
ACTION_NAMESPACE = "_action"
WILDCARD = "*"
_FNV_PRIME = 16777619

Feature = tuple[str, str, float]
"""``(namespace, name, value)``."""


class FeatureError(ValueError):
    """A feature that cannot be read: not an object, array, string, number, bool or null; or not finite."""


def flatten(objects: Mapping[str, Any] | Sequence[Mapping[str, Any]]) -> list[Feature]:
    """The features of one JSON object or of a list of them (Personalizer sends lists), in order."""
    items = [objects] if isinstance(objects, Mapping) else list(objects)
    out: list[Feature] = []
    for index, item in enumerate(items):
        if not isinstance(item, Mapping):
            raise FeatureError(f"features[{index}] must be a JSON object, got {_json_type(item)}")
        for key, value in item.items():
            if isinstance(value, Mapping):
                out.extend(_namespace(str(key), value))
            else:
                out.extend(_values("", str(key), value))
    return out


def _namespace(namespace: str, obj: Mapping[str, Any]) -> Iterator[Feature]:
    for key, value in obj.items():
        if isinstance(value, Mapping):
            yield from _namespace(f"{namespace}.{key}", value)
        else:
            yield from _values(namespace, str(key), value)


def _values(namespace: str, key: str, value: Any) -> Iterator[Feature]:
    if value is None or value is False:
        return
    if value is True:
        yield namespace, key, 1.0
    elif isinstance(value, str):
        yield namespace, f"{key}={value}", 1.0
    elif isinstance(value, int | float):
        number = float(value)
        if not math.isfinite(number):
            raise FeatureError(f"feature {namespace}.{key} is not a finite number")
        if number != 0.0:
            yield namespace, key, number
    elif isinstance(value, list):
        for i, element in enumerate(value):
            if isinstance(element, Mapping):
                yield from _namespace(f"{namespace}.{key}" if namespace else key, element)
            elif isinstance(element, int | float) and not isinstance(element, bool):
                yield from _values(namespace, f"{key}[{i}]", element)
            else:
                yield from _values(namespace, key, element)
    else:
        raise FeatureError(f"feature {namespace}.{key} has an unreadable value ({_json_type(value)})")


def _json_type(value: Any) -> str:
    return type(value).__name__


@lru_cache(maxsize=1 << 16)
def feature_hash(namespace: str, name: str) -> int:
    """The 64-bit hash of one feature (before cutting to ``bits``).

    Kept for the last 65,536 names: a request's feature names repeat from one request to the next
    (a numeric feature's value is not part of its name), and the cache makes a hash a dict lookup."""
    digest = hashlib.blake2b(f"{namespace}\0{name}".encode(), digest_size=8).digest()
    return int.from_bytes(digest, "little")


@dataclass(frozen=True)
class HashedFeatures:
    """Hashed features of one side (the context, or one action), grouped by namespace."""

    namespaces: tuple[str, ...]
    hashes: tuple[NDArray[np.uint64], ...]
    values: tuple[NDArray[np.float64], ...]

    @classmethod
    def of(cls, features: Iterable[Feature]) -> HashedFeatures:
        groups: dict[str, tuple[list[int], list[float]]] = {}
        for namespace, name, value in features:
            hashes, values = groups.setdefault(namespace, ([], []))
            hashes.append(feature_hash(namespace, name))
            values.append(value)
        return cls(
            namespaces=tuple(groups),
            hashes=tuple(np.array(h, dtype=np.uint64) for h, _ in groups.values()),
            values=tuple(np.array(v, dtype=np.float64) for _, v in groups.values()),
        )

    @cached_property
    def shape(self) -> tuple[tuple[str, int], ...]:
        """(namespace, number of features) of each namespace: what `Featurizer.rows` lays out by."""
        return tuple((ns, int(h.shape[0])) for ns, h in zip(self.namespaces, self.hashes, strict=True))

    def with_action_id(self, action_id: str) -> HashedFeatures:
        """These features plus the action's own indicator ``_action: id=<id>``."""
        return HashedFeatures(
            namespaces=(*self.namespaces, ACTION_NAMESPACE),
            hashes=(*self.hashes, np.array([feature_hash(ACTION_NAMESPACE, f"id={action_id}")], np.uint64)),
            values=(*self.values, np.ones(1)),
        )


def _row_sums(products: NDArray[np.float64], starts: NDArray[np.int64]) -> NDArray[np.float64]:
    """The sum of each row's `products` (rows at `starts`, the end last: SparseRows' layout), one
    segmented sum; an empty row sums to 0 (reduceat would give it the next row's first entry, so
    empty rows are left out of it when there are any)."""
    first = starts[:-1]
    filled = starts[1:] > first
    if filled.all():
        out: NDArray[np.float64] = np.add.reduceat(products, first)
        return out
    out = np.zeros(first.shape[0])
    if filled.any():
        out[filled] = np.add.reduceat(products, first[filled])
    return out


@dataclass(frozen=True)
class SparseRows:
    """``phi(context, a)`` of several actions: row ``k`` is ``indices[starts[k]:starts[k+1]]`` with
    ``values`` alike (a CSR matrix without the dependency)."""

    indices: NDArray[np.int64]
    values: NDArray[np.float64]
    starts: NDArray[np.int64]

    @property
    def n_rows(self) -> int:
        return int(self.starts.shape[0] - 1)

    def row(self, k: int) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
        a, b = int(self.starts[k]), int(self.starts[k + 1])
        return self.indices[a:b], self.values[a:b]

    def dot(self, theta: NDArray[np.float64]) -> NDArray[np.float64]:
        """``z_k = theta . phi_k`` for every row (one segmented sum: a few times cheaper than
        ``bincount`` by row ids; empty rows are left out of it, since it would give them the next
        row's first entry)."""
        products = np.take(theta, self.indices) * self.values  # np.take: theta[indices], gathered faster
        return _row_sums(products, self.starts)

    def row_ids(self) -> NDArray[np.int64]:
        """The row of each entry."""
        return np.repeat(np.arange(self.n_rows, dtype=np.int64), np.diff(self.starts))

    def dense(self, dimension: int) -> NDArray[np.float64]:
        """The rows as a dense ``(n_rows, dimension)`` array (tests and small policies)."""
        out = np.zeros((self.n_rows, dimension))
        for k in range(self.n_rows):
            idx, val = self.row(k)
            np.add.at(out[k], idx, val)
        return out


@dataclass(frozen=True)
class Featurizer:
    """The feature map of a rank-and-reward policy: its settings and ``phi(context, a)``."""

    bits: int = DEFAULT_BITS
    interactions: tuple[tuple[str, str], ...] = ((WILDCARD, WILDCARD),)
    action_ids: bool = True

    def __post_init__(self) -> None:
        if not MIN_BITS <= self.bits <= MAX_BITS:
            raise ValueError(f"bits must be between {MIN_BITS} and {MAX_BITS}, got {self.bits}")

    @property
    def dimension(self) -> int:
        return 1 << self.bits

    def rows(
        self, context: HashedFeatures, actions: Sequence[HashedFeatures], action_ids: Sequence[str]
    ) -> SparseRows:
        """``phi(context, a)`` for each action, in order.

        Each row holds the action's features (its namespaces in order, then ``_action``), then for
        each context namespace and each action namespace crossed with it, the products of their
        features (context-major). It is computed for all the actions at once: every entry is one
        action-side feature (of the "pool": every action's features side by side, then their ids)
        mixed with one context feature, or with none for the linear terms (a neutral entry: hash 0,
        which XOR leaves alone, and value 1); which ones is a `_Layout` that depends only on the
        request's shape (which namespaces, how many features each), kept for the shapes seen last.
        The entries and their order are those of building each row term by term
        (tests/rl/test_hashing.py checks it)."""
        return self.rows_with(context, self.action_side(context.shape, actions, action_ids))

    def action_side(
        self,
        context_shape: tuple[tuple[str, int], ...],
        actions: Sequence[HashedFeatures],
        action_ids: Sequence[str],
    ) -> ActionSide:
        """What `rows` takes from the actions alone (for a context of this shape): a caller that
        offers the same actions again may keep it (service/personalizer/ranks.py does)."""
        layout = _layout(self.interactions, self.action_ids, (context_shape, tuple(a.shape for a in actions)))
        side_h = [h for a in actions for h in a.hashes]
        side_v = [v for a in actions for v in a.values]
        if self.action_ids:  # each action's `_action: id=<id>` (with_action_id), after all the features
            side_h.append(
                np.array([feature_hash(ACTION_NAMESPACE, f"id={i}") for i in action_ids], np.uint64)
            )
            side_v.append(np.ones(len(action_ids)))
        pool_h = np.concatenate(side_h) if side_h else np.zeros(0, np.uint64)
        pool_v = np.concatenate(side_v) if side_v else np.zeros(0)
        side = ActionSide(
            context_shape,
            self._cut(pool_h[layout.action]),
            pool_v[layout.action],
            layout.context,
            layout.starts,
        )
        for array in (side.hashes, side.values):
            array.flags.writeable = False
        return side

    def rows_with(self, context: HashedFeatures, side: ActionSide) -> SparseRows:
        """`rows` from the actions' side and the context (of the shape the side was made for).

        Vowpal Wabbit's quadratic index ``(h_a XOR h_c * FNV) mod 2**bits`` is taken as
        ``(h_a mod 2**bits) XOR (h_c * FNV mod 2**bits)`` (the same bits: XOR works bit by bit): the
        side holds its half already cut, so that only the context's few hashes are cut per request,
        and the entries (thousands) are one XOR."""
        context_i, context_v = self._context_half(context, side)
        return SparseRows(
            indices=side.hashes ^ context_i[side.context],
            values=side.values * context_v[side.context],
            starts=side.starts,
        )

    def scores_with(
        self, theta: NDArray[np.float64], context: HashedFeatures, side: ActionSide
    ) -> NDArray[np.float64]:
        """``rows_with(context, side).dot(theta)``, the same numbers to the bit (the same products
        in the same order), without making the rows: for a caller that needs only the scores (a
        rank's serving, service/personalizer/ranks.py). Gathers by `np.take` and one product in
        place: 16 us against 22 for the rows then their dot at the Personalizer benchmark's 4,410
        entries (best of 40 runs each, alternated)."""
        context_i, context_v = self._context_half(context, side)
        values = side.values * context_v.take(side.context)
        products = theta.take(side.hashes ^ context_i.take(side.context))
        products *= values
        return _row_sums(products, side.starts)

    def _context_half(
        self, context: HashedFeatures, side: ActionSide
    ) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
        """The context's hashes (times FNV, cut to the bits) and values, the neutral entry last: what
        `rows_with` and `scores_with` cross with the actions' side, made for this context's shape."""
        if context.shape != side.context_shape:
            raise ValueError(f"the actions' side was made for a context of shape {side.context_shape}")
        # uint64 multiplication wraps modulo 2**64, which is the intent (numpy warns of it on scalars only).
        context_i = self._cut(np.concatenate([*context.hashes, _NEUTRAL_HASH]) * np.uint64(_FNV_PRIME))
        context_v: NDArray[np.float64] = np.concatenate([*context.values, _NEUTRAL_VALUE])
        return context_i, context_v

    def rows_many(self, contexts: Sequence[HashedFeatures], sides: Sequence[ActionSide]) -> SparseRows:
        """`rows_with` of several requests at once, their rows stacked in order (one numpy call per
        step for all of them, not per request: offline evaluation scores thousands of logged
        events; tests/rl/test_hashing.py checks it against `rows_with`)."""
        for context, side in zip(contexts, sides, strict=True):
            if context.shape != side.context_shape:
                raise ValueError(f"the actions' side was made for a context of shape {side.context_shape}")
        hashes = [h for c in contexts for h in (*c.hashes, _NEUTRAL_HASH)]
        values = [v for c in contexts for v in (*c.values, _NEUTRAL_VALUE)]
        context_i = self._cut(np.concatenate(hashes) * np.uint64(_FNV_PRIME))
        context_v = np.concatenate(values)
        widths = np.array([1 + sum(n for _, n in c.shape) for c in contexts], dtype=np.int64)
        entries = np.array([s.hashes.shape[0] for s in sides], dtype=np.int64)
        first = np.repeat(np.cumsum(widths) - widths, entries)  # each entry's request's context, in the pool
        mixed = first + np.concatenate([s.context for s in sides])
        starts = [s.starts[:-1] + lo for s, lo in zip(sides, np.cumsum(entries) - entries, strict=True)]
        return SparseRows(
            indices=np.concatenate([s.hashes for s in sides]) ^ context_i[mixed],
            values=np.concatenate([s.values for s in sides]) * context_v[mixed],
            starts=np.concatenate([*starts, [int(entries.sum())]]).astype(np.int64),
        )

    def rows_alike(
        self, context_hashes: NDArray[np.uint64], context_values: NDArray[np.float64], side: ActionSide
    ) -> SparseRows:
        """`rows_many` of requests that share one actions' side (the same actions, contexts of one
        shape), their rows stacked in order: row ``i`` of ``context_hashes`` and ``context_values``
        ``(requests, features)`` is one request's context, its namespaces' features end to end (as
        ``HashedFeatures.hashes``). Broadcast over the requests, with no step per request (offline
        evaluation scores a million logged events; tests/rl/test_hashing.py checks it against
        `rows_many`)."""
        g, width = context_hashes.shape
        if width != sum(n for _, n in side.context_shape):
            raise ValueError(f"the actions' side was made for a context of shape {side.context_shape}")
        neutral = np.zeros((g, 1), np.uint64)
        context_i = self._cut(np.concatenate([context_hashes, neutral], axis=1) * np.uint64(_FNV_PRIME))
        context_v = np.concatenate([context_values, np.ones((g, 1))], axis=1)
        entries = side.hashes.shape[0]
        # np.take along the features: context_i[:, side.context] (and of the values), gathered faster
        return SparseRows(
            indices=(side.hashes ^ np.take(context_i, side.context, axis=1)).ravel(),
            values=(side.values * np.take(context_v, side.context, axis=1)).ravel(),
            starts=np.concatenate(
                [(side.starts[:-1] + entries * np.arange(g)[:, None]).ravel(), [g * entries]]
            ).astype(np.int64),
        )

    def _cut(self, hashes: NDArray[np.uint64]) -> NDArray[np.int64]:
        """Hashes cut to their low `bits` bits: indices of theta."""
        return (hashes & np.uint64(self.dimension - 1)).astype(np.int64)

    def _crossed(self, context_namespace: str, action_namespace: str) -> bool:
        return any(
            c in (WILDCARD, context_namespace) and a in (WILDCARD, action_namespace)
            for c, a in self.interactions
        )


Shape = tuple[tuple[tuple[str, int], ...], tuple[tuple[tuple[str, int], ...], ...]]
"""A request's shape: the context's (namespace, feature count)s, and each action's (without its id)."""


@dataclass(frozen=True)
class ActionSide:
    """The actions' part of every entry of `Featurizer.rows` (read-only arrays): the hash (cut to
    the featurizer's bits) and value of the action-side feature of each entry, the context feature
    it is mixed with (the index past the context's features: none), and where each action's row
    starts."""

    context_shape: tuple[tuple[str, int], ...]
    hashes: NDArray[np.int64]
    values: NDArray[np.float64]
    context: NDArray[np.int64]
    starts: NDArray[np.int64]


_NEUTRAL_HASH = np.zeros(1, np.uint64)
_NEUTRAL_VALUE = np.ones(1)


@dataclass(frozen=True)
class _Layout:
    """Each entry of the rows as (pool entry, context entry): `action` indexes the pool of
    `Featurizer.rows` (every action's features in order, then the action ids), `context` the
    context's features in order, the last index (one past them) being the neutral entry of the
    linear terms."""

    action: NDArray[np.int64]
    context: NDArray[np.int64]
    starts: NDArray[np.int64]


@lru_cache(maxsize=64)
def _layout(interactions: tuple[tuple[str, str], ...], action_ids: bool, shape: Shape) -> _Layout:
    context, actions = shape

    def crossed(c_ns: str, a_ns: str) -> bool:
        return any(c in (WILDCARD, c_ns) and a in (WILDCARD, a_ns) for c, a in interactions)

    n_features = sum(n for action in actions for _, n in action)
    n_context = sum(n for _, n in context)
    context_at = [sum(n for _, n in context[:c]) for c in range(len(context))]
    at, blocks = 0, []  # each action namespace's (namespace, start in the pool, count), per action
    for k, action in enumerate(actions):
        side = []
        for ns, n in action:
            side.append((ns, at, n))
            at += n
        if action_ids:  # the ids are the pool's last K entries
            side.append((ACTION_NAMESPACE, n_features + k, 1))
        blocks.append(side)
    pool: list[NDArray[np.int64]] = []
    ctx: list[NDArray[np.int64]] = []
    starts = [0]
    for side in blocks:
        count = 0
        for _, start, n in side:  # the linear terms
            pool.append(np.arange(start, start + n, dtype=np.int64))
            ctx.append(np.full(n, n_context, dtype=np.int64))
            count += n
        for c, (c_ns, n_c) in enumerate(context):
            for a_ns, start, n in side:
                if crossed(c_ns, a_ns):  # context-major: each context feature with each of the block's
                    pool.append(np.tile(np.arange(start, start + n, dtype=np.int64), n_c))
                    ctx.append(np.repeat(np.arange(context_at[c], context_at[c] + n_c, dtype=np.int64), n))
                    count += n * n_c
        starts.append(starts[-1] + count)
    out = [np.concatenate(p) if p else np.zeros(0, np.int64) for p in (pool, ctx)] + [
        np.array(starts, np.int64)
    ]
    for array in out:
        array.flags.writeable = False
    return _Layout(action=out[0], context=out[1], starts=out[2])
