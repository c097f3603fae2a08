"""AutopilotLink over our own asyncio transports and the pymavlink codec.

Everything that waits (discovery, COMMAND_ACK, PARAM_VALUE, the heartbeat period) waits on the
injected clock (``companion.clock``): with :class:`~companion.clock.MonotonicClock` that is real
time, with :class:`~companion.clock.ManualClock` in lockstep it is simulated time, so a timeout
of 1.5 s means 1.5 s of *simulated* time and never fires while the simulation is paused. A wait is
``asyncio.wait({answer_future, clock.sleep_until(deadline)}, FIRST_COMPLETED)``.

Received bytes are decoded synchronously inside the transport callback (or inside
``MemoryTransport.feed`` in lockstep), so sample listeners run before ``feed`` returns.
"""

from __future__ import annotations

import asyncio
import logging
import math
import struct
from collections import deque
from dataclasses import dataclass
from types import ModuleType
from typing import Any, Callable, Mapping

from pymavlink.dialects.v20 import common as mavlink

from companion.clock import Clock, MonotonicClock
from companion.errors import CommandRejected, LinkError, LinkTimeout
from companion.link import convert
from companion.link.base import MessageListener, Sample, SampleListener
from companion.link.transport import Transport, UdpTransport, make_transport
from companion.types import RateThrustSetpoint, VehicleStatus
from mavcommon.codec import (MavlinkCodec, encode_param_set, param_bytes_to_value, param_id_str,
                             param_value_raw, param_value_to_bytes)
from mavcommon.px4 import (ATTITUDE_IGNORE, PX4_AUTO_LAND, PX4_AUTO_LOITER, PX4_AUTO_TAKEOFF, PX4_MAIN_AUTO,
                           PX4_MAIN_OFFBOARD)

log = logging.getLogger(__name__)

M = mavlink
MAV_TYPE_ONBOARD_CONTROLLER = 18
MAV_AUTOPILOT_INVALID = 8
MAV_STATE_ACTIVE = 4
MAV_RESULT_ACCEPTED = 0
MAV_RESULT_IN_PROGRESS = 5
ARM_FORCE_MAGIC = 21196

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

_STATUSTEXT_LEVELS = {0: logging.CRITICAL, 1: logging.CRITICAL, 2: logging.CRITICAL, 3: logging.ERROR,
                      4: logging.WARNING, 5: logging.INFO, 6: logging.INFO, 7: logging.DEBUG}


def command_name(command: int) -> str:
    e = M.enums["MAV_CMD"].get(command)
    return f"{e.name} ({command})" if e is not None else f"command {command}"


def result_name(result: int) -> str:
    e = M.enums["MAV_RESULT"].get(result)
    return f"{e.name} ({result})" if e is not None else f"MAV_RESULT {result}"


@dataclass(slots=True)
class LinkCounters:
    """Link-level counters (the codec and the transport have their own ``stats``)."""

    rx_frames: int = 0          # frames decoded (all sources)
    bad_frames: int = 0         # CRC/format errors (mirror of codec stats)
    tx_frames: int = 0
    own_echo_frames: int = 0    # frames carrying our own sysid/compid (router echo), ignored
    commands_sent: int = 0      # COMMAND_LONG frames incl. retries
    command_retries: int = 0
    command_timeouts: int = 0
    command_rejections: int = 0
    param_retries: int = 0
    setpoints_sent: int = 0
    listener_errors: int = 0


class _Waiter:
    __slots__ = ("pred", "fut")

    def __init__(self, pred: Callable[[Any], bool], fut: asyncio.Future) -> None:
        self.pred = pred
        self.fut = fut


