"""Primary keys are UUIDs of version 7 (RFC 9562): the Unix time in milliseconds first, then random bits."""

from __future__ import annotations

import time
import uuid

from service.models import new_id


def test_a_key_is_a_version_7_uuid_carrying_the_time_it_was_made() -> None:
    before = time.time_ns() // 1_000_000
    key = new_id()
    after = time.time_ns() // 1_000_000
    parsed = uuid.UUID(key)
    assert str(parsed) == key and len(key) == 36  # the canonical form fits the String(36) columns
    assert parsed.version == 7
    assert parsed.variant == uuid.RFC_4122
    assert before <= parsed.int >> 80 <= after


def test_keys_of_later_milliseconds_sort_after_earlier_ones_as_strings() -> None:
    earlier = [new_id() for _ in range(50)]
    time.sleep(0.002)
    later = [new_id() for _ in range(50)]
    assert max(earlier) < min(later)


def test_keys_made_in_one_millisecond_are_distinct_and_random_below_the_time() -> None:
    keys = [uuid.UUID(new_id()) for _ in range(20_000)]
    assert len(set(keys)) == len(keys)
    # 74 random bits: rand_a (12 bits under the version) and rand_b (62 bits under the variant) both vary.
    rand_a = {k.int >> 64 & 0xFFF for k in keys}
    rand_b = {k.int & (1 << 62) - 1 for k in keys}
    assert len(rand_a) > 1000 and len(rand_b) == len(keys)
