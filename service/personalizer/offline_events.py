"""The logged events as Personalizer's offline evaluation reads them (service/personalizer/offline.py):
columns of the log's JSON texts turned into one chunk's arrays, each distinct text (or context's
form) parsed and hashed once per evaluation.

A rank event's context, actions, excluded ids and ranking are JSON texts in the log. An application
offers the same actions again and again (their text, parsed and hashed, is kept with its action ids
and the reward model's groups), excludes the same ones, and sends contexts that differ in their
numbers: a context whose form (the text without its numbers: offline_texts.py) was read takes its
features from it, and what is new in an event (another form, its own ranking) is parsed and hashed
alone, with the names' hashes kept. A chunk's lookups are C loops over its columns; the events that
miss one are read one by one. A chunk's contexts are laid end to end in two flat arrays (their hashes and
values, each context's features grouped by namespace as ``HashedFeatures.of`` groups them), so that
the reward model's columns and a fixed theta's scores are numpy calls per chunk (per group of
events sharing a context shape and an action set), not per event.

The features are those of service/rl/hashing.py (``flatten``, ``HashedFeatures``, ``feature_hash``):
`_features` reads the common shape of a context (objects whose values are numbers, strings, booleans,
null, or objects of those) itself, in ``flatten``'s order and with its rules, and hands anything
else to ``flatten`` (tests/personalizer/test_offline_events.py checks that both agree).
"""

from __future__ import annotations

import json
from collections.abc import Callable, Hashable, Iterable, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta
from itertools import chain, repeat
from operator import attrgetter, itemgetter
from typing import Any, TypeVar

import numpy as np
import orjson
from numpy.typing import NDArray

from service.personalizer.offline_texts import (
    Split,
    loads,
    loads_all,
    mark_count,
    sentinel_text,
    served_of,
    split,
)
from service.rl.hashing import FeatureError, Featurizer, HashedFeatures, feature_hash, flatten
from service.rl.policy import BoolArray, FloatArray, IntArray

KEPT = 4096
"""Parsed texts kept (each kind) for those seen last: an application's action sets, exclusions,
rankings and contexts repeat."""
NAMES_KEPT = 1 << 16
"""Feature names' hashes kept per namespace (a name is one per numeric feature, one per value of a
categorical one)."""
T = TypeVar("T")
Shape = tuple[tuple[str, int], ...]
"""A context's (namespace, number of features), as ``HashedFeatures.shape``."""


@dataclass(frozen=True)
class LoggedEvent:
    """One rank event as objects (the tests' and the benches' form; the log's is `EventRows`)."""

    created_at: datetime
    context: list[dict[str, Any]]
    actions: list[dict[str, Any]]
    excluded: list[str]
    ranking: list[dict[str, Any]]
    chosen: int
    probability: float
    reward: float


@dataclass(frozen=True)
class EventRows:
    """Consecutive logged events as the log stores them: JSON texts, then numbers, one entry per event."""

    created_at: Sequence[datetime] | Sequence[str]
    """Aware datetimes, or ISO texts of UTC times without an offset (SQLite's storage of them)."""
    context: Sequence[str | bytes]
    actions: Sequence[str | bytes]
    """``[{"id", "features"}]`` as sent."""
    excluded: Sequence[str | bytes]
    """The excluded action ids."""
    ranking: Sequence[str | bytes]
    """``[{"id", "probability"}]`` as served."""
    chosen: Sequence[int]
    """The index of the served action among ``actions``."""
    probability: Sequence[float]
    reward: Sequence[float]
    """The reward learned from."""

    def __len__(self) -> int:
        return len(self.reward)

    @classmethod
    def of_rows(cls, rows: Sequence[LoggedRow]) -> EventRows:
        # Column by column with itemgetter: a few times cheaper than zip(*rows) over SQLAlchemy's rows.
        return cls(*(list(map(itemgetter(k), rows)) for k in range(len(_FIELDS))))

    @classmethod
    def of(cls, events: Sequence[LoggedEvent]) -> EventRows:
        """The events as texts (the standard library's JSON: orjson would write NaN as null)."""
        return cls(
            created_at=[e.created_at for e in events],
            context=[json.dumps(e.context) for e in events],
            actions=[json.dumps(e.actions) for e in events],
            excluded=[json.dumps(e.excluded) for e in events],
            ranking=[json.dumps(e.ranking) for e in events],
            chosen=[e.chosen for e in events],
            probability=[e.probability for e in events],
            reward=[e.reward for e in events],
        )


