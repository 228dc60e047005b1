"""Decision ids are UUIDs version 7: time-ordered, canonical text, unique."""

from __future__ import annotations

import time
import uuid

import pytest

from service.policies.writes import BULK_IDS, time_ordered_id, time_ordered_ids


def test_decision_ids_are_canonical_uuid7_in_time_order() -> None:
    before_ms = time.time_ns() // 1_000_000
    ids = [time_ordered_id() for _ in range(2000)]
    after_ms = time.time_ns() // 1_000_000
    for text in ids:
        parsed = uuid.UUID(text)
        assert str(parsed) == text  # canonical: lower-case hex, 8-4-4-4-12
        assert parsed.version == 7 and parsed.variant == uuid.RFC_4122
        assert before_ms <= parsed.int >> 80 <= after_ms  # the first 48 bits: Unix milliseconds
    assert len(set(ids)) == len(ids)
    stamps = [uuid.UUID(t).int >> 80 for t in ids]
    assert stamps == sorted(stamps)  # ids made later sort later, to the millisecond


@pytest.mark.parametrize("n", [1, BULK_IDS - 1, BULK_IDS, 1024])
def test_a_batchs_ids_have_the_same_form_as_one_at_a_time(n: int) -> None:
    """time_ordered_ids (numpy for a batch decision's many, formatted one by one below BULK_IDS:
    a batch's single decisions) is time_ordered_id's layout, n at once."""
    before_ms = time.time_ns() // 1_000_000
    ids = time_ordered_ids(n)
    after_ms = time.time_ns() // 1_000_000
    assert len(ids) == n and len(set(ids)) == n
    for text in ids:
        parsed = uuid.UUID(text)
        assert str(parsed) == text
        assert parsed.version == 7 and parsed.variant == uuid.RFC_4122
        assert before_ms <= parsed.int >> 80 <= after_ms
    assert [len(p) for p in ids[0].split("-")] == [len(p) for p in time_ordered_id().split("-")]


@pytest.mark.parametrize(
    "make",
    [
        lambda n: [time_ordered_id() for _ in range(n)],
        time_ordered_ids,
        lambda n: [i for _ in range(n // 4) for i in time_ordered_ids(4)],  # the small batches' loop
    ],
)
def test_the_random_bits_vary(make: object) -> None:
    """74 random bits: in a thousand ids made in the same milliseconds, every bit position flips."""
    values = [uuid.UUID(t).int for t in make(1000)]  # type: ignore[operator]
    random_mask = (0xFFF << 64) | ((1 << 62) - 1)
    seen_ones = seen_zeros = 0
    for v in values:
        seen_ones |= v & random_mask
        seen_zeros |= ~v & random_mask
    assert seen_ones == random_mask and seen_zeros == random_mask
