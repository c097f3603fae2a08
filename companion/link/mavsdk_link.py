"""AutopilotLink over MAVSDK 4 (the native ctypes binding, ``mavsdk`` >= 4).

Design
------
* The **sync** plugin classes (``mavsdk.plugins.offboard.Offboard``, ``...action.Action``,
  ``...telemetry.Telemetry``, ``...param.Param``, ``...mavlink_direct.MavlinkDirect``, all public)
  are used instead of the ``XxxAsync`` wrappers. Every MAVSDK call that has a ``*_async(callback)``
  form is bridged to an asyncio future with ``loop.call_soon_threadsafe`` (no executor thread is
  parked for the 2 s a command may take, so pending commands cannot starve setpoints, see
  notes/mavsdk4.md gotcha 1). Only the Param calls, which have no callback form, and
  ``add_any_connection`` run in the default executor, which ``start()`` enlarges to 32 threads.
* :meth:`send_rates` calls ``Offboard.set_attitude_rate`` synchronously: it only queues the
  message in MAVSDK (about 2-4 us), it does not block. MAVSDK then re-sends the latest setpoint
  at 20 Hz on its own until ``offboard.stop()`` or :meth:`close`. MAVSDK stamps
  ``time_boot_ms`` itself and sends ``q = [0, 0, 0, 0]``; ``t_boot_ms`` is ignored here.
* Telemetry (``telemetry="direct"``, default): every received message comes through one
  ``MavlinkDirect.subscribe_message("")`` subscription as JSON and is converted by the same
  handlers as the pymavlink backend (:mod:`companion.link.link_core`: exact ``time_boot_ms``,
  HIGHRES_IMU, DISTANCE_SENSOR orientation, HEARTBEAT custom_mode). ``telemetry="plugins"`` uses
  the Telemetry plugin's streams instead (:mod:`companion.link.mavsdk_plugins`).
* Results: MAVSDK folds TEMPORARILY_REJECTED and DENIED into COMMAND_DENIED; the real
  MAV_RESULT is taken from the COMMAND_ACK seen by MavlinkDirect (it is delivered before the
  plugin callback, on the same MAVSDK thread) so :class:`CommandRejected` carries it.
* Timeouts are MAVSDK's own (wall clock, 2 s for commands); an outer wait on the injected clock
  of ``timeout_s * (retries + 1)`` guards against a callback that never comes. This backend runs
  in real time only (no lockstep).
* Serial: MAVSDK 4.1 opens the tty non-blocking with ``VMIN = 0, VTIME = 0``; a Linux tty then
  answers ``read()`` with 0 bytes (not EAGAIN) when nothing is there (termios(3), "polling
  read"), so MAVSDK's receive thread never waits on its epoll and spins: measured one whole core
  (43 % user + 55 % sys, 356 messages/s at 460800 baud; 4 % over UDP). :func:`fix_serial_polling`
  sets ``VMIN = 1`` on the device after MAVSDK opened it (termios settings belong to the tty, not
  to the fd): reads without data then give EAGAIN, MAVSDK waits, 4 % of a core.
* Message listeners get ``("in", name, fields, b"", t_ns)`` for every received message, and
  ``("out", ...)`` for the setpoints and commands this class asks MAVSDK to send (MAVSDK's own
  traffic, e.g. its 20 Hz setpoint repeats, is not visible).
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import json
import logging
import math
import threading
import weakref
from collections import deque
from types import SimpleNamespace
from typing import Any, Callable, Mapping

from companion.clock import Clock
from companion.errors import CommandRejected, LinkError, LinkTimeout
from companion.link import convert
from companion.link.link_core import MAV_RESULT_ACCEPTED, command_name, result_name
from companion.link.mavsdk_params import MavsdkParams
from companion.link.mavsdk_plugins import FLIGHT_MODE_TO_PX4, PluginTelemetry
from companion.link.transport import parse_url
from companion.types import RateThrustSetpoint
from mavcommon.px4 import PX4_AUTO_LAND, PX4_AUTO_LOITER, PX4_AUTO_TAKEOFF, PX4_MAIN_AUTO, PX4_MAIN_OFFBOARD

__all__ = ["FLIGHT_MODE_TO_PX4", "INBOX_MAX", "MavsdkLink", "fix_serial_polling"]

log = logging.getLogger(__name__)

MAV_RESULT_TEMPORARILY_REJECTED = 1
MAV_RESULT_DENIED = 2
MAV_RESULT_UNSUPPORTED = 3
MAV_RESULT_FAILED = 4
MAV_CMD_NAV_TAKEOFF = 22
MAV_CMD_NAV_LAND = 21
MAV_CMD_DO_SET_MODE = 176
MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_CMD_SET_MESSAGE_INTERVAL = 511

# msg id -> Telemetry.set_rate_<name>_async
_RATE_SETTERS = {30: "attitude_euler", 31: "attitude_quaternion", 32: "position_velocity_ned",
                 105: "imu", 132: "distance_sensor", 245: "landed_state"}

# messages _handle_direct converts (others are only decoded for message listeners)
_DIRECT_NEEDED = frozenset({"HEARTBEAT", "STATUSTEXT", "ATTITUDE", "ATTITUDE_QUATERNION", "HIGHRES_IMU",
                            "LOCAL_POSITION_NED", "DISTANCE_SENSOR", "EXTENDED_SYS_STATE"})

#: Bound of the MAVSDK-thread -> event-loop hand-over queue (received messages / plugin updates).
#: About 4 s of the default streams (~500 messages/s); when the loop falls that far behind the
#: oldest entries (stale telemetry) are dropped and counted (``stats["inbox_dropped"]``).
#: Setpoints never pass through it (``send_rates`` calls MAVSDK synchronously).
INBOX_MAX = 2048

#: loops whose default executor we already enlarged (once per loop, not once per link)
_EXECUTOR_SET: "weakref.WeakSet[asyncio.AbstractEventLoop]" = weakref.WeakSet()


def _set_if_pending(fut: asyncio.Future, value: Any) -> None:
    if not fut.done():
        fut.set_result(value)


def fix_serial_polling(path: str) -> bool:
    """Make a tty's reads wait for one byte (``VMIN = 1``) if they are set to poll (``VMIN = VTIME
    = 0``, as MAVSDK 4.1 sets them: module docstring). True if it changed the setting.

    Raises
    ------
    LinkError
        ``path`` cannot be opened or is not a terminal.
    """
    import os
    import termios

    try:
        fd = os.open(path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
    except OSError as exc:
        raise LinkError(f"serial {path}: cannot open it to set VMIN: {exc}") from exc
    try:
        attrs = termios.tcgetattr(fd)
        cc = attrs[6]
        # ints in raw mode; one-byte strings while ICANON is set (then MIN/TIME do not apply)
        if not isinstance(cc[termios.VMIN], int) or cc[termios.VMIN] != 0 or cc[termios.VTIME] != 0:
            return False
        cc[termios.VMIN] = 1
        termios.tcsetattr(fd, termios.TCSANOW, attrs)
        return True
    except termios.error as exc:
        raise LinkError(f"serial {path}: not a terminal: {exc}") from exc
    finally:
        os.close(fd)


def _install_mavsdk_log() -> None:
    """Route MAVSDK's own log lines to ``logging`` (module-wide; MAVSDK has one global hook)."""
    from mavsdk import LogLevel, log_subscribe

    levels = {LogLevel.DEBUG: logging.DEBUG, LogLevel.INFO: logging.INFO,
              LogLevel.WARN: logging.WARNING, LogLevel.ERROR: logging.ERROR}
    mlog = logging.getLogger("mavsdk")

    def cb(level: Any, msg: str, file: str | None, line: int) -> bool:
        mlog.log(levels.get(level, logging.INFO), "%s", msg)
        return True

    log_subscribe(cb)


