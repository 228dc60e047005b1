"""The evaluation reader's prefetching thread: order, errors, and no thread left behind."""

from __future__ import annotations

import threading
from collections.abc import Iterator

import pytest

from service.evaluation.prefetch import prefetched


def _threads() -> set[str]:
    return {t.name for t in threading.enumerate() if t.name == "evaluation-prefetch"}


def test_items_come_in_order_and_the_thread_ends() -> None:
    assert list(prefetched(iter(range(100)), depth=2)) == list(range(100))
    assert not _threads()


def test_an_error_of_the_source_is_raised_where_the_caller_meets_it() -> None:
    def source() -> Iterator[int]:
        yield 1
        yield 2
        raise RuntimeError("the database went away")

    seen: list[int] = []
    with pytest.raises(RuntimeError, match="went away"):
        for item in prefetched(source()):
            seen.append(item)
    assert seen == [1, 2]
    assert not _threads()


def test_stopping_early_stops_the_source_and_joins_the_thread() -> None:
    produced: list[int] = []

    def source() -> Iterator[int]:
        for i in range(1_000_000):
            produced.append(i)
            yield i

    items = prefetched(source(), depth=1)
    assert [next(items) for _ in range(3)] == [0, 1, 2]
    items.close()  # what a cancelled evaluation does to its pass
    assert not _threads()
    # One item in the queue and one in the producer's hands at most, beyond those consumed.
    assert len(produced) <= 3 + 2


def test_the_source_runs_in_another_thread() -> None:
    def source() -> Iterator[str]:
        yield threading.current_thread().name

    assert list(prefetched(source())) == ["evaluation-prefetch"]