class PymavlinkLink:
    """PX4 companion link built on pymavlink's codec and asyncio transports.

    Parameters
    ----------
    url_or_transport : str or Transport
        A MAVSDK-style URL (``udpin://0.0.0.0:14540``, ``serial:///dev/ttyAMA0:921600``, ...) or a
        ready transport such as ``MemoryTransport(sim.write)`` for lockstep.
    sysid, compid : int
        Our identity: PX4 companions use the autopilot's sysid (1) and compid 191.
    clock : Clock, optional
        Time source for receive stamps, timeouts and the heartbeat (default MonotonicClock).
    stream_rates : mapping msg_id -> Hz, optional
        Requested with SET_MESSAGE_INTERVAL by ``start()``; None = :data:`DEFAULT_STREAM_RATES`,
        ``{}`` = request nothing.
    heartbeat_period_s : float
        Our HEARTBEAT period (1 Hz by default; sent from ``start()`` on, also before discovery).
    autopilot_compid : int
        Component id accepted at discovery (PX4 autopilot = 1).
    in_progress_timeout_s : float
        How long a command may stay IN_PROGRESS after its last progress ACK.
    heartbeat_timeout_s : float
        ``connected`` turns False this long after the last autopilot HEARTBEAT.
    signing : SigningState, optional
        MAVLink 2 signing (:mod:`companion.link.signing`): sign every frame we send; with
        ``signing.require`` drop unsigned, wrongly signed and replayed input before it is decoded
        into samples, statuses or ACKs.
    lock_peer : bool
        With ``signing`` on a ``udpin`` transport: pin the peer to the address of the first
        datagram holding a validly signed frame (signature and timestamp checked, not one of our
        own sysid/compid); datagrams from other addresses are then dropped unread and counted
        (``stats["rx_foreign_dropped"]``). With ``signing.require`` nothing is sent before that
        (an unsigned sender never becomes the peer); without it the peer is learned from the
        first datagram as usual and replaced by the first validly signed sender.
    """

    def __init__(self, url_or_transport: str | Transport, sysid: int = 1, compid: int = 191, *,
                 clock: Clock | None = None, stream_rates: Mapping[int, float] | None = None,
                 heartbeat_period_s: float = 1.0, autopilot_compid: int = 1,
                 in_progress_timeout_s: float = 10.0, heartbeat_timeout_s: float = 3.0,
                 dialect: ModuleType = mavlink, signing: Any = None, lock_peer: bool = True) -> None:
        if isinstance(url_or_transport, Transport):
            self.transport = url_or_transport
        else:
            self.transport = make_transport(url_or_transport)
        self.codec = MavlinkCodec(sysid, compid, dialect=dialect, signing=signing)
        self.clock: Clock = clock if clock is not None else MonotonicClock()
        self.stream_rates = dict(DEFAULT_STREAM_RATES if stream_rates is None else stream_rates)
        self.heartbeat_period_s = heartbeat_period_s
        self.autopilot_compid = autopilot_compid
        self.in_progress_timeout_s = in_progress_timeout_s
        self.heartbeat_timeout_s = heartbeat_timeout_s
        self.counters = LinkCounters()
        self.lock_peer = bool(lock_peer)
        self._lock_pending = False       # udpin + signing: waiting for the first validly signed datagram
        self._lock_seen = False          # this datagram held a validly signed frame of another component
        self.target_system: int | None = None
        self.target_component: int | None = None
        self.autopilot_type: int | None = None
        self.vehicle_type: int | None = None
        self.last_heartbeat_ns: int | None = None
        self.stream_results: dict[int, int | None] = {}
        self.statustexts: deque[tuple[int, int, str]] = deque(maxlen=64)  # (t_ns, severity, text)
        self._status: VehicleStatus | None = None
        self._landed_state = 0
        self._sample_listeners: list[SampleListener] = []
        self._msg_listeners: list[MessageListener] = []
        self._waiters: dict[str, list[_Waiter]] = {}
        self._cmd_locks: dict[int, asyncio.Lock] = {}
        self._param_locks: dict[str, asyncio.Lock] = {}
        self._tasks: set[asyncio.Task] = set()
        self._discovered: asyncio.Future[None] | None = None
        self._started = False
        self._closed = False
        self._handlers: dict[str, Callable[[Any, int], None]] = {
            "HEARTBEAT": self._on_heartbeat,
            "EXTENDED_SYS_STATE": self._on_extended_sys_state,
            "ATTITUDE": self._on_attitude,
            "ATTITUDE_QUATERNION": self._on_attitude_quaternion,
            "HIGHRES_IMU": self._on_highres_imu,
            "LOCAL_POSITION_NED": self._on_local_position,
            "DISTANCE_SENSOR": self._on_distance,
            "STATUSTEXT": self._on_statustext,
        }

    # ------------------------------------------------------------------ lifecycle
    async def __aenter__(self) -> "PymavlinkLink":
        await self.start()
        return self

    async def __aexit__(self, *exc: Any) -> None:
        await self.close()

    async def start(self, timeout_s: float = 10.0) -> None:
        """Open the transport, start our heartbeat, wait for the autopilot, request streams.

        Raises
        ------
        LinkError
            The transport cannot be opened, or the link was closed.
        LinkTimeout
            No autopilot HEARTBEAT within ``timeout_s`` (on the injected clock).
        """
        if self._closed:
            raise LinkError("link is closed; create a new one")
        if self._started:
            return
        self._started = True
        loop = asyncio.get_running_loop()
        self._discovered = loop.create_future()
        try:
            self._setup_peer_lock()
            self.transport.set_receiver(self._on_bytes)
            await self.transport.open()
            self._spawn(self._heartbeat_loop(), "heartbeat")
            if not await self._wait(self._discovered, self._deadline(timeout_s)):
                hint = ""
                if self.codec.stats.rejected_signature:
                    sg = self.codec.signing
                    why = sg.last_reject[0].value if sg is not None and sg.last_reject else "?"
                    hint = (f"; {self.codec.stats.rejected_signature} frames dropped by MAVLink signing "
                            f"(last: {why}): does the autopilot use the same key and sign its output?")
                raise LinkTimeout(f"no autopilot HEARTBEAT on {self.transport.endpoint.url} within "
                                  f"{timeout_s} s (frames received: {self.counters.rx_frames}{hint})")
            self._discovered.result()
            log.info("autopilot %d/%d found (autopilot type %s, vehicle type %s)", self.target_system,
                     self.target_component, self.autopilot_type, self.vehicle_type)
            if self.stream_rates:
                await self.request_streams(self.stream_rates)
        except BaseException:
            await self.close()
            raise

    async def close(self) -> None:
        """Cancel our tasks, fail pending waits with LinkError, close the transport. Idempotent."""
        if self._closed:
            return
        self._closed = True
        tasks = list(self._tasks)
        for t in tasks:
            t.cancel()
        if tasks:
            await asyncio.gather(*tasks, return_exceptions=True)
        self._tasks.clear()
        err = LinkError("link closed")
        for ws in self._waiters.values():
            for w in ws:
                if not w.fut.done():
                    w.fut.set_exception(err)
                    w.fut.exception()      # retrieved: no "never retrieved" log if nobody waits
        self._waiters.clear()
        if self._discovered is not None and not self._discovered.done():
            self._discovered.set_exception(err)
            self._discovered.exception()
        self.transport.set_receiver(None)
        await self.transport.close()

    def enable_signing(self, signing: Any) -> None:
        """Switch MAVLink 2 signing on (a :class:`~companion.link.signing.SigningState`) before
        :meth:`start`; see the class docstring."""
        if self._started:
            raise LinkError("enable_signing() must be called before start()")
        self.codec.signing = signing

    @property
    def signing(self) -> Any:
        return self.codec.signing

    @property
    def peer_locked(self) -> bool:
        """The transport's peer is pinned to an authenticated (validly signing) address."""
        return getattr(self.transport, "locked_peer", None) is not None

    def _setup_peer_lock(self) -> None:
        sg, tr = self.codec.signing, self.transport
        if not (self.lock_peer and sg is not None and isinstance(tr, UdpTransport)
                and tr.endpoint.scheme == "udpin" and tr.locked_peer is None):
            return
        self._lock_pending = True
        tr.learn_peer = not sg.require
        sg.on_valid = self._on_signed_valid

    def _on_signed_valid(self, sysid: int, compid: int) -> None:
        # a reflected copy of our own signed frames is a valid frame too, but proves nothing
        # about its sender: only other components' frames authenticate an address
        if sysid != self.codec.sysid or compid != self.codec.compid:
            self._lock_seen = True

    def _spawn(self, coro: Any, name: str) -> asyncio.Task:
        task = asyncio.get_running_loop().create_task(coro, name=f"{type(self).__name__}.{name}")
        self._tasks.add(task)
        task.add_done_callback(self._task_done)
        return task

    def _task_done(self, task: asyncio.Task) -> None:
        self._tasks.discard(task)
        if not task.cancelled() and task.exception() is not None:
            log.error("link task %s died", task.get_name(), exc_info=task.exception())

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

    @property
    def stats(self) -> dict[str, int]:
        """All counters flattened: link, codec and transport."""
        c, k, t = self.counters, self.codec.stats, self.transport.stats
        return {"rx_frames": k.rx_frames, "bad_frames": k.bad_frames, "unknown_frames": k.unknown_frames,
                "truncated_frames": k.truncated_frames, "garbage_bytes": k.garbage_bytes,
                "tx_frames": k.tx_frames, "tx_dropped": t.tx_dropped, "rx_bytes": k.rx_bytes,
                "tx_bytes": k.tx_bytes, "transport_errors": t.errors,
                "rx_foreign_dropped": t.rx_foreign_dropped, "peer_locked": int(self.peer_locked),
                "own_echo_frames": c.own_echo_frames, "commands_sent": c.commands_sent,
                "command_retries": c.command_retries, "command_timeouts": c.command_timeouts,
                "command_rejections": c.command_rejections, "param_retries": c.param_retries,
                "setpoints_sent": c.setpoints_sent, "listener_errors": c.listener_errors,
                "rejected_signature": k.rejected_signature,
                **({f"signing_{n}": v for n, v in self.codec.signing.stats.as_dict().items()}
                   if self.codec.signing is not None else {})}

    # ------------------------------------------------------------------ sending
    def send_message(self, msg: Any) -> None:
        """Encode a pymavlink message as our component and write it now."""
        frame = self.codec.encode(msg)
        self.transport.write(frame)
        self.counters.tx_frames += 1
        if self._msg_listeners:
            self._notify_out(msg.get_type(), msg.to_dict(), frame)

    def _write_frame(self, name: str, frame: bytes, fields: Callable[[], dict[str, Any]]) -> None:
        self.transport.write(frame)
        self.counters.tx_frames += 1
        if self._msg_listeners:
            self._notify_out(name, fields(), frame)

    def _notify_out(self, name: str, fields: dict[str, Any], frame: bytes) -> None:
        t_ns = self.clock.now_ns()
        for fn in self._msg_listeners:
            try:
                fn("out", name, fields, bytes(frame), t_ns)
            except Exception:
                self.counters.listener_errors += 1
                log.exception("message listener raised")

    def send_rates(self, sp: RateThrustSetpoint, t_boot_ms: int) -> None:
        """Write SET_ATTITUDE_TARGET (type_mask 128: rates + thrust, q = [1,0,0,0]) now.

        Synchronous, never awaits or blocks. Thrust is not clamped (PX4 does that).

        Raises
        ------
        ValueError
            A rate or the thrust is not finite (nothing is sent).
        LinkError
            The autopilot has not been discovered yet.
        """
        r, p, y, th = sp.roll_rate_rad_s, sp.pitch_rate_rad_s, sp.yaw_rate_rad_s, sp.thrust_norm
        if not (math.isfinite(r) and math.isfinite(p) and math.isfinite(y) and math.isfinite(th)):
            raise ValueError(f"refusing to send a non-finite setpoint: {sp}")
        ts, tc = self.target_system, self.target_component
        if ts is None:
            raise LinkError("send_rates() before the autopilot was discovered (await start() first)")
        t_ms = int(t_boot_ms) & 0xFFFFFFFF
        frame = self.codec.encode_set_attitude_target(t_ms, ts, tc, ATTITUDE_IGNORE, (1.0, 0.0, 0.0, 0.0),
                                                      r, p, y, th)
        self.transport.write(frame)
        self.counters.tx_frames += 1
        self.counters.setpoints_sent += 1
        if self._msg_listeners:
            self._notify_out("SET_ATTITUDE_TARGET", {
                "mavpackettype": "SET_ATTITUDE_TARGET", "time_boot_ms": t_ms, "target_system": ts,
                "target_component": tc, "type_mask": ATTITUDE_IGNORE, "q": [1.0, 0.0, 0.0, 0.0],
                "body_roll_rate": r, "body_pitch_rate": p, "body_yaw_rate": y, "thrust": th}, frame)

    def _send_heartbeat(self) -> None:
        self.send_message(self.codec.mav.heartbeat_encode(MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID,
                                                          0, 0, MAV_STATE_ACTIVE))

    async def _heartbeat_loop(self) -> None:
        period = int(self.heartbeat_period_s * 1e9)
        t_next = self.clock.now_ns()
        while True:
            self._send_heartbeat()
            t_next += period
            now = self.clock.now_ns()
            if t_next <= now:           # clock jumped (lockstep) or we were starved: no burst
                t_next = now + period
            await self.clock.sleep_until(t_next)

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

    def _add_waiter(self, msg_type: str, pred: Callable[[Any], bool]) -> _Waiter:
        if self._closed:
            raise LinkError("link closed")
        w = _Waiter(pred, asyncio.get_running_loop().create_future())
        self._waiters.setdefault(msg_type, []).append(w)
        return w

    def _remove_waiter(self, msg_type: str, w: _Waiter) -> None:
        ws = self._waiters.get(msg_type)
        if ws and w in ws:
            ws.remove(w)

    def _from_target(self, msg: Any) -> bool:
        return (msg.get_srcSystem() == self.target_system and
                msg.get_srcComponent() == self.target_component)

    async def wait_for_message(self, msg_type: str, pred: Callable[[Any], bool] | None = None,
                               timeout_s: float = 5.0) -> Any:
        """Next message of ``msg_type`` (e.g. "COMMAND_ACK") satisfying ``pred``; LinkTimeout otherwise."""
        w = self._add_waiter(msg_type, pred or (lambda m: True))
        try:
            if not await self._wait(w.fut, self._deadline(timeout_s)):
                raise LinkTimeout(f"no {msg_type} within {timeout_s} s")
            return w.fut.result()
        finally:
            self._remove_waiter(msg_type, w)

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

    def _require_target(self) -> tuple[int, int]:
        if self._closed:
            raise LinkError("link closed")
        if self.target_system is None or self.target_component is None:
            raise LinkError("autopilot not discovered yet (await start() first)")
        return self.target_system, self.target_component

    # ------------------------------------------------------------------ commands
    async def command_long(self, command: int, *params: float, timeout_s: float = 1.5,
                           retries: int = 3) -> int:
        """Send COMMAND_LONG to the autopilot and wait for its COMMAND_ACK.

        ``timeout_s`` is per attempt, on the injected clock; up to ``retries`` re-sends follow,
        each with ``confirmation`` incremented. After an IN_PROGRESS ACK the command is not
        re-sent and the wait is extended by ``in_progress_timeout_s`` per progress ACK. Unused
        params are sent as 0. Commands with the same id are serialised (the ACK names only the
        command id).

        Returns
        -------
        int
            MAV_RESULT_ACCEPTED (0).

        Raises
        ------
        CommandRejected
            The final ACK was not ACCEPTED (``.result`` is the MAV_RESULT).
        LinkTimeout
            No final ACK.
        """
        if len(params) > 7:
            raise ValueError(f"COMMAND_LONG takes at most 7 params, got {len(params)}")
        if retries < 0 or not timeout_s > 0:
            raise ValueError(f"need retries >= 0 and timeout_s > 0, got {retries}, {timeout_s}")
        p = [float(v) for v in params] + [0.0] * (7 - len(params))
        ts, tc = self._require_target()
        me = (self.codec.sysid, self.codec.compid)

        def is_ack(m: Any) -> bool:
            return (m.command == command and self._from_target(m)
                    and m.target_system in (0, me[0]) and m.target_component in (0, me[1]))

        lock = self._cmd_locks.setdefault(command, asyncio.Lock())
        async with lock:
            t_sent = self.clock.now_ns()
            w = self._add_waiter("COMMAND_ACK", is_ack)
            try:
                in_progress = False
                for attempt in range(retries + 1):
                    if attempt:
                        self.counters.command_retries += 1
                        log.info("%s: no ACK, re-sending (confirmation %d)", command_name(command), attempt)
                    self.counters.commands_sent += 1
                    self.send_message(self.codec.mav.command_long_encode(ts, tc, command, attempt & 0xFF, *p))
                    deadline = self._deadline(timeout_s)
                    while await self._wait(w.fut, deadline):
                        ack = w.fut.result()
                        if ack.result == MAV_RESULT_IN_PROGRESS:
                            in_progress = True
                            self._remove_waiter("COMMAND_ACK", w)
                            w = self._add_waiter("COMMAND_ACK", is_ack)
                            deadline = self._deadline(self.in_progress_timeout_s)
                            continue
                        if ack.result == MAV_RESULT_ACCEPTED:
                            return MAV_RESULT_ACCEPTED
                        self.counters.command_rejections += 1
                        texts = [s for (t, _, s) in self.statustexts if t >= t_sent]
                        text = (f"{command_name(command)} rejected: {result_name(ack.result)}"
                                + (f"; autopilot said: {' | '.join(texts)}" if texts else ""))
                        raise CommandRejected(command, ack.result, text)
                    if in_progress:
                        break
                self.counters.command_timeouts += 1
                raise LinkTimeout(f"{command_name(command)}: no final COMMAND_ACK "
                                  + ("after IN_PROGRESS" if in_progress
                                     else f"after {retries + 1} attempts of {timeout_s} s"))
            finally:
                self._remove_waiter("COMMAND_ACK", w)

    async def arm(self, force: bool = False) -> None:
        """COMPONENT_ARM_DISARM (400) p1 = 1; ``force`` sets p2 = 21196 (skip preflight checks)."""
        await self.command_long(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, ARM_FORCE_MAGIC if force else 0)

    async def disarm(self, force: bool = False) -> None:
        """COMPONENT_ARM_DISARM (400) p1 = 0; ``force`` (p2 = 21196) disarms even in flight."""
        await self.command_long(M.MAV_CMD_COMPONENT_ARM_DISARM, 0, ARM_FORCE_MAGIC if force else 0)

    async def set_px4_mode(self, main_mode: int, sub_mode: int = 0) -> None:
        """DO_SET_MODE (176): p1 = 1 (CUSTOM_MODE_ENABLED), p2 = main, p3 = sub."""
        await self.command_long(M.MAV_CMD_DO_SET_MODE, convert.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                main_mode, sub_mode)

    async def start_offboard(self) -> None:
        """Switch to OFFBOARD; setpoints must already be streaming (>= 2 Hz, better >= 1 s)."""
        await self.set_px4_mode(PX4_MAIN_OFFBOARD)

    async def hold(self) -> None:
        await self.set_px4_mode(PX4_MAIN_AUTO, PX4_AUTO_LOITER)

    async def land(self) -> None:
        await self.set_px4_mode(PX4_MAIN_AUTO, PX4_AUTO_LAND)

    async def takeoff(self) -> None:
        await self.set_px4_mode(PX4_MAIN_AUTO, PX4_AUTO_TAKEOFF)

    async def set_message_interval(self, msg_id: int, rate_hz: float) -> None:
        """SET_MESSAGE_INTERVAL (511): p1 = msg id, p2 = 1e6 / rate_hz us; rate_hz <= 0 disables (-1)."""
        interval_us = 1e6 / rate_hz if rate_hz > 0 else -1.0
        await self.command_long(M.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, interval_us)

    async def request_streams(self, rates: Mapping[int, float]) -> dict[int, int | None]:
        """SET_MESSAGE_INTERVAL for each ``msg_id -> Hz``; never raises on refusal.

        Returns ``msg_id -> MAV_RESULT`` (None = no ACK); also stored in ``stream_results``.
        Failures are logged as warnings.
        """
        out: dict[int, int | None] = {}
        for msg_id, hz in rates.items():
            try:
                await self.set_message_interval(msg_id, hz)
                out[msg_id] = MAV_RESULT_ACCEPTED
            except CommandRejected as exc:
                out[msg_id] = exc.result
                log.warning("stream %s at %g Hz refused: %s", _msg_name(msg_id), hz, exc)
            except LinkTimeout:
                out[msg_id] = None
                log.warning("stream %s at %g Hz: no ACK", _msg_name(msg_id), hz)
        self.stream_results.update(out)
        return out

    # ------------------------------------------------------------------ parameters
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
                log.warning("%s (attempt %d)", mismatch, attempt + 1)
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

    # ------------------------------------------------------------------ receiving
    def _on_bytes(self, data: bytes) -> None:
        t_ns = self.clock.now_ns()
        if self._lock_pending:
            self._lock_seen = False
            msgs = self.codec.decode(data, end_of_packet=self.transport.datagram)
            if self._lock_seen:
                self._lock_to_sender()
        else:
            msgs = self.codec.decode(data, end_of_packet=self.transport.datagram)
        self.counters.bad_frames = self.codec.stats.bad_frames
        for m in msgs:
            self._handle(m, t_ns)

    def _lock_to_sender(self) -> None:
        tr = self.transport
        addr = getattr(tr, "last_rx_addr", None)
        if addr is None or not isinstance(tr, UdpTransport):
            return
        tr.lock_peer(addr)
        self._lock_pending = False
        sg = self.codec.signing
        if sg is not None and sg.on_valid == self._on_signed_valid:
            sg.on_valid = None

    def _handle(self, m: Any, t_ns: int) -> None:
        self.counters.rx_frames += 1
        src_sys, src_comp = m.get_srcSystem(), m.get_srcComponent()
        if src_sys == self.codec.sysid and src_comp == self.codec.compid:
            self.counters.own_echo_frames += 1
            return
        name = m.get_type()
        if self._msg_listeners:
            fields = m.to_dict()
            raw = bytes(m.get_msgbuf())
            for fn in self._msg_listeners:
                try:
                    fn("in", name, fields, raw, t_ns)
                except Exception:
                    self.counters.listener_errors += 1
                    log.exception("message listener raised")
        handler = self._handlers.get(name)
        if handler is not None and (name == "HEARTBEAT" or
                                    (src_sys == self.target_system and src_comp == self.target_component)):
            handler(m, t_ns)
        ws = self._waiters.get(name)
        if ws:
            for w in list(ws):
                if not w.fut.done():
                    try:
                        ok = w.pred(m)
                    except Exception:
                        log.exception("waiter predicate raised")
                        ok = False
                    if ok:
                        w.fut.set_result(m)

    def _emit(self, sample: Sample, t_ns: int) -> None:
        for fn in self._sample_listeners:
            try:
                fn(sample, t_ns)
            except Exception:
                self.counters.listener_errors += 1
                log.exception("sample listener raised")

    def _on_heartbeat(self, m: Any, t_ns: int) -> None:
        src = (m.get_srcSystem(), m.get_srcComponent())
        if self.target_system is None:
            if m.autopilot == MAV_AUTOPILOT_INVALID or src[1] != self.autopilot_compid:
                return
            self.target_system, self.target_component = src
            self.autopilot_type, self.vehicle_type = m.autopilot, m.type
            if self._discovered is not None and not self._discovered.done():
                self._discovered.set_result(None)
        elif src != (self.target_system, self.target_component):
            return
        self.last_heartbeat_ns = t_ns
        self._set_status(VehicleStatus(t_ns, bool(m.base_mode & convert.MAV_MODE_FLAG_SAFETY_ARMED),
                                       m.custom_mode, m.system_status, self._landed_state))

    def _on_extended_sys_state(self, m: Any, t_ns: int) -> None:
        self._landed_state = m.landed_state
        s = self._status
        if s is not None:
            self._set_status(VehicleStatus(t_ns, s.armed, s.custom_mode, s.system_status, m.landed_state))

    def _set_status(self, s: VehicleStatus) -> None:
        self._status = s
        self._emit(s, s.t_rx_ns)
        ws = self._waiters.get("_STATUS")
        if ws:
            for w in list(ws):
                if not w.fut.done() and w.pred(s):
                    w.fut.set_result(s)

    def _on_attitude(self, m: Any, t_ns: int) -> None:
        self._emit(convert.attitude_from_attitude(m), t_ns)

    def _on_attitude_quaternion(self, m: Any, t_ns: int) -> None:
        self._emit(convert.attitude_from_quaternion(m), t_ns)

    def _on_highres_imu(self, m: Any, t_ns: int) -> None:
        self._emit(convert.imu_from_highres(m), t_ns)

    def _on_local_position(self, m: Any, t_ns: int) -> None:
        self._emit(convert.local_position_from(m), t_ns)

    def _on_distance(self, m: Any, t_ns: int) -> None:
        s = convert.distance_from(m)
        if s is not None:
            self._emit(s, t_ns)

    def _on_statustext(self, m: Any, t_ns: int) -> None:
        text = param_id_str(m.text)
        self.statustexts.append((t_ns, m.severity, text))
        log.log(_STATUSTEXT_LEVELS.get(m.severity, logging.INFO), "autopilot: %s", text)


def _msg_name(msg_id: int) -> str:
    cls = M.mavlink_map.get(msg_id)
    return cls.msgname if cls is not None else str(msg_id)
