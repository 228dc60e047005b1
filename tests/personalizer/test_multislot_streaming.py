"""The multi-slot evaluation streams its window (service/personalizer/multislot/offline.py): the
answers of the code that held the window in memory, whatever the chunks, with memory flat in the
window's size.

`data/multislot_offline_a72f81a.json` is what main's `evaluate_slot_events` (commit a72f81a, the
last to hold the window in a list) answered for the log of tests/personalizer/multislot_log.py
(600 events: one to four slots, exclusions, empty slots, unreadable contexts, a theta, two learners).
One answer of it was wrong and is corrected here, not in the file: its `allSlots.observedMean`
summed the skipped events' rewards too (fixed 2026-12-25; tests/personalizer/test_multislot_offline.py).
"""

from __future__ import annotations

import json
import math
import tracemalloc
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from service.personalizer.multislot.offline import LoggedSlotEvent, evaluate_slot_events
from tests.personalizer.multislot_log import END, SPECS, START, varied_slot_log

FIXTURE = Path(__file__).parent / "data" / "multislot_offline_a72f81a.json"
ROUNDING = 1e-10
"""The largest relative difference of a float that rounding explains: another machine's SIMD kernels
gave 6.5e-16, numpy 1.26 (`make test-oldest`) 1.6e-12 on a slot of few events; a wrong sum or
weight moves an estimate by far more."""


def _differences(old: Any, new: Any, path: str = "") -> Iterator[tuple[str, float]]:
    """Each float's relative difference; anything else must be equal."""
    if isinstance(old, dict):
        assert old.keys() == new.keys(), path
        for key in old:
            yield from _differences(old[key], new[key], f"{path}.{key}")
    elif isinstance(old, list):
        assert len(old) == len(new), path
        for i, (a, b) in enumerate(zip(old, new, strict=True)):
            yield from _differences(a, b, f"{path}[{i}]")
    elif isinstance(old, float) and isinstance(new, float):
        yield path, 0.0 if old == new else abs(old - new) / max(abs(old), abs(new))
    else:
        assert old == new, (path, old, new)


def _result(chunk: int) -> tuple[dict[str, Any], dict[str, Any]]:
    fixture = json.loads(FIXTURE.read_text())
    events = varied_slot_log(fixture["events"])
    new = evaluate_slot_events(iter(events), SPECS, seed=fixture["seed"], start=START, end=END, chunk=chunk)
    readable = [e for e in events if not math.isnan(e.context[0]["user"]["age"])]
    old = fixture["result"]  # its observedMean corrected: the readable events' rewards, added in order
    old["allSlots"]["observedMean"] = sum(sum(r for r in e.rewards if r is not None) for e in readable) / len(
        readable
    )
    return old, json.loads(json.dumps(new))


def test_one_chunk_answers_what_the_in_memory_evaluation_answered_to_the_last_bits() -> None:
    """The fixture's floats to ROUNDING, everything else equal.

    Not bit for bit: the fixture was written on another machine, and numpy's sums and products
    take the CPU's own SIMD kernels, which round differently (6.5e-16 of the learners' and thetas'
    fields differed on the machine of 2026-12-25, before and after any change).
    """
    old, new = _result(chunk=1_000)
    assert old["allSlots"]["skippedEvents"] > 0 and old["allSlots"]["slots"] == 4  # the log is varied
    path, worst = max(_differences(old, new), key=lambda d: d[1])
    assert worst < ROUNDING, path


@pytest.mark.slow  # the 600-event log evaluated three more times: about 2-4 s each
@pytest.mark.parametrize("chunk", [1, 37, 250])
def test_any_chunks_answer_it_to_rounding(chunk: int) -> None:
    old, new = _result(chunk)
    path, worst = max(_differences(old, new), key=lambda d: d[1])
    assert worst < ROUNDING, path


def _stream(n: int) -> Iterator[LoggedSlotEvent]:
    """``n`` events of the varied log, made as they are read (the 600 of its pattern, again)."""
    pattern = varied_slot_log(600)
    for t in range(n):
        yield pattern[t % 600]


def _peak_bytes(n: int) -> int:
    tracemalloc.start()
    try:
        evaluate_slot_events(_stream(n), [SPECS[0], SPECS[3]], seed=1, start=START, end=END, chunk=250)
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


@pytest.mark.slow  # 5,000 events under tracemalloc
def test_memory_is_flat_in_the_number_of_events() -> None:
    small, large = _peak_bytes(1_000), _peak_bytes(4_000)
    assert large < 1.2 * small, (small, large)  # four times the events (the list it held grew 4x)
