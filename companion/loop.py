"""Fixed-rate loop on absolute deadlines.

``run_fixed_rate`` calls ``tick(t_deadline_ns)`` at ``t0 + k·period``. When a tick ends after the
next deadline, the missed slots are counted and skipped (never burst to catch up). Timing of every
tick (deadline, start, end) is handed to ``on_timing`` for the recorder and the benchmarks.
"""

from __future__ import annotations

import enum
from array import array
import gc
import logging
import os
from dataclasses import dataclass, field
from typing import Callable

from companion.clock import Clock

log = logging.getLogger(__name__)


class ExitReason(enum.Enum):
    STOPPED = "stopped by the mission"
    TICK_ERROR = "the tick raised an exception"


class IntRing:
    """The newest ``capacity`` integers, preallocated (``array('q')``): memory is flat from the
    first tick (a deque of Python ints grows ~36 B per entry until it is full: 4 MB in 4 min).
    Iterates oldest first; ``np.asarray(ring)`` gives the same order."""

    __slots__ = ("_buf", "_n", "_i", "capacity")

    def __init__(self, capacity: int = 60_000) -> None:
        if capacity <= 0:
            raise ValueError(f"capacity must be > 0, got {capacity}")
        self.capacity = capacity
        self._buf = array("q", bytes(8 * capacity))
        self._n = 0
        self._i = 0

    def append(self, v: int) -> None:
        self._buf[self._i] = v
        self._i = self._i + 1 if self._i + 1 < self.capacity else 0
        if self._n < self.capacity:
            self._n += 1

    def __len__(self) -> int:
        return self._n

    def _ordered(self) -> array:
        if self._n < self.capacity:
            return self._buf[:self._n]
        return self._buf[self._i:] + self._buf[:self._i]

    def __iter__(self):
        return iter(self._ordered())

    def __getitem__(self, k):
        return self._ordered()[k].tolist() if isinstance(k, slice) else self._ordered()[k]

    def __array__(self, dtype=None, copy=None):
        import numpy as np
        a = np.frombuffer(self._ordered(), dtype=np.int64)
        return a.astype(dtype) if dtype is not None else a.copy()


@dataclass(slots=True)
class LoopStats:
    ticks: int = 0
    missed: int = 0
    late_start_max_ns: int = 0
    # the newest ticks' timing (a preallocated ring: memory stays flat however long the flight)
    lateness_ns: IntRing = field(default_factory=IntRing)  # start - deadline
    duration_ns: IntRing = field(default_factory=IntRing)  # end - start

    def add(self, deadline: int, start: int, end: int) -> None:
        self.ticks += 1
        late = start - deadline
        if late > self.late_start_max_ns:
            self.late_start_max_ns = late
        self.lateness_ns.append(late)
        self.duration_ns.append(end - start)


TickFn = Callable[[int], bool]
TimingFn = Callable[[int, int, int, int], None]


async def run_fixed_rate(clock: Clock, period_ns: int, tick: TickFn, *,
                         stats: LoopStats | None = None, on_timing: TimingFn | None = None,
                         t0_ns: int | None = None) -> ExitReason:
    """Run ``tick`` until it returns False.

    ``tick(deadline_ns) -> bool`` is synchronous: it must not await (the whole point of the loop is
    that nothing can delay a setpoint once its slot has started).
    """
    if period_ns <= 0:
        raise ValueError(f"period_ns must be > 0, got {period_ns}")
    stats = stats if stats is not None else LoopStats()
    deadline = clock.now_ns() if t0_ns is None else t0_ns
    while True:
        await clock.sleep_until(deadline)
        start = clock.now_ns()
        try:
            keep_going = tick(deadline)
        except Exception:
            log.exception("control tick raised; loop stops, mission handles the failsafe")
            return ExitReason.TICK_ERROR
        end = clock.now_ns()
        stats.add(deadline, start, end)
        if on_timing is not None:
            on_timing(deadline, start, end, stats.missed)
        if not keep_going:
            return ExitReason.STOPPED
        deadline += period_ns
        if end > deadline:
            skipped = (end - deadline) // period_ns + 1
            stats.missed += skipped
            deadline += skipped * period_ns


def prepare_runtime(realtime_priority: int = 0, gc_freeze: bool = True) -> Callable[[], None]:
    """Make this thread fit to run the control loop; returns the function that undoes it.

    - ``gc_freeze``: collect once, then move every object alive now (modules, models, the plan
      worker's buffers) into the permanent generation, so in-flight collections only walk what
      the flight allocates (a full collection of the startup heap is ~10 ms: two missed ticks).
    - ``realtime_priority`` 1-98: SCHED_FIFO for this thread (threads started later inherit it),
      so other processes on the companion computer cannot preempt a tick. Needs root or
      CAP_SYS_NICE; without them a warning, and the loop runs at normal priority.
    """
    undo: list[Callable[[], None]] = []
    if gc_freeze:
        gc.collect()
        gc.freeze()
        undo.append(gc.unfreeze)
    if realtime_priority > 0:
        try:
            old = (os.sched_getscheduler(0), os.sched_getparam(0))
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(realtime_priority))
        except (OSError, AttributeError) as exc:
            log.warning("loop.realtime_priority = %d: cannot switch to SCHED_FIFO (%s); "
                        "running at normal priority", realtime_priority, exc)
        else:
            log.info("control loop at SCHED_FIFO priority %d", realtime_priority)
            undo.append(lambda: os.sched_setscheduler(0, old[0], old[1]))

    def restore() -> None:
        while undo:
            try:
                undo.pop()()
            except OSError as exc:   # pragma: no cover - restoring the policy we had cannot fail
                log.warning("restoring the scheduling policy: %s", exc)

    return restore
