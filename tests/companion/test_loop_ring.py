"""LoopStats keeps the newest tick timings in a preallocated ring: flat memory, oldest first."""

from __future__ import annotations

import tracemalloc

import numpy as np
import pytest

from companion.loop import IntRing, LoopStats


def test_ring_keeps_the_newest_values_oldest_first() -> None:
    r = IntRing(4)
    assert len(r) == 0 and list(r) == [] and np.asarray(r).size == 0
    for v in range(3):
        r.append(v)
    assert list(r) == [0, 1, 2] and r[-1] == 2
    for v in range(3, 10):
        r.append(v)
    assert len(r) == 4 and list(r) == [6, 7, 8, 9] and r[-2:] == [8, 9]
    assert np.array_equal(np.asarray(r, dtype=float), [6.0, 7.0, 8.0, 9.0])
    r.append(-(2 ** 62))                       # int64 range, negative lateness is fine
    assert list(r)[-1] == -(2 ** 62)
    with pytest.raises(ValueError):
        IntRing(0)


def test_loop_stats_memory_does_not_grow_with_ticks() -> None:
    stats = LoopStats()
    tracemalloc.start()
    try:
        for k in range(1000):
            stats.add(k * 4_000_000, k * 4_000_000 + 1_000 + k, k * 4_000_000 + 90_000 + k)
        before = tracemalloc.get_traced_memory()[0]
        for k in range(1000, 70_000):          # more than the ring holds
            stats.add(k * 4_000_000, k * 4_000_000 + 1_000 + k, k * 4_000_000 + 90_000 + k)
        after = tracemalloc.get_traced_memory()[0]
    finally:
        tracemalloc.stop()
    assert after - before < 10_000, after - before
    assert stats.ticks == 70_000 and len(stats.duration_ns) == 60_000
    assert list(stats.lateness_ns)[-1] == 1_000 + 69_999