_FIELDS = ("created_at", "context", "actions", "excluded", "ranking", "chosen", "probability", "reward")
LoggedRow = Sequence[Any]
"""One event as the log's columns, in `EventRows`' order (what follows them is not read): the
JSON ones as their texts (str or bytes)."""


@dataclass(eq=False)
class ActionSet:
    """An offered action set (one text of the log's `actions`): ids, hashed features, groups."""

    index: int
    """Its own number in this evaluation (a key of the chunk's groups and of the sides)."""
    ids: list[str]
    features: list[HashedFeatures]
    groups: IntArray | None = None
    """The reward model's group of each action (its id's index in order of first use), set when an
    event that offers it is first kept."""


@dataclass(frozen=True, eq=False)
class Context:
    """A context's features, grouped by namespace: ``shape``'s counts split ``hashes`` and ``values``;
    a form's (offline_texts.py) have ``slots``: where its text's numbers go in ``values``, in order."""

    shape: Shape
    shape_index: int
    hashes: list[int]
    values: list[float]
    slots: list[int] = field(default_factory=list)


_NO_FORM = object()
"""A form kept as unusable (not the common shape): its texts are read whole."""
_SEEN_ONCE = object()
"""A form seen once: its text was read whole (a form is read when it comes again)."""


@dataclass
class Chunk:
    """The kept events of a chunk (n), their offered actions laid flat (m): event i's are
    ``offsets[i]:offsets[i + 1]``; their contexts laid flat: event i's are
    ``context_offsets[i]:context_offsets[i + 1]`` of ``context_hashes`` and ``context_values``."""

    offsets: IntArray  # (n + 1,)
    allowed: BoolArray  # (m,): not excluded
    groups: IntArray  # (m,): the reward model's group of each action
    served: FloatArray | None  # (m,): the ranking served (None: not asked for)
    chosen: IntArray  # (n,): the served action, an index of the flat actions
    rewards: FloatArray
    probability: FloatArray
    day: IntArray  # (n,): UTC days from the window's start
    context_hashes: NDArray[np.uint64]
    context_values: FloatArray
    context_offsets: IntArray  # (n + 1,)
    contexts: list[Context]
    action_sets: list[ActionSet]

    @property
    def n(self) -> int:
        return int(self.chosen.shape[0])

    @property
    def sizes(self) -> IntArray:
        return np.diff(self.offsets)

    def context_of(self, i: int) -> HashedFeatures:
        """Event i's context as ``HashedFeatures.of`` makes it (for the scorers that go event by event)."""
        c, at = self.contexts[i], int(self.context_offsets[i])
        hashes, values = [], []
        for _, count in c.shape:
            hashes.append(self.context_hashes[at : at + count])
            values.append(self.context_values[at : at + count])
            at += count
        return HashedFeatures(tuple(ns for ns, _ in c.shape), tuple(hashes), tuple(values))

    def by_shape_and_actions(self) -> list[IntArray]:
        """The events grouped by (context shape, action set), each group's event indices in order."""
        keys = np.fromiter(map(_SHAPE_INDEX, self.contexts), np.int64, len(self.contexts)) << 32
        keys |= np.fromiter(map(_INDEX, self.action_sets), np.int64, len(self.action_sets))
        if keys.shape[0] and keys.min() == keys.max():  # the usual chunk: one group
            return [np.arange(keys.shape[0])]
        _, inverse = np.unique(keys, return_inverse=True)
        order = np.argsort(inverse, kind="stable")
        bounds = np.flatnonzero(np.diff(inverse[order])) + 1
        return np.split(order, bounds)

    def context_columns(self, bits: int) -> FloatArray:
        """The reward model's features: each context's hashed features summed into ``2**bits`` columns
        (their hashes' low bits), then a constant 1 (the ridge's intercept: the last column)."""
        width, n = 1 << bits, self.n
        x = np.ones((n, width + 1))
        if self.context_hashes.shape[0]:
            column = (self.context_hashes & np.uint64(width - 1)).astype(np.int64)
            rows = np.repeat(np.arange(n, dtype=np.int64), np.diff(self.context_offsets))
            x[:, :width] = np.bincount(rows * width + column, self.context_values, n * width).reshape(
                -1, width
            )
        else:
            x[:, :width] = 0.0
        return x


