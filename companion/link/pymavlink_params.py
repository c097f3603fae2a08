"""The MAVLink parameter protocol of :class:`~companion.link.pymavlink_link.PymavlinkLink`.

PARAM_REQUEST_READ / PARAM_SET / PARAM_REQUEST_LIST over the link's waiters: every answer is a
PARAM_VALUE from the autopilot, matched by name (or collected by index for the whole list), with
retries timed on the injected clock. Integer parameters travel byte-wise in the float field
(``mavcommon.codec``), as PX4 does.
"""

from __future__ import annotations

import asyncio
import struct
from typing import Any, Callable

from companion.errors import LinkError, LinkTimeout
from companion.link.link_core import LinkBase
from mavcommon.codec import (MavlinkCodec, encode_param_set, param_bytes_to_value, param_id_str,
                             param_value_raw, param_value_to_bytes)


class PymavlinkParams(LinkBase):
    """Parameter reads, writes and the full list; the link supplies the framing below."""

    codec: MavlinkCodec
    counters: Any
    _param_locks: dict[str, asyncio.Lock]

    send_message: Callable[[Any], None]
    _write_frame: Callable[[str, bytes, Callable[[], dict[str, Any]]], None]
    _from_target: Callable[[Any], bool]

    def _param_lock(self, name: str) -> asyncio.Lock:
        return self._param_locks.setdefault(name, asyncio.Lock())

    @staticmethod
    def _check_param_name(name: str) -> bytes:
        nb = name.encode("ascii")
        if not 0 < len(nb) <= 16:
            raise ValueError(f"parameter name must have 1..16 ASCII characters, got {name!r}")
        return nb

    async def param_read(self, name: str, timeout_s: float = 1.0, retries: int = 3) -> tuple[float | int, int]:
        """PARAM_REQUEST_READ by name -> (value, MAV_PARAM_TYPE); integer types decoded byte-wise.

        Raises LinkTimeout after ``retries + 1`` attempts of ``timeout_s`` each.
        """
        nb = self._check_param_name(name)
        ts, tc = self._require_target()
        async with self._param_lock(name):
            w = self._add_waiter("PARAM_VALUE", lambda m: self._from_target(m) and param_id_str(m.param_id) == name)
            try:
                for attempt in range(retries + 1):
                    if attempt:
                        self.counters.param_retries += 1
                    self.send_message(self.codec.mav.param_request_read_encode(ts, tc, nb, -1))
                    if await self._wait(w.fut, self._deadline(timeout_s)):
                        m = w.fut.result()
                        return param_bytes_to_value(param_value_raw(m), m.param_type), m.param_type
                raise LinkTimeout(f"parameter {name}: no PARAM_VALUE after {retries + 1} requests")
            finally:
                self._remove_waiter("PARAM_VALUE", w)

    async def param_set(self, name: str, value: float | int, param_type: int, timeout_s: float = 1.0,
                        retries: int = 3) -> float | int:
        """PARAM_SET (byte-wise for integer types), verified by the echoed PARAM_VALUE.

        Returns the echoed value. Raises LinkError if the echo keeps disagreeing with ``value``
        (autopilot refused or clamped it) or has another type, LinkTimeout if nothing is echoed.
        """
        self._check_param_name(name)
        want = param_value_to_bytes(value, param_type)   # ValueError for bad values, before sending
        ts, tc = self._require_target()
        async with self._param_lock(name):
            mismatch: str | None = None
            for attempt in range(retries + 1):
                if attempt:
                    self.counters.param_retries += 1
                w = self._add_waiter("PARAM_VALUE", lambda m: self._from_target(m) and param_id_str(m.param_id) == name)
                try:
                    frame = encode_param_set(self.codec, ts, tc, name, value, param_type)
                    self._write_frame("PARAM_SET", frame, lambda: {
                        "mavpackettype": "PARAM_SET", "target_system": ts, "target_component": tc,
                        "param_id": name, "param_value": struct.unpack("<f", want)[0], "param_type": param_type})
                    if not await self._wait(w.fut, self._deadline(timeout_s)):
                        continue
                    m = w.fut.result()
                finally:
                    self._remove_waiter("PARAM_VALUE", w)
                raw = param_value_raw(m)
                echo = param_bytes_to_value(raw, m.param_type)
                if m.param_type != param_type:
                    raise LinkError(f"parameter {name}: set as MAV_PARAM_TYPE {param_type}, "
                                    f"autopilot has type {m.param_type} (value {echo})")
                if raw == want:
                    return echo
                mismatch = f"parameter {name}: set to {value}, autopilot reports {echo}"
                self._log.warning("%s (attempt %d)", mismatch, attempt + 1)
            if mismatch:
                raise LinkError(mismatch)
            raise LinkTimeout(f"parameter {name}: no PARAM_VALUE echo after {retries + 1} PARAM_SETs")

    async def param_fetch_all(self, timeout_s: float = 30.0, gap_s: float = 0.5,
                              rounds: int = 5) -> dict[str, tuple[float | int, int]]:
        """PARAM_REQUEST_LIST; indices still missing after a ``gap_s`` pause are re-requested
        one by one (PARAM_REQUEST_READ by index), up to ``rounds`` times.

        Returns ``name -> (value, MAV_PARAM_TYPE)``. Raises LinkTimeout (naming how many are
        missing) if the list is incomplete after ``timeout_s`` or ``rounds``.
        """
        ts, tc = self._require_target()
        by_index: dict[int, tuple[str, float | int, int]] = {}
        count: list[int | None] = [None]
        loop = asyncio.get_running_loop()
        progress: list[asyncio.Future] = [loop.create_future()]

        def pred(m: Any) -> bool:     # used as a tap: records, never completes the waiter
            if self._from_target(m) and m.param_index != 65535:
                if count[0] is None:
                    count[0] = m.param_count
                if m.param_index not in by_index and m.param_index < m.param_count:
                    by_index[m.param_index] = (param_id_str(m.param_id),
                                               param_bytes_to_value(param_value_raw(m), m.param_type),
                                               m.param_type)
                    if not progress[0].done():
                        progress[0].set_result(None)
            return False

        w = self._add_waiter("PARAM_VALUE", pred)
        overall = self._deadline(timeout_s)
        try:
            self.send_message(self.codec.mav.param_request_list_encode(ts, tc))
            done_rounds = 0
            while count[0] is None or len(by_index) < count[0]:
                if self.clock.now_ns() >= overall:
                    break
                progress[0] = loop.create_future()
                if await self._wait(progress[0], min(overall, self._deadline(gap_s))):
                    continue
                if count[0] is None:          # nothing at all yet: ask for the list again
                    if done_rounds >= rounds:
                        break
                    done_rounds += 1
                    self.send_message(self.codec.mav.param_request_list_encode(ts, tc))
                    continue
                if done_rounds >= rounds:
                    break
                done_rounds += 1
                missing = [i for i in range(count[0]) if i not in by_index]
                self.counters.param_retries += len(missing)
                for i in missing:
                    self.send_message(self.codec.mav.param_request_read_encode(ts, tc, b"", i))
            if count[0] is None or len(by_index) < count[0]:
                got, n = len(by_index), count[0]
                raise LinkTimeout(f"parameter list incomplete: {got} of {n if n is not None else '?'} received")
            return {name: (value, ptype) for name, value, ptype in by_index.values()}
        finally:
            self._remove_waiter("PARAM_VALUE", w)
