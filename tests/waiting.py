"""Waiting on an event in tests: poll for a condition, with a fail-safe deadline that fails loudly.

The deadline is not a claim about how fast anything is: it only keeps a broken test from
hanging, and is generous so that a loaded 2-core CI machine never meets it.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import TypeVar

T = TypeVar("T")

DEADLINE = 90.0
"""Seconds before a wait gives up: far longer than anything the suite waits for takes."""


def wait_until(condition: Callable[[], T], what: str, timeout: float = DEADLINE, interval: float = 0.02) -> T:
    """Call `condition` until it gives a true value, and return that value.

    Raises AssertionError naming `what` (the event that never happened) after `timeout` seconds.
    """
    deadline = time.monotonic() + timeout
    while True:
        value = condition()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"not after {timeout} s: {what}")
        time.sleep(interval)
