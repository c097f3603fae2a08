"""What both link backends share: :class:`LinkBase`.

A backend (pymavlink framing over our transports, or MAVSDK 4) only adds how it opens, closes and
sends; everything the two do the same way lives here, so they cannot drift apart:

* the listener fan-out: typed samples, raw messages in and out (listener errors are counted
  and logged, never raised into the receive path);
* waiters: futures parked per message type (and ``"_STATUS"`` for vehicle status), resolved on
  the receive path and timed out on the injected clock (simulated time in lockstep);
* received telemetry -> samples (``companion.link.convert``), vehicle status from HEARTBEAT and
  EXTENDED_SYS_STATE, STATUSTEXT logging, ``connected``;
* the setpoint check, the PX4 mode verbs and the stream requests of ``start()``.
"""

from __future__ import annotations

import abc
import asyncio
import logging
import math
from collections import deque
from typing import Any, Callable, Mapping, Self

from pymavlink.dialects.v20 import common as M

from companion.clock import Clock, MonotonicClock
from companion.errors import CommandRejected, LinkError, LinkTimeout
from companion.link import convert
from companion.link.base import MessageListener, Sample, SampleListener
from companion.types import RateThrustSetpoint, VehicleStatus
from mavcommon.px4 import PX4_AUTO_LAND, PX4_AUTO_LOITER, PX4_AUTO_TAKEOFF, PX4_MAIN_AUTO, PX4_MAIN_OFFBOARD

log = logging.getLogger(__name__)

MAV_RESULT_ACCEPTED = 0

#: Streams requested by ``start()`` when ``stream_rates`` is not given: msg id -> Hz (0 = off).
#: ATTITUDE_QUATERNION is switched off because it would duplicate every AttitudeSample.
DEFAULT_STREAM_RATES: dict[int, float] = {
    M.MAVLINK_MSG_ID_ATTITUDE: 250.0,
    M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 0.0,
    M.MAVLINK_MSG_ID_HIGHRES_IMU: 100.0,
    M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 50.0,
    M.MAVLINK_MSG_ID_DISTANCE_SENSOR: 50.0,
    M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 5.0,
}

#: Received message -> sample converter (``None`` from a converter: not a sample we use).
SAMPLE_CONVERTERS: dict[str, Callable[[Any], Sample | None]] = {
    "ATTITUDE": convert.attitude_from_attitude,
    "ATTITUDE_QUATERNION": convert.attitude_from_quaternion,
    "HIGHRES_IMU": convert.imu_from_highres,
    "LOCAL_POSITION_NED": convert.local_position_from,
    "DISTANCE_SENSOR": convert.distance_from,
}

_STATUSTEXT_LEVELS = {0: logging.CRITICAL, 1: logging.CRITICAL, 2: logging.CRITICAL, 3: logging.ERROR,
                      4: logging.WARNING, 5: logging.INFO, 6: logging.INFO, 7: logging.DEBUG}


def command_name(command: int) -> str:
    e = M.enums["MAV_CMD"].get(command)
    return f"{e.name} ({command})" if e is not None else f"command {command}"


def result_name(result: int) -> str:
    e = M.enums["MAV_RESULT"].get(result)
    return f"{e.name} ({result})" if e is not None else f"MAV_RESULT {result}"


def msg_name(msg_id: int) -> str:
    cls = M.mavlink_map.get(msg_id)
    return cls.msgname if cls is not None else str(msg_id)


class _Waiter:
    __slots__ = ("pred", "fut")

    def __init__(self, pred: Callable[[Any], bool], fut: asyncio.Future) -> None:
        self.pred = pred
        self.fut = fut


