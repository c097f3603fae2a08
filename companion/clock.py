"""One clock abstraction so the same loop runs in real time, in lockstep and in replay.

All clocks count integer nanoseconds. Nothing under ``estimation/`` or ``controller/`` reads a
clock: the loop passes times in.
"""

from __future__ import annotations

import asyncio
import heapq
import itertools
import time
from typing import Protocol


class Clock(Protocol):
    #: True when time passes by itself (work done between awaits costs clock time).
    realtime: bool

    def now_ns(self) -> int: ...

    async def sleep_until(self, t_ns: int) -> None: ...


class MonotonicClock:
    """Wall time from ``time.monotonic_ns``; sleeps with asyncio, finishing with a short spin.

    asyncio's timer resolution on Linux is about 1 ms, so a plain ``asyncio.sleep`` makes a 250 Hz
    loop jitter by up to a millisecond. We sleep to ``spin_ns`` before the deadline and then yield
    (``asyncio.sleep(0)``) until it arrives, which keeps other tasks running.
    """

    realtime = True

    def __init__(self, spin_ns: int = 1_200_000) -> None:
        self._spin_ns = spin_ns

    def now_ns(self) -> int:
        return time.monotonic_ns()

    async def sleep_until(self, t_ns: int) -> None:
        dt = t_ns - time.monotonic_ns() - self._spin_ns
        if dt > 0:
            await asyncio.sleep(dt / 1e9)
        while time.monotonic_ns() < t_ns:
            await asyncio.sleep(0)


class ManualClock:
    """Simulated time moved only by :meth:`advance_to` (lockstep driver, replay, tests).

    ``sleep_until`` parks the caller on a future that is resolved once simulated time reaches its
    deadline; waiters are woken in deadline order (ties in arrival order), so runs are deterministic.
    """

    realtime = False

    def __init__(self, t0_ns: int = 0) -> None:
        self._t_ns = t0_ns
        self._heap: list[tuple[int, int, asyncio.Future[None]]] = []
        self._seq = itertools.count()

    def now_ns(self) -> int:
        return self._t_ns

    def next_deadline_ns(self) -> int | None:
        while self._heap and self._heap[0][2].done():
            heapq.heappop(self._heap)
        return self._heap[0][0] if self._heap else None

    def advance_to(self, t_ns: int) -> None:
        if t_ns < self._t_ns:
            return
        self._t_ns = t_ns
        while self._heap and self._heap[0][0] <= t_ns:
            _, _, fut = heapq.heappop(self._heap)
            if not fut.done():
                fut.set_result(None)

    async def sleep_until(self, t_ns: int) -> None:
        if t_ns <= self._t_ns:
            await asyncio.sleep(0)
            return
        fut: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        heapq.heappush(self._heap, (t_ns, next(self._seq), fut))
        await fut


async def settle(max_rounds: int = 200) -> None:
    """Yield until the running loop has no ready callbacks (used by lockstep drivers).

    Reads the event loop's ready queue (CPython's ``BaseEventLoop._ready``); falls back to a fixed
    number of yields on loops without it.
    """
    loop = asyncio.get_running_loop()
    ready = getattr(loop, "_ready", None)
    for _ in range(max_rounds):
        await asyncio.sleep(0)
        if ready is not None and len(ready) == 0:
            return
