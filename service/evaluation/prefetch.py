"""An iterator's items produced one step ahead by a thread of their own.

The evaluation reader's time is shared between the database stepping through a chunk's rows and
Python parsing the chunk before. The drivers (sqlite3, psycopg) release the GIL while the database
works, so running the fetches in a thread overlaps the two on a machine with a second core. The
queue holds at most `depth` items ahead, so memory stays a few chunks.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Iterator
from typing import TypeVar

T = TypeVar("T")

_POLL_SECONDS = 0.1
"""How often a producer blocked on a full queue checks whether the consumer has gone."""


class _End:
    """The producer's last item: the source ended, or raised `error`."""

    def __init__(self, error: BaseException | None = None) -> None:
        self.error = error


def prefetched(source: Iterator[T], *, depth: int = 1) -> Iterator[T]:
    """`source`'s items in order, each fetched by a thread while the caller handles the one before.

    An exception of the source is raised here, at the point the caller would have met it. If the
    caller stops early (closes the generator, or raises), the thread stops after its current item
    and is joined before this returns: no thread outlives the pass."""
    items: queue.Queue[T | _End] = queue.Queue(maxsize=depth)
    gone = threading.Event()

    def put(item: T | _End) -> bool:
        while not gone.is_set():
            try:
                items.put(item, timeout=_POLL_SECONDS)
                return True
            except queue.Full:
                continue
        return False

    def produce() -> None:
        try:
            for item in source:
                if not put(item):
                    return
        except BaseException as exc:  # handed to the consumer, who raises it
            put(_End(exc))
            return
        put(_End())

    thread = threading.Thread(target=produce, name="evaluation-prefetch", daemon=True)
    thread.start()
    try:
        while True:
            item = items.get()
            if isinstance(item, _End):
                if item.error is not None:
                    raise item.error
                return
            yield item
    finally:
        gone.set()
        thread.join()