class _Kept(dict[Hashable, Any]):
    """A dict of the entries made last: emptied when it reaches its size (cheaper than an LRU's
    bookkeeping per lookup, and an application's texts repeat in bursts)."""

    def __init__(self, size: int) -> None:
        super().__init__()
        self.size = size

    def put(self, key: Hashable, value: T) -> T:
        if len(self) >= self.size:
            self.clear()
        self[key] = value
        return value


class EventReader:
    """Turns `EventRows` into `Chunk`s for one evaluation: its caches, and the action ids seen
    (the reward model's groups, numbered in order of first use)."""

    def __init__(self, window_start: datetime, day: timedelta, *, served: bool) -> None:
        self.window_start, self.day, self.want_served = window_start, day, served
        self.ids: dict[str, int] = {}
        self._contexts = _Kept(KEPT)  # by text: the contexts read whole
        self._forms = _Kept(KEPT)  # by form (offline_texts.py): a Context with slots, _NO_FORM or _SEEN_ONCE
        self._action_sets = _Kept(KEPT)
        self._allowed = _Kept(KEPT)
        self._shapes = _Kept(KEPT)
        self._names: dict[str, dict[str, int]] = {}
        self._action_set_count = self._shape_count = 0  # numbers that a cleared cache does not reuse

    def chunk(self, rows: EventRows) -> tuple[Chunk | None, int]:
        """The chunk of the rows' readable events, and how many were not (FeatureError: skipped)."""
        n = len(rows)
        cut = split(rows.context)
        # Every event's lookups at once, C loops over the columns: its context's form, its action set
        # and its mask of excluded actions, each seen before. The events that miss one (or whose
        # numbers their form cannot take) are read below, in order, as the loop reads a rank request.
        contexts: list[Any] = list(map(self._forms.get, cut.forms)) if cut is not None else [None] * n
        action_sets: list[Any] = list(map(self._action_sets.get, rows.actions))
        allowed: list[Any] = list(map(self._allowed.get, zip(rows.excluded, rows.actions, strict=True)))
        found = _are(contexts, Context) & _are(action_sets, ActionSet) & _are(allowed, np.ndarray)
        if cut is not None:
            found &= cut.readable
        keep = np.ones(n, dtype=np.bool_)
        for i in np.flatnonzero(~found).tolist():
            try:
                contexts[i], action_sets[i] = self._read(rows, cut, i)
            except FeatureError:
                keep[i] = False
                continue
            action_set = action_sets[i]
            if action_set.groups is None:
                action_set.groups = np.array(
                    [self.ids.setdefault(a, len(self.ids)) for a in action_set.ids], dtype=np.int64
                )
            key = (rows.excluded[i], rows.actions[i])
            mask = self._allowed.get(key)
            allowed[i] = mask if mask is not None else self._allowed.put(key, _allowed(key[0], action_set))
        kept = np.flatnonzero(keep)
        skipped = n - len(kept)
        if not len(kept):
            return None, skipped
        pick: Callable[[Sequence[Any]], Sequence[Any]] = (
            (lambda column: column) if not skipped else (lambda column: [column[i] for i in kept.tolist()])
        )
        contexts, action_sets, allowed = pick(contexts), pick(action_sets), pick(allowed)  # type: ignore[assignment]
        sizes = np.fromiter(map(len, map(_IDS, action_sets)), np.int64, len(kept))
        offsets = np.zeros(len(kept) + 1, dtype=np.int64)
        np.cumsum(sizes, out=offsets[1:])
        groups = np.concatenate(list(map(_GROUPS, action_sets)))
        context_offsets = np.zeros(len(kept) + 1, dtype=np.int64)
        np.cumsum(np.fromiter(map(len, map(_HASHES, contexts)), np.int64, len(kept)), out=context_offsets[1:])
        width = int(context_offsets[-1])
        context_values = np.fromiter(chain.from_iterable(map(_VALUES, contexts)), np.float64, width)
        if cut is not None:
            _fill_slots(context_values, context_offsets, contexts, cut.starts[kept], cut.numbers)
        return Chunk(
            offsets=offsets,
            allowed=np.concatenate(allowed),
            groups=groups,
            served=served_of(loads_all(pick(rows.ranking)), self.ids, groups, sizes)
            if self.want_served
            else None,
            chosen=offsets[:-1] + np.array(pick(rows.chosen), dtype=np.int64),
            rewards=np.array(pick(rows.reward), dtype=np.float64),
            probability=np.array(pick(rows.probability), dtype=np.float64),
            day=self._days(pick(rows.created_at)),
            context_hashes=np.fromiter(chain.from_iterable(map(_HASHES, contexts)), np.uint64, width),
            context_values=context_values,
            context_offsets=context_offsets,
            contexts=contexts,
            action_sets=action_sets,
        ), skipped

    def _read(self, rows: EventRows, cut: Split | None, i: int) -> tuple[Context, ActionSet]:
        """Event i's context (from its form, else read whole) and action set, each kept for the next
        texts; FeatureError for one that cannot be read."""
        context: Any = None
        if cut is not None and cut.readable[i]:
            form = cut.forms[i]
            context = self._forms.get(form)
            if context is None:  # a form seen once is not read: many are never seen again (an id in them)
                self._forms.put(form, _SEEN_ONCE)
            elif context is _SEEN_ONCE:
                context = self._forms.put(form, self._form(form))
        if not isinstance(context, Context):
            text = rows.context[i]
            context = self._contexts.get(text) or self._contexts.put(text, self._context(text))
        text = rows.actions[i]
        action_set = self._action_sets.get(text) or self._action_sets.put(text, self._action_set(text))
        return context, action_set

    def _days(self, created: Sequence[datetime] | Sequence[str]) -> IntArray:
        """Each time's whole days since the window's start (UTC days from its start)."""
        if isinstance(created[0], str):  # SQLite's texts: numpy parses them all at once
            naive = self.window_start.astimezone(UTC).replace(tzinfo=None)
            since = np.array(created, dtype="datetime64[us]") - np.datetime64(naive, "us")
            days: IntArray = (since // np.timedelta64(self.day)).astype(np.int64)
            return days
        start, day = self.window_start, self.day
        return np.array([(t - start) // day for t in created], dtype=np.int64)  # type: ignore[operator]

    def _context(self, text: str | bytes) -> Context:
        """A context read whole (its text parsed)."""
        obj = loads(text)
        grouped = self._features(obj)
        if grouped is None:  # a shape `_features` does not read: flatten's own reading
            hf = HashedFeatures.of(flatten(obj))
            grouped = {
                ns: (h.tolist(), v.tolist())
                for ns, h, v in zip(hf.namespaces, hf.hashes, hf.values, strict=True)
            }
        shape = tuple((ns, len(h)) for ns, (h, _) in grouped.items())
        return Context(
            shape,
            self._shape_index(shape),
            [x for h, _ in grouped.values() for x in h],
            [x for _, v in grouped.values() for x in v],
        )

    def _form(self, form: str | bytes) -> Context | object:
        """A form's context (offline_texts.py), its slots found by reading it with two sets of numbers,
        1, 2, 3... and -1, -2, -3...: the features whose values change are the slots, in the order the
        numbers say. _NO_FORM when its texts are to be read whole: not the common shape
        (`_features`), or a number that is no feature's value (a key given twice, a mark in a string)."""
        count = mark_count(form)
        read = []
        for sign in (1, -1):
            try:
                obj = orjson.loads(sentinel_text(form, [sign * (j + 1) for j in range(count)]))
            except orjson.JSONDecodeError:
                return _NO_FORM
            grouped = self._features(obj)
            if grouped is None:
                return _NO_FORM
            read.append((
                tuple((ns, len(h)) for ns, (h, _) in grouped.items()),
                [x for h, _ in grouped.values() for x in h],
                [x for _, v in grouped.values() for x in v],
            ))  # fmt: skip
        (shape, hashes, values), (other_shape, _, other_values) = read
        if shape != other_shape:
            return _NO_FORM
        slots = [-1] * count
        for at, (x, y) in enumerate(zip(values, other_values, strict=True)):
            if x != y:
                j = int(x) - 1
                if not (x == j + 1 and y == -x and 0 <= j < count and slots[j] < 0):
                    return _NO_FORM
                slots[j] = at
        if -1 in slots:
            return _NO_FORM
        return Context(shape, self._shape_index(shape), hashes, values, slots)

    def _shape_index(self, shape: Shape) -> int:
        index = self._shapes.get(shape)
        if index is None:
            self._shape_count += 1
            index = self._shapes.put(shape, self._shape_count)
        return index

    def _features(self, obj: Any) -> dict[str, tuple[list[int], list[float]]] | None:
        """``flatten`` then ``HashedFeatures.of``, for a list of objects (or one) whose values are
        numbers, strings, booleans, null, or objects of those; None for anything else (arrays,
        deeper objects, non-finite numbers), which the caller hands to ``flatten``."""
        items = [obj] if type(obj) is dict else obj
        if type(items) is not list:
            return None
        groups: dict[str, tuple[list[int], list[float]]] = {}
        for item in items:
            if type(item) is not dict:
                return None
            for key, value in item.items():
                members: Iterable[tuple[str, Any]]
                if type(value) is dict:
                    namespace, members = key, value.items()
                else:
                    namespace, members = "", ((key, value),)
                group = groups.get(namespace)
                names = self._names.get(namespace)
                if names is None or len(names) >= NAMES_KEPT:
                    names = self._names[namespace] = {}
                for name, v in members:
                    kind = type(v)
                    if kind is float or kind is int:
                        if v == 0:
                            continue
                        number = float(v)
                        if number - number != 0.0:  # inf or NaN: flatten's FeatureError
                            return None
                    elif kind is str:
                        name, number = f"{name}={v}", 1.0
                    elif v is True:
                        number = 1.0
                    elif v is None or v is False:
                        continue
                    else:
                        return None
                    h = names.get(name)
                    if h is None:
                        h = names[name] = feature_hash(namespace, name)
                    if group is None:
                        group = groups[namespace] = ([], [])
                    group[0].append(h)
                    group[1].append(number)
        return groups

    def _action_set(self, text: str | bytes) -> ActionSet:
        actions = loads(text)
        features = [HashedFeatures.of(flatten(a["features"])) for a in actions]
        self._action_set_count += 1
        return ActionSet(self._action_set_count, [str(a["id"]) for a in actions], features)


def utc_datetime(value: datetime | str) -> datetime:
    """A time of `EventRows.created_at` as an aware datetime."""
    return value if isinstance(value, datetime) else datetime.fromisoformat(value).replace(tzinfo=UTC)


def _are(objects: list[Any], kind: type) -> BoolArray:
    return np.fromiter(map(isinstance, objects, repeat(kind)), np.bool_, len(objects))


_IDS, _GROUPS = attrgetter("ids"), attrgetter("groups")
_HASHES, _VALUES, _SLOTS = attrgetter("hashes"), attrgetter("values"), attrgetter("slots")
_SHAPE_INDEX, _INDEX = attrgetter("shape_index"), attrgetter("index")


def _allowed(excluded_text: str | bytes, action_set: ActionSet) -> BoolArray:
    excluded = set(loads(excluded_text))
    return np.array([a not in excluded for a in action_set.ids], dtype=np.bool_)


def _fill_slots(
    values: FloatArray, offsets: IntArray, contexts: list[Context], starts: IntArray, numbers: FloatArray
) -> None:
    """Puts each event's own numbers (``numbers[starts[i]:]``, as many as its context has slots) into
    its context's slots of the chunk's flat ``values`` (event i's: from ``offsets[i]``)."""
    counts = np.fromiter(map(len, map(_SLOTS, contexts)), np.int64, len(contexts))
    total = int(counts.sum())
    if not total:
        return
    first = np.repeat(np.cumsum(counts) - counts, counts)  # each slot's first index among its event's
    within = np.arange(total, dtype=np.int64) - first
    slots = np.fromiter(chain.from_iterable(map(_SLOTS, contexts)), np.int64, total)
    values[np.repeat(offsets[:-1], counts) + slots] = numbers[np.repeat(starts, counts) + within]


@dataclass(frozen=True)
class Sides:
    """The actions' side of phi (``Featurizer.action_side``) per featurizer, context shape and
    action set, kept for those seen last."""

    featurizer: Featurizer
    kept: _Kept

    @classmethod
    def of(cls, featurizer: Featurizer) -> Sides:
        return cls(featurizer, _Kept(KEPT))

    def get(self, shape: Shape, shape_index: int, action_set: ActionSet) -> Any:
        key = (shape_index, action_set.index)
        return self.kept.get(key) or self.kept.put(
            key, self.featurizer.action_side(shape, action_set.features, action_set.ids)
        )
