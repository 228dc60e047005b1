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


def feature_hash(namespace: str, name: str) -> int:
    """The 64-bit hash of one feature (before cutting to ``bits``)."""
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

    def with_action_id(self, action_id: str) -> HashedFeatures:
        """These features plus the action's own indicator ``_action: id=<id>``."""
        return HashedFeatures(
            namespaces=(*self.namespaces, ACTION_NAMESPACE),
            hashes=(*self.hashes, np.array([feature_hash(ACTION_NAMESPACE, f"id={action_id}")], np.uint64)),
            values=(*self.values, np.ones(1)),
        )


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
        """``z_k = theta . phi_k`` for every row."""
        products = theta[self.indices] * self.values
        sums = np.bincount(self.row_ids(), weights=products, minlength=self.n_rows)
        return sums.astype(np.float64, copy=False)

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
        """``phi(context, a)`` for each action, in order."""
        mask = np.uint64(self.dimension - 1)
        all_idx: list[NDArray[np.int64]] = []
        all_val: list[NDArray[np.float64]] = []
        starts = [0]
        for action, action_id in zip(actions, action_ids, strict=True):
            side = action.with_action_id(action_id) if self.action_ids else action
            parts_h: list[NDArray[np.uint64]] = list(side.hashes)
            parts_v: list[NDArray[np.float64]] = list(side.values)
            for c_ns, c_h, c_v in zip(context.namespaces, context.hashes, context.values, strict=True):
                for a_ns, a_h, a_v in zip(side.namespaces, side.hashes, side.values, strict=True):
                    if self._crossed(c_ns, a_ns):
                        parts_h.append(_mix(c_h, a_h).ravel())
                        parts_v.append(np.outer(c_v, a_v).ravel())
            h = np.concatenate(parts_h) if parts_h else np.zeros(0, np.uint64)
            all_idx.append((h & mask).astype(np.int64))
            all_val.append(np.concatenate(parts_v) if parts_v else np.zeros(0))
            starts.append(starts[-1] + int(h.shape[0]))
        return SparseRows(
            indices=np.concatenate(all_idx) if all_idx else np.zeros(0, np.int64),
            values=np.concatenate(all_val) if all_val else np.zeros(0),
            starts=np.array(starts, dtype=np.int64),
        )

    def _crossed(self, context_namespace: str, action_namespace: str) -> bool:
        return any(
            c in (WILDCARD, context_namespace) and a in (WILDCARD, action_namespace)
            for c, a in self.interactions
        )


def _mix(context: NDArray[np.uint64], action: NDArray[np.uint64]) -> NDArray[np.uint64]:
    """Vowpal Wabbit's quadratic index: ``(h_context * FNV_prime) XOR h_action`` modulo 2**64."""
    with np.errstate(over="ignore"):  # uint64 multiplication wraps modulo 2**64, which is the intent
        scaled = context[:, None] * np.uint64(_FNV_PRIME)
    out: NDArray[np.uint64] = scaled ^ action[None, :]
    return out
