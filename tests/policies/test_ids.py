"""Decision ids are UUIDs version 7: time-ordered, canonical text, unique."""

from __future__ import annotations

import time
import uuid

from service.policies.writes import time_ordered_id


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


def test_the_random_bits_vary() -> None:
    """74 random bits: in a thousand ids made in the same milliseconds, every bit position flips."""
    values = [uuid.UUID(time_ordered_id()).int for _ in range(1000)]
    random_mask = (0xFFF << 64) | ((1 << 62) - 1)
    seen_ones = seen_zeros = 0
    for v in values:
        seen_ones |= v & random_mask
        seen_zeros |= ~v & random_mask
    assert seen_ones == random_mask and seen_zeros == random_mask
