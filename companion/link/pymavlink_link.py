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
from dataclasses import dataclass
from types import ModuleType
from typing import Any, Callable, Mapping

from pymavlink.dialects.v20 import common as mavlink

from companion.clock import Clock
from companion.errors import CommandRejected, LinkError, LinkTimeout
from companion.link import convert
from companion.link.link_core import (DEFAULT_STREAM_RATES, MAV_RESULT_ACCEPTED, command_name,
                                      result_name)
from companion.link.pymavlink_params import PymavlinkParams
from companion.link.transport import Transport, UdpTransport, make_transport
from companion.types import RateThrustSetpoint
from mavcommon.codec import MavlinkCodec, param_id_str
from mavcommon.px4 import ATTITUDE_IGNORE

__all__ = ["DEFAULT_STREAM_RATES", "LinkCounters", "PymavlinkLink", "command_name", "result_name"]

log = logging.getLogger(__name__)

M = mavlink
MAV_TYPE_ONBOARD_CONTROLLER = 18
MAV_AUTOPILOT_INVALID = 8
MAV_STATE_ACTIVE = 4
MAV_RESULT_IN_PROGRESS = 5
ARM_FORCE_MAGIC = 21196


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


class PymavlinkLink(PymavlinkParams):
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
        MAVLink 2 signing (:mod:`mavcommon.signing`): sign every frame we send; with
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

    _log = log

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
        super().__init__(clock, stream_rates, heartbeat_timeout_s)
        self.heartbeat_period_s = heartbeat_period_s
        self.autopilot_compid = autopilot_compid
        self.in_progress_timeout_s = in_progress_timeout_s
        self.counters = LinkCounters()
        self.lock_peer = bool(lock_peer)
        self._lock_pending = False       # udpin + signing: waiting for the first validly signed datagram
        self._lock_seen = False          # this datagram held a validly signed frame of another component
        self.autopilot_type: int | None = None
        self.vehicle_type: int | None = None
        self._cmd_locks: dict[int, asyncio.Lock] = {}
        self._param_locks: dict[str, asyncio.Lock] = {}
        self._tasks: set[asyncio.Task] = set()
        self._discovered: asyncio.Future[None] | None = None
        self._handlers: dict[str, Callable[[Any, int], None]] = {
            "HEARTBEAT": self._on_heartbeat, **self._telemetry_handlers, "STATUSTEXT": self._on_statustext}

    # ------------------------------------------------------------------ lifecycle
    async def _open(self, timeout_s: float) -> None:
        """Open the transport, start our heartbeat, wait for the autopilot's HEARTBEAT
        (``timeout_s`` on the injected clock)."""
        self._discovered = asyncio.get_running_loop().create_future()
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

    async def _shutdown(self, err: LinkError) -> None:
        """Cancel our tasks, fail pending waits with ``err``, close the transport."""
        tasks = list(self._tasks)
        for t in tasks:
            t.cancel()
        if tasks:
            await asyncio.gather(*tasks, return_exceptions=True)
        self._tasks.clear()
        self._fail_waiters(err)
        if self._discovered is not None and not self._discovered.done():
            self._discovered.set_exception(err)
            self._discovered.exception()
        self.transport.set_receiver(None)
        await self.transport.close()

    def enable_signing(self, signing: Any) -> None:
        """Switch MAVLink 2 signing on (a :class:`~mavcommon.signing.SigningState`) before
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

    # ------------------------------------------------------------------ state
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
        r, p, y, th = self._check_setpoint(sp)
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
            self._notify_out("SET_ATTITUDE_TARGET",
                             self._setpoint_fields(t_ms, [1.0, 0.0, 0.0, 0.0], r, p, y, th), frame)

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

    async def set_message_interval(self, msg_id: int, rate_hz: float) -> None:
        """SET_MESSAGE_INTERVAL (511): p1 = msg id, p2 = 1e6 / rate_hz us; rate_hz <= 0 disables (-1)."""
        interval_us = 1e6 / rate_hz if rate_hz > 0 else -1.0
        await self.command_long(M.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, interval_us)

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
            self._notify("in", name, m.to_dict(), bytes(m.get_msgbuf()), t_ns)
        handler = self._handlers.get(name)
        if handler is not None and (name == "HEARTBEAT" or
                                    (src_sys == self.target_system and src_comp == self.target_component)):
            handler(m, t_ns)
        self._resolve_waiters(name, m)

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
        self._status_from_heartbeat(m, t_ns)

    def _on_statustext(self, m: Any, t_ns: int) -> None:
        self._statustext(t_ns, m.severity, param_id_str(m.text))