class LinkBase(abc.ABC):
    """The backend-independent half of an :class:`~companion.link.base.AutopilotLink`.

    A backend implements the abstract methods: :meth:`_open` (connect and discover the
    autopilot), :meth:`_shutdown` (release everything; it must call :meth:`_fail_waiters`),
    :meth:`send_rates`, :meth:`set_px4_mode` and :meth:`set_message_interval`. It also provides
    ``counters`` (an object with a ``listener_errors`` attribute, or it overrides
    :meth:`_count_listener_error`) and sets ``_log`` to its module's logger, so records keep the
    backend's name.
    """

    _log: logging.Logger = log

    def __init__(self, clock: Clock | None, stream_rates: Mapping[int, float] | None,
                 heartbeat_timeout_s: float) -> None:
        self.clock: Clock = clock if clock is not None else MonotonicClock()
        self.stream_rates = dict(DEFAULT_STREAM_RATES if stream_rates is None else stream_rates)
        self.heartbeat_timeout_s = heartbeat_timeout_s
        self.target_system: int | None = None
        self.target_component: int | None = None
        self.last_heartbeat_ns: int | None = None
        self.stream_results: dict[int, int | None] = {}
        self.statustexts: deque[tuple[int, int, str]] = deque(maxlen=64)  # (t_ns, severity, text)
        self._status: VehicleStatus | None = None
        self._landed_state = 0
        self._sample_listeners: list[SampleListener] = []
        self._msg_listeners: list[MessageListener] = []
        self._waiters: dict[str, list[_Waiter]] = {}
        self._started = False
        self._closed = False
        self._telemetry_handlers: dict[str, Callable[[Any, int], None]] = {
            **{name: self._sample_handler(conv) for name, conv in SAMPLE_CONVERTERS.items()},
            "EXTENDED_SYS_STATE": self._on_extended_sys_state}

    # ------------------------------------------------------------------ lifecycle
    async def __aenter__(self) -> Self:
        await self.start()
        return self

    async def __aexit__(self, *exc: Any) -> None:
        await self.close()

    async def start(self, timeout_s: float = 10.0) -> None:
        """Connect, wait for the autopilot (at most ``timeout_s``), request ``stream_rates``.

        On any failure the link is closed before the error propagates.

        Raises
        ------
        LinkError
            The connection cannot be opened, or the link was closed.
        LinkTimeout
            No autopilot within ``timeout_s``.
        """
        if self._closed:
            raise LinkError("link is closed; create a new one")
        if self._started:
            return
        self._started = True
        try:
            await self._open(timeout_s)
            if self.stream_rates:
                await self.request_streams(self.stream_rates)
        except BaseException:
            await self.close()
            raise

    async def close(self) -> None:
        """Release the backend and fail pending waits with LinkError. Idempotent."""
        if self._closed:
            return
        self._closed = True
        await self._shutdown(LinkError("link closed"))

    @abc.abstractmethod
    async def _open(self, timeout_s: float) -> None:
        """Connect and wait (at most ``timeout_s``) until the autopilot is known."""

    @abc.abstractmethod
    async def _shutdown(self, err: LinkError) -> None:
        """Release the connection; fail every pending wait with ``err``."""

    def _fail_waiters(self, err: LinkError) -> None:
        for ws in self._waiters.values():
            for w in ws:
                if not w.fut.done():
                    w.fut.set_exception(err)
                    w.fut.exception()      # retrieved: no "never retrieved" log if nobody waits
        self._waiters.clear()

    def _require_target(self) -> tuple[int, int]:
        if self._closed:
            raise LinkError("link closed")
        if self.target_system is None or self.target_component is None:
            raise LinkError("autopilot not discovered yet (await start() first)")
        return self.target_system, self.target_component

    # ------------------------------------------------------------------ listeners / state
    def add_sample_listener(self, fn: SampleListener) -> None:
        self._sample_listeners.append(fn)

    def add_message_listener(self, fn: MessageListener) -> None:
        self._msg_listeners.append(fn)

    @property
    def status(self) -> VehicleStatus | None:
        return self._status

    @property
    def connected(self) -> bool:
        """An autopilot HEARTBEAT arrived within ``heartbeat_timeout_s`` (injected clock)."""
        return (self.last_heartbeat_ns is not None and
                self.clock.now_ns() - self.last_heartbeat_ns < self.heartbeat_timeout_s * 1e9)

    def _count_listener_error(self) -> None:
        self.counters.listener_errors += 1   # type: ignore[attr-defined]

    def _emit(self, sample: Sample, t_ns: int) -> None:
        for fn in self._sample_listeners:
            try:
                fn(sample, t_ns)
            except Exception:
                self._count_listener_error()
                self._log.exception("sample listener raised")

    def _notify(self, direction: str, name: str, fields: dict[str, Any], raw: bytes, t_ns: int) -> None:
        for fn in self._msg_listeners:
            try:
                fn(direction, name, fields, raw, t_ns)
            except Exception:
                self._count_listener_error()
                self._log.exception("message listener raised")

    def _notify_out(self, name: str, fields: dict[str, Any], frame: bytes = b"") -> None:
        """Offer a message we sent to the message listeners (``frame`` empty when not exposed)."""
        if self._msg_listeners:
            self._notify("out", name, fields, bytes(frame), self.clock.now_ns())

    # ------------------------------------------------------------------ waiting
    def _deadline(self, timeout_s: float) -> int:
        return self.clock.now_ns() + int(timeout_s * 1e9)

    async def _wait(self, fut: asyncio.Future, deadline_ns: int) -> bool:
        """Wait for ``fut`` or the clock reaching ``deadline_ns``; True if ``fut`` is done."""
        if fut.done():
            return True
        sleeper = asyncio.ensure_future(self.clock.sleep_until(deadline_ns))
        try:
            await asyncio.wait((fut, sleeper), return_when=asyncio.FIRST_COMPLETED)
        finally:
            sleeper.cancel()
        return fut.done()

    def _add_waiter(self, key: str, pred: Callable[[Any], bool]) -> _Waiter:
        if self._closed:
            raise LinkError("link closed")
        w = _Waiter(pred, asyncio.get_running_loop().create_future())
        self._waiters.setdefault(key, []).append(w)
        return w

    def _remove_waiter(self, key: str, w: _Waiter) -> None:
        ws = self._waiters.get(key)
        if ws and w in ws:
            ws.remove(w)

    def _resolve_waiters(self, key: str, obj: Any, guard: bool = True) -> None:
        """Complete the pending waiters of ``key`` whose predicate accepts ``obj``; with ``guard``
        a raising predicate is logged and counts as "not yet"."""
        ws = self._waiters.get(key)
        if not ws:
            return
        for w in list(ws):
            if w.fut.done():
                continue
            if not guard:
                ok = w.pred(obj)
            else:
                try:
                    ok = w.pred(obj)
                except Exception:
                    self._log.exception("waiter predicate raised")
                    ok = False
            if ok:
                w.fut.set_result(obj)

    async def wait_for_status(self, pred: Callable[[VehicleStatus], bool], timeout_s: float = 5.0) -> VehicleStatus:
        """Return the first status (current one included) satisfying ``pred``; LinkTimeout otherwise."""
        if self._status is not None and pred(self._status):
            return self._status
        w = self._add_waiter("_STATUS", pred)
        try:
            if not await self._wait(w.fut, self._deadline(timeout_s)):
                raise LinkTimeout(f"vehicle status condition not met within {timeout_s} s (last: {self._status})")
            return w.fut.result()
        finally:
            self._remove_waiter("_STATUS", w)

    # ------------------------------------------------------------------ received telemetry
    def _sample_handler(self, conv: Callable[[Any], Sample | None]) -> Callable[[Any, int], None]:
        def handle(m: Any, t_ns: int) -> None:
            s = conv(m)
            if s is not None:
                self._emit(s, t_ns)
        return handle

    def _set_status(self, s: VehicleStatus) -> None:
        self._status = s
        self._emit(s, s.t_rx_ns)
        self._resolve_waiters("_STATUS", s, guard=False)

    def _status_from_heartbeat(self, m: Any, t_ns: int) -> None:
        self._set_status(VehicleStatus(t_ns, bool(m.base_mode & convert.MAV_MODE_FLAG_SAFETY_ARMED),
                                       m.custom_mode, m.system_status, self._landed_state))

    def _on_extended_sys_state(self, m: Any, t_ns: int) -> None:
        self._landed_state = m.landed_state
        s = self._status
        if s is not None:
            self._set_status(VehicleStatus(t_ns, s.armed, s.custom_mode, s.system_status, m.landed_state))

    def _statustext(self, t_ns: int, severity: int, text: str) -> None:
        self.statustexts.append((t_ns, severity, text))
        self._log.log(_STATUSTEXT_LEVELS.get(severity, logging.INFO), "autopilot: %s", text)

    # ------------------------------------------------------------------ sending
    @abc.abstractmethod
    def send_rates(self, sp: RateThrustSetpoint, t_boot_ms: int) -> None:
        """Send SET_ATTITUDE_TARGET (type_mask 128) now; never blocks, never awaits."""

    @staticmethod
    def _check_setpoint(sp: RateThrustSetpoint) -> tuple[float, float, float, float]:
        """(roll, pitch, yaw rate, thrust) of ``sp``; ValueError if any is not finite."""
        r, p, y, th = sp.roll_rate_rad_s, sp.pitch_rate_rad_s, sp.yaw_rate_rad_s, sp.thrust_norm
        if not (math.isfinite(r) and math.isfinite(p) and math.isfinite(y) and math.isfinite(th)):
            raise ValueError(f"refusing to send a non-finite setpoint: {sp}")
        return r, p, y, th

    def _setpoint_fields(self, t_ms: int, q: list[float], r: float, p: float, y: float,
                         th: float) -> dict[str, Any]:
        """SET_ATTITUDE_TARGET (type_mask 128) as offered to the message listeners."""
        return {"mavpackettype": "SET_ATTITUDE_TARGET", "time_boot_ms": t_ms,
                "target_system": self.target_system, "target_component": self.target_component,
                "type_mask": 128, "q": q, "body_roll_rate": r, "body_pitch_rate": p,
                "body_yaw_rate": y, "thrust": th}

    # ------------------------------------------------------------------ modes and streams
    @abc.abstractmethod
    async def set_px4_mode(self, main_mode: int, sub_mode: int = 0) -> None:
        """Switch PX4 to (main, sub) mode; CommandRejected / LinkTimeout when it does not."""

    @abc.abstractmethod
    async def set_message_interval(self, msg_id: int, rate_hz: float) -> None:
        """Ask for ``msg_id`` at ``rate_hz`` (<= 0: off); CommandRejected / LinkTimeout on refusal."""

    async def start_offboard(self) -> None:
        """Switch to OFFBOARD; setpoints must already be streaming (>= 2 Hz, better >= 1 s)."""
        await self.set_px4_mode(PX4_MAIN_OFFBOARD)

    async def hold(self) -> None:
        await self.set_px4_mode(PX4_MAIN_AUTO, PX4_AUTO_LOITER)

    async def land(self) -> None:
        await self.set_px4_mode(PX4_MAIN_AUTO, PX4_AUTO_LAND)

    async def takeoff(self) -> None:
        await self.set_px4_mode(PX4_MAIN_AUTO, PX4_AUTO_TAKEOFF)

    async def request_streams(self, rates: Mapping[int, float]) -> dict[int, int | None]:
        """:meth:`set_message_interval` for each ``msg_id -> Hz``; never raises on refusal.

        Returns ``msg_id -> MAV_RESULT`` (None = no answer); also stored in ``stream_results``.
        Failures are logged as warnings.
        """
        out: dict[int, int | None] = {}
        for msg_id, hz in rates.items():
            try:
                await self.set_message_interval(msg_id, hz)
                out[msg_id] = MAV_RESULT_ACCEPTED
            except CommandRejected as exc:
                out[msg_id] = exc.result
                self._log.warning("stream %s at %g Hz refused: %s", msg_name(msg_id), hz, exc)
            except LinkTimeout:
                out[msg_id] = None
                self._log.warning("stream %s at %g Hz: no answer", msg_name(msg_id), hz)
        self.stream_results.update(out)
        return out
