"""What the writer commits: a feature's operations, each kind applied by the feature's own code.

An operation is a subclass of `Write`. The class in which `apply_all` is defined is a *kind*: the
writer hands the operations of a batch that are of one kind to one call of its `apply_all`, on the
batch's open transaction, and the kinds of a batch are applied in the order their first operation
arrived. One kind's operations share what they read: the policies' decisions, rewards and episode
ends are one kind (service/policies/writes.py), since they read and lock their rows together in one
order.

`apply_all` answers each operation, in order: an `Answer` (the feature's own type), or the
`DomainError` that refused it, which must have written nothing of that operation. It reads only
what it needs and takes no lock beyond its rows'; an exception fails the whole batch, whose
operations the writer then runs again one by one, each in a transaction of its own.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence
from typing import Any, ClassVar

import numpy as np

from service.errors import DomainError
from service.writes.sql import WriteSql


class Answer:
    """What an operation answers once committed (each feature's answers derive from it)."""

    __slots__ = ()


Outcome = Answer | DomainError
"""An operation's answer, or the refusal that changed nothing (returned, not raised)."""


class Write(ABC):
    """An operation handed to the writer (writer.Writer.submit)."""

    __slots__ = ()
    kind: ClassVar[type[Write]]
    """The class whose `apply_all` applies it: set on each class that defines `apply_all`."""

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        if "apply_all" in vars(cls):
            cls.kind = cls

    @property
    def weight(self) -> int:
        """How many rows of decisions, rewards or events it writes: what batches are sized by."""
        return 1

    @classmethod
    @abstractmethod
    def apply_all(cls, ops: Sequence[Any], sql: WriteSql, rng: np.random.Generator) -> list[Outcome]:
        """The outcomes of `ops` (all of this kind), in order, their rows written through `sql`;
        `rng` is the batch's generator (one per writer thread: a Generator is not thread-safe)."""