class MavsdkLink(MavsdkParams):
    """PX4 companion link on MAVSDK 4.

    Parameters
    ----------
    url : str
        MAVSDK connection URL (``udpin://0.0.0.0:14540``, ``serial:///dev/ttyAMA0:921600``, ...).
    sysid, compid : int
        Our identity, set on a COMPANION_COMPUTER configuration (MAVLink type 18 heartbeats).
    clock : Clock, optional
        Receive stamps and the outer guard timeouts (default MonotonicClock).
    stream_rates : mapping msg_id -> Hz, optional
        Requested by ``start()``; None = ``DEFAULT_STREAM_RATES``, ``{}`` = none.
    telemetry : "direct" or "plugins"
        Where samples come from (module docstring).
    component_type : mavsdk ComponentType, optional
        Default COMPANION_COMPUTER; GROUND_STATION also works (then sysid/compid are still applied).
    executor_workers : int or None
        ``start()`` installs ``ThreadPoolExecutor(executor_workers)`` as the loop's default
        executor (None: leave the loop's executor alone).
    inbox_max : int
        Bound of the queue from MAVSDK's threads to the event loop (:data:`INBOX_MAX`); when
        full the oldest entry is dropped and counted in ``stats["inbox_dropped"]``.
    heartbeat_timeout_s : float
        ``connected`` turns False this long after the last autopilot HEARTBEAT.
    """

    _log = log

    def __init__(self, url: str, sysid: int = 1, compid: int = 191, *, clock: Clock | None = None,
                 stream_rates: Mapping[int, float] | None = None, telemetry: str = "direct",
                 component_type: Any = None, executor_workers: int | None = 32,
                 route_mavsdk_log: bool = True, inbox_max: int = INBOX_MAX,
                 heartbeat_timeout_s: float = 3.0) -> None:
        ep = parse_url(url)
        if int(inbox_max) < 1:
            raise ValueError(f"inbox_max must be >= 1, got {inbox_max}")
        if ep.scheme == "memory":
            raise LinkError("the MAVSDK backend needs a udp/tcp/serial URL, not memory:// "
                            "(use the pymavlink backend for lockstep)")
        if telemetry not in ("direct", "plugins"):
            raise ValueError(f"telemetry must be 'direct' or 'plugins', got {telemetry!r}")
        super().__init__(clock, stream_rates, heartbeat_timeout_s)
        self.url = url
        self.sysid, self.compid = sysid, compid
        self.telemetry = telemetry
        self.component_type = component_type
        self.executor_workers = executor_workers
        self.route_mavsdk_log = route_mavsdk_log
        self.counters: dict[str, int] = {"rx_frames": 0, "tx_frames": 0, "setpoints_sent": 0,
                                         "commands_sent": 0, "command_timeouts": 0,
                                         "command_rejections": 0, "listener_errors": 0,
                                         "bad_frames": 0}
        self._rx_skipped = 0                  # written by the MAVSDK thread only
        self._pending: set[asyncio.Future] = set()
        self._acks: dict[int, tuple[int, int]] = {}       # command -> (MAV_RESULT, seq), MAVSDK thread
        self._ack_seq = 0
        self._inbox_max = int(inbox_max)
        self._inbox: deque[tuple[Any, ...]] = deque()
        self._inbox_dropped = 0               # written under _inbox_lock (MAVSDK threads)
        self._inbox_lock = threading.Lock()
        self._drain_scheduled = False
        self._loop: asyncio.AbstractEventLoop | None = None
        self._sdk: Any = None
        self._system: Any = None
        self._offboard: Any = None
        self._action: Any = None
        self._param: Any = None
        self._tel: Any = None
        self._direct: Any = None
        self._AttitudeRate: Any = None
        self._setpoint_set = False
        self._plugins: PluginTelemetry | None = None

    # ------------------------------------------------------------------ lifecycle
    async def _open(self, timeout_s: float) -> None:
        """Create MAVSDK, add the connection, wait for the first autopilot (MAVSDK discovery needs
        its HEARTBEAT), subscribe. LinkError if MAVSDK refuses the URL or the connection."""
        from mavsdk import ComponentType, Configuration, Mavsdk
        from mavsdk.plugins.action import Action
        from mavsdk.plugins.mavlink_direct import MavlinkDirect
        from mavsdk.plugins.offboard import AttitudeRate, Offboard
        from mavsdk.plugins.param import Param
        from mavsdk.plugins.telemetry import Telemetry

        self._loop = loop = asyncio.get_running_loop()
        if self.executor_workers and loop not in _EXECUTOR_SET:
            loop.set_default_executor(concurrent.futures.ThreadPoolExecutor(
                self.executor_workers, thread_name_prefix="mavsdk-call"))
            _EXECUTOR_SET.add(loop)
        if self.route_mavsdk_log:
            _install_mavsdk_log()
        ctype = self.component_type if self.component_type is not None else ComponentType.COMPANION_COMPUTER
        cfg = Configuration.create_with_component_type(ctype)
        cfg.system_id = self.sysid
        cfg.component_id = self.compid
        self._sdk = Mavsdk(cfg)
        try:
            await loop.run_in_executor(None, self._sdk.add_any_connection_with_handle, self.url)
        except ConnectionError as exc:
            raise LinkError(f"{self.url}: MAVSDK cannot open the connection: {exc}") from exc
        ep = parse_url(self.url)
        if ep.scheme == "serial" and fix_serial_polling(ep.path):
            log.info("MAVSDK serial %s: VMIN 0 -> 1 (MAVSDK's polling reads would spin a core)", ep.path)
        fut = loop.create_future()
        handle = self._sdk.first_autopilot_async(timeout_s, lambda s: self._threadsafe(fut, s))
        try:
            system = await self._guard(fut, timeout_s + 1.0, "autopilot discovery")
        finally:
            self._sdk.cancel_first_autopilot(handle)
        if system is None:
            raise LinkTimeout(f"no autopilot HEARTBEAT on {self.url} within {timeout_s} s (MAVSDK)")
        self._system = system
        self.target_system, self.target_component = system.get_system_id(), 1
        self._AttitudeRate = AttitudeRate
        self._direct = MavlinkDirect(system)
        self._direct.subscribe_message("", self._on_direct_message)   # MAVSDK thread
        self._tel = Telemetry(system)
        self._action = Action(system)     # note: asks for EXTENDED_SYS_STATE at 1 Hz
        self._offboard = Offboard(system)
        self._param = Param(system)
        if self.telemetry == "plugins":
            self._plugins = PluginTelemetry(self._emit, self._set_status)
            self._plugins.subscribe(self._tel, self._post, self.clock.now_ns)
        log.info("MAVSDK: autopilot %d found on %s", self.target_system, self.url)

    async def _shutdown(self, err: LinkError) -> None:
        """Fail pending calls and waits with ``err``, destroy MAVSDK (stops its setpoint repeats;
        PX4's offboard-loss failsafe then applies)."""
        for fut in list(self._pending):
            if not fut.done():
                fut.set_exception(err)
        self._fail_waiters(err)
        sdk, self._sdk = self._sdk, None
        if sdk is not None:
            loop = asyncio.get_running_loop()
            await loop.run_in_executor(None, sdk.destroy)
        self._offboard = self._action = self._param = self._tel = self._direct = self._system = None

    # ------------------------------------------------------------------ thread bridging
    def _threadsafe(self, fut: asyncio.Future, value: Any) -> None:
        """Called on a MAVSDK thread: resolve ``fut`` on the loop."""
        loop = self._loop
        if loop is None:
            return
        try:
            loop.call_soon_threadsafe(_set_if_pending, fut, value)
        except RuntimeError:   # loop closed during shutdown
            pass

    def _post(self, item: tuple[Any, ...]) -> None:
        """Called on a MAVSDK thread: queue ``item`` for :meth:`_drain` on the loop (one wake-up per batch)."""
        with self._inbox_lock:
            inbox = self._inbox
            if len(inbox) >= self._inbox_max:   # the loop is behind: shed the oldest telemetry
                inbox.popleft()
                self._inbox_dropped += 1
                if self._inbox_dropped == 1 or self._inbox_dropped % 10_000 == 0:
                    log.warning("MAVSDK inbox full (%d): the event loop is behind, dropping the oldest "
                                "telemetry (%d dropped so far)", self._inbox_max, self._inbox_dropped)
            inbox.append(item)
            if self._drain_scheduled:
                return
            self._drain_scheduled = True
        loop = self._loop
        if loop is None:
            return
        try:
            loop.call_soon_threadsafe(self._drain)
        except RuntimeError:
            pass

    def _drain(self) -> None:
        with self._inbox_lock:
            items = list(self._inbox)
            self._inbox.clear()
            self._drain_scheduled = False
        if self._closed:
            return
        for item in items:
            try:
                item[0](*item[1:])
            except Exception:
                self.counters["listener_errors"] += 1
                log.exception("MAVSDK telemetry handler raised")

    async def _guard(self, fut: asyncio.Future, timeout_s: float, what: str) -> Any:
        """Await a bridged future, failing with LinkTimeout after ``timeout_s`` on the injected clock."""
        self._pending.add(fut)
        try:
            if not await self._wait(fut, self._deadline(timeout_s)):
                raise LinkTimeout(f"{what}: MAVSDK gave no answer within {timeout_s} s")
            return fut.result()
        finally:
            self._pending.discard(fut)

    # ------------------------------------------------------------------ state
    def _count_listener_error(self) -> None:
        self.counters["listener_errors"] += 1

    @property
    def stats(self) -> dict[str, int]:
        out = dict(self.counters)
        out["rx_frames"] += self._rx_skipped
        out["inbox_dropped"] = self._inbox_dropped
        out["inbox_depth"] = len(self._inbox)
        return out

    # ------------------------------------------------------------------ receiving: direct
    def _on_direct_message(self, m: Any, _ud: Any) -> None:
        """MAVSDK thread: every received message as JSON."""
        t_ns = self.clock.now_ns()
        name = m.message_name
        if name == "COMMAND_ACK" and m.system_id == self.target_system:
            try:
                f = json.loads(m.fields_json)
                self._ack_seq += 1
                self._acks[int(f["command"])] = (int(f["result"]), self._ack_seq)
            except (ValueError, KeyError):
                pass
        if not self._msg_listeners and name not in _DIRECT_NEEDED:
            self._rx_skipped += 1                # nobody wants it: skip the JSON decode and the hop
            return
        self._post((self._handle_direct, name, m.system_id, m.component_id, m.fields_json, t_ns))

    def _handle_direct(self, name: str, src_sys: int, src_comp: int, fields_json: str, t_ns: int) -> None:
        self.counters["rx_frames"] += 1
        try:
            fields = json.loads(fields_json)
        except ValueError:
            self.counters["bad_frames"] += 1
            return
        fields.pop("message_id", None)
        fields.pop("message_name", None)
        if self._msg_listeners:
            self._notify("in", name, {"mavpackettype": name, **fields}, b"", t_ns)
        if src_sys != self.target_system or src_comp != self.target_component:
            return
        try:
            m = SimpleNamespace(**fields)
            if name == "HEARTBEAT":
                self.last_heartbeat_ns = t_ns
                if self.telemetry == "direct":
                    self._status_from_heartbeat(m, t_ns)
            elif name == "STATUSTEXT":
                self._statustext(t_ns, m.severity, str(m.text).rstrip("\x00"))
            elif self.telemetry == "direct":
                handler = self._telemetry_handlers.get(name)
                if handler is not None:
                    handler(m, t_ns)
        except AttributeError as exc:
            self.counters["bad_frames"] += 1
            log.debug("MAVSDK JSON for %s lacks a field: %s", name, exc)

    # ------------------------------------------------------------------ sending
    def send_rates(self, sp: RateThrustSetpoint, t_boot_ms: int) -> None:
        """Queue the setpoint in MAVSDK's Offboard plugin (sync, ~2-4 us, never blocks).

        rad/s are converted to the deg/s MAVSDK takes; MAVSDK converts back and sends
        SET_ATTITUDE_TARGET type_mask 128. ``t_boot_ms`` is not used (MAVSDK stamps its own).

        Raises
        ------
        ValueError
            Non-finite rate or thrust (nothing is sent).
        LinkError
            Not started, closed, or MAVSDK refused the setpoint.
        """
        r, p, y, th = self._check_setpoint(sp)
        off = self._offboard
        if off is None:
            raise LinkError("send_rates() before start() or after close()")
        try:
            off.set_attitude_rate(self._AttitudeRate(math.degrees(r), math.degrees(p), math.degrees(y), th))
        except Exception as exc:  # OffboardError
            raise LinkError(f"MAVSDK refused the setpoint: {exc}") from exc
        self._setpoint_set = True
        self.counters["setpoints_sent"] += 1
        self.counters["tx_frames"] += 1
        if self._msg_listeners:
            self._notify_out("SET_ATTITUDE_TARGET", self._setpoint_fields(
                int(t_boot_ms) & 0xFFFFFFFF, [0.0, 0.0, 0.0, 0.0], r, p, y, th))

    def _result_of(self, command: int, since_seq: int, default: int) -> int:
        res = self._acks.get(command)
        return res[0] if res is not None and res[1] > since_seq else default

    async def _plugin_call(self, start: Callable[[Callable], None], command: int, what: str,
                           timeout_s: float) -> None:
        """Run a ``*_async(callback)`` plugin call; map Action/Offboard results to our errors."""
        self._require_target()
        assert self._loop is not None
        fut = self._loop.create_future()
        seq0 = self._ack_seq
        self.counters["commands_sent"] += 1
        self._notify_out("COMMAND_LONG", {"mavpackettype": "COMMAND_LONG", "command": command,
                                          "target_system": self.target_system,
                                          "target_component": self.target_component, "via": what})
        start(lambda result, ud: self._threadsafe(fut, result))
        result = await self._guard(fut, timeout_s, what)
        name = result.name
        if name == "SUCCESS":
            return
        if name == "TIMEOUT":
            self.counters["command_timeouts"] += 1
            raise LinkTimeout(f"{what}: {command_name(command)} timed out (MAVSDK)")
        if name in ("NO_SYSTEM", "CONNECTION_ERROR"):
            raise LinkError(f"{what}: {name} (MAVSDK)")
        default = {"COMMAND_DENIED": MAV_RESULT_DENIED, "COMMAND_DENIED_NOT_LANDED": MAV_RESULT_DENIED,
                   "COMMAND_DENIED_LANDED_STATE_UNKNOWN": MAV_RESULT_DENIED, "UNSUPPORTED": MAV_RESULT_UNSUPPORTED,
                   "FAILED": MAV_RESULT_FAILED, "BUSY": MAV_RESULT_TEMPORARILY_REJECTED,
                   "NO_SETPOINT_SET": MAV_RESULT_TEMPORARILY_REJECTED}.get(name, MAV_RESULT_FAILED)
        mav_result = self._result_of(command, seq0, default)
        self.counters["command_rejections"] += 1
        texts = [s for (_, _, s) in list(self.statustexts)[-3:]]
        raise CommandRejected(command, mav_result,
                              f"{what}: {command_name(command)} rejected: {result_name(mav_result)} "
                              f"(MAVSDK {name})" + (f"; autopilot said: {' | '.join(texts)}" if texts else ""))

    async def arm(self, force: bool = False) -> None:
        a = self._action
        await self._plugin_call(lambda cb: (a.arm_force_async if force else a.arm_async)(cb),
                                MAV_CMD_COMPONENT_ARM_DISARM, "action.arm_force()" if force else "action.arm()", 5.0)

    async def disarm(self, force: bool = False) -> None:
        """``force`` uses ``action.kill()`` (COMPONENT_ARM_DISARM p1 = 0, p2 = 21196)."""
        a = self._action
        await self._plugin_call(lambda cb: (a.kill_async if force else a.disarm_async)(cb),
                                MAV_CMD_COMPONENT_ARM_DISARM, "action.kill()" if force else "action.disarm()", 5.0)

    async def set_px4_mode(self, main_mode: int, sub_mode: int = 0) -> None:
        """OFFBOARD -> ``offboard.start()`` (needs a prior :meth:`send_rates`); AUTO.LOITER ->
        ``offboard.stop()`` if MAVSDK is streaming setpoints, else ``action.hold()``; AUTO.LAND ->
        ``action.land()`` (NAV_LAND); AUTO.TAKEOFF -> ``action.takeoff()``; anything else ->
        DO_SET_MODE through MavlinkDirect."""
        self._require_target()
        off, a = self._offboard, self._action
        if main_mode == PX4_MAIN_OFFBOARD:
            await self._plugin_call(off.start_async, MAV_CMD_DO_SET_MODE, "offboard.start()", 5.0)
        elif (main_mode, sub_mode) == (PX4_MAIN_AUTO, PX4_AUTO_LOITER):
            if off.is_active():
                await self._plugin_call(off.stop_async, MAV_CMD_DO_SET_MODE, "offboard.stop()", 5.0)
                self._setpoint_set = False
            else:
                await self._plugin_call(a.hold_async, MAV_CMD_DO_SET_MODE, "action.hold()", 5.0)
        elif (main_mode, sub_mode) == (PX4_MAIN_AUTO, PX4_AUTO_LAND):
            await self._plugin_call(a.land_async, MAV_CMD_NAV_LAND, "action.land()", 5.0)
        elif (main_mode, sub_mode) == (PX4_MAIN_AUTO, PX4_AUTO_TAKEOFF):
            await self._plugin_call(a.takeoff_async, MAV_CMD_NAV_TAKEOFF, "action.takeoff()", 5.0)
        else:
            await self.command_long(MAV_CMD_DO_SET_MODE, convert.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                    main_mode, sub_mode)

    async def command_long(self, command: int, *params: float, timeout_s: float = 1.5,
                           retries: int = 3) -> int:
        """COMMAND_LONG through ``MavlinkDirect.send_command_async`` (MAVSDK retransmits and
        handles IN_PROGRESS); returns 0 or raises CommandRejected / LinkTimeout. Unused params = 0.
        ``timeout_s * (retries + 1)`` bounds the whole call on the injected clock."""
        from mavsdk.plugins.mavlink_direct import MavlinkMessage

        self._require_target()
        if len(params) > 7:
            raise ValueError(f"COMMAND_LONG takes at most 7 params, got {len(params)}")
        p = [float(v) for v in params] + [0.0] * (7 - len(params))
        if any(math.isinf(v) for v in p):
            raise ValueError("MavlinkDirect JSON cannot carry inf params")
        # NaN ("not given", e.g. MAV_CMD_NAV_TAKEOFF's position) as JSON null: MAVSDK 4.1 sends a
        # null float field as NaN (measured on the wire); a NaN literal is INVALID_FIELD and the
        # string "nan" becomes 0.0
        fields = {"target_system": self.target_system, "target_component": self.target_component,
                  "command": int(command), "confirmation": 0,
                  **{f"param{i + 1}": (None if math.isnan(v) else v) for i, v in enumerate(p)}}
        msg = MavlinkMessage("COMMAND_LONG", self.sysid, self.compid, self.target_system,
                             self.target_component, json.dumps(fields))
        assert self._loop is not None
        fut = self._loop.create_future()
        self.counters["commands_sent"] += 1
        self._notify_out("COMMAND_LONG", {"mavpackettype": "COMMAND_LONG", **fields})
        self._direct.send_command_async(msg, lambda res, ack, ud: self._threadsafe(fut, (res, ack.fields_json)))
        res, ack_json = await self._guard(fut, timeout_s * (retries + 1), command_name(command))
        if res.name == "TIMEOUT":
            self.counters["command_timeouts"] += 1
            raise LinkTimeout(f"{command_name(command)}: no final COMMAND_ACK (MAVSDK)")
        if res.name != "SUCCESS":
            raise LinkError(f"{command_name(command)}: MavlinkDirect {res.name}")
        result = int(json.loads(ack_json)["result"])
        if result != MAV_RESULT_ACCEPTED:
            self.counters["command_rejections"] += 1
            raise CommandRejected(command, result, f"{command_name(command)} rejected: {result_name(result)}")
        return MAV_RESULT_ACCEPTED

    async def set_message_interval(self, msg_id: int, rate_hz: float) -> None:
        """``Telemetry.set_rate_*`` for the streams it covers (30, 31, 32, 105, 132, 245), else
        SET_MESSAGE_INTERVAL (511) through :meth:`command_long`; rate_hz <= 0 disables."""
        self._require_target()
        setter = _RATE_SETTERS.get(msg_id)
        if setter is None or rate_hz <= 0:
            interval_us = 1e6 / rate_hz if rate_hz > 0 else -1.0
            await self.command_long(MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, interval_us)
            return
        assert self._loop is not None
        fut = self._loop.create_future()
        seq0 = self._ack_seq
        getattr(self._tel, f"set_rate_{setter}_async")(float(rate_hz), lambda r, ud: self._threadsafe(fut, r))
        result = await self._guard(fut, 6.0, f"set_rate_{setter}")
        if result.name == "SUCCESS":
            return
        if result.name == "TIMEOUT":
            raise LinkTimeout(f"telemetry.set_rate_{setter}({rate_hz}): timeout (MAVSDK)")
        raise CommandRejected(MAV_CMD_SET_MESSAGE_INTERVAL,
                              self._result_of(MAV_CMD_SET_MESSAGE_INTERVAL, seq0, MAV_RESULT_DENIED),
                              f"telemetry.set_rate_{setter}({rate_hz}): {result.name}")
