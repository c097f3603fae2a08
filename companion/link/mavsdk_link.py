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
  functions as the pymavlink backend (exact ``time_boot_ms``, HIGHRES_IMU, DISTANCE_SENSOR
  orientation, HEARTBEAT custom_mode). ``telemetry="plugins"`` uses the Telemetry plugin's streams
  instead (attitude_euler + attitude_angular_velocity_body, position_velocity_ned, imu,
  distance_sensor, armed/flight_mode/landed_state); those carry no autopilot timestamp for
  position and distance, so their ``t_boot_s`` is the newest attitude/imu timestamp seen, and
  ``VehicleStatus.custom_mode`` is rebuilt from FlightMode (``system_status`` is then 0).
* Results: MAVSDK folds TEMPORARILY_REJECTED and DENIED into COMMAND_DENIED; the real
  MAV_RESULT is taken from the COMMAND_ACK seen by MavlinkDirect (it is delivered before the
  plugin callback, on the same MAVSDK thread) so :class:`CommandRejected` carries it.
* Timeouts are MAVSDK's own (wall clock, 2 s for commands); an outer wait on the injected clock
  of ``timeout_s * (retries + 1)`` guards against a callback that never comes. This backend runs
  in real time only (no lockstep).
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

from companion.clock import Clock, MonotonicClock
from companion.errors import CommandRejected, LinkError, LinkTimeout
from companion.link import convert
from companion.link.base import MessageListener, Sample, SampleListener
from companion.link.pymavlink_link import DEFAULT_STREAM_RATES, command_name, result_name
from companion.link.transport import parse_url
from companion.types import (AttitudeSample, DistanceSample, ImuSample, LocalPositionSample,
                             RateThrustSetpoint, VehicleStatus)
from mavcommon.px4 import PX4_AUTO_LAND, PX4_AUTO_LOITER, PX4_AUTO_TAKEOFF, PX4_MAIN_AUTO, PX4_MAIN_OFFBOARD

log = logging.getLogger(__name__)

MAV_RESULT_ACCEPTED = 0
MAV_RESULT_TEMPORARILY_REJECTED = 1
MAV_RESULT_DENIED = 2
MAV_RESULT_UNSUPPORTED = 3
MAV_RESULT_FAILED = 4
MAV_CMD_NAV_TAKEOFF = 22
MAV_CMD_NAV_LAND = 21
MAV_CMD_DO_SET_MODE = 176
MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_CMD_SET_MESSAGE_INTERVAL = 511

# FlightMode (mavsdk.plugins.telemetry) name -> PX4 (main, sub)
FLIGHT_MODE_TO_PX4: dict[str, tuple[int, int]] = {
    "UNKNOWN": (0, 0), "MANUAL": (1, 0), "ALTCTL": (2, 0), "POSCTL": (3, 0), "READY": (4, 1),
    "TAKEOFF": (4, 2), "HOLD": (4, 3), "MISSION": (4, 4), "RETURN_TO_LAUNCH": (4, 5), "LAND": (4, 6),
    "FOLLOW_ME": (4, 8), "ACRO": (5, 0), "OFFBOARD": (6, 0), "STABILIZED": (7, 0), "RATTITUDE": (8, 0),
}

# msg id -> Telemetry.set_rate_<name>_async
_RATE_SETTERS = {30: "attitude_euler", 31: "attitude_quaternion", 32: "position_velocity_ned",
                 105: "imu", 132: "distance_sensor", 245: "landed_state"}

# messages _handle_direct converts (others are only decoded for message listeners)
_DIRECT_NEEDED = frozenset({"HEARTBEAT", "STATUSTEXT", "ATTITUDE", "ATTITUDE_QUATERNION", "HIGHRES_IMU",
                            "LOCAL_POSITION_NED", "DISTANCE_SENSOR", "EXTENDED_SYS_STATE"})

_STATUSTEXT_LEVELS = {0: logging.CRITICAL, 1: logging.CRITICAL, 2: logging.CRITICAL, 3: logging.ERROR,
                      4: logging.WARNING, 5: logging.INFO, 6: logging.INFO, 7: logging.DEBUG}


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


class MavsdkLink:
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
    """

    def __init__(self, url: str, sysid: int = 1, compid: int = 191, *, clock: Clock | None = None,
                 stream_rates: Mapping[int, float] | None = None, telemetry: str = "direct",
                 component_type: Any = None, executor_workers: int | None = 32,
                 route_mavsdk_log: bool = True, inbox_max: int = INBOX_MAX) -> None:
        ep = parse_url(url)
        if int(inbox_max) < 1:
            raise ValueError(f"inbox_max must be >= 1, got {inbox_max}")
        if ep.scheme == "memory":
            raise LinkError("the MAVSDK backend needs a udp/tcp/serial URL, not memory:// "
                            "(use the pymavlink backend for lockstep)")
        if telemetry not in ("direct", "plugins"):
            raise ValueError(f"telemetry must be 'direct' or 'plugins', got {telemetry!r}")
        self.url = url
        self.sysid, self.compid = sysid, compid
        self.clock: Clock = clock if clock is not None else MonotonicClock()
        self.stream_rates = dict(DEFAULT_STREAM_RATES if stream_rates is None else stream_rates)
        self.telemetry = telemetry
        self.component_type = component_type
        self.executor_workers = executor_workers
        self.route_mavsdk_log = route_mavsdk_log
        self.target_system: int | None = None
        self.target_component: int | None = None
        self.stream_results: dict[int, int | None] = {}
        self.statustexts: deque[tuple[int, int, str]] = deque(maxlen=64)
        self.counters: dict[str, int] = {"rx_frames": 0, "tx_frames": 0, "setpoints_sent": 0,
                                         "commands_sent": 0, "command_timeouts": 0,
                                         "command_rejections": 0, "listener_errors": 0,
                                         "bad_frames": 0}
        self.last_heartbeat_ns: int | None = None
        self._rx_skipped = 0                  # written by the MAVSDK thread only
        self._sample_listeners: list[SampleListener] = []
        self._msg_listeners: list[MessageListener] = []
        self._status: VehicleStatus | None = None
        self._landed_state = 0
        self._status_waiters: list[tuple[Callable[[VehicleStatus], bool], asyncio.Future]] = []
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
        self._started = False
        self._closed = False
        # plugins-mode state
        self._last_euler: Any = None
        self._last_t_boot_s = math.nan
        self._armed: bool | None = None
        self._flight_mode: str | None = None

    # ------------------------------------------------------------------ lifecycle
    async def __aenter__(self) -> "MavsdkLink":
        await self.start()
        return self

    async def __aexit__(self, *exc: Any) -> None:
        await self.close()

    async def start(self, timeout_s: float = 10.0) -> None:
        """Create MAVSDK, add the connection, wait for the first autopilot, subscribe, request streams.

        Raises
        ------
        LinkError
            MAVSDK refused the URL or the connection.
        LinkTimeout
            No autopilot within ``timeout_s`` (MAVSDK discovery needs its HEARTBEAT).
        """
        if self._closed:
            raise LinkError("link is closed; create a new one")
        if self._started:
            return
        self._started = True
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
        try:
            ctype = self.component_type if self.component_type is not None else ComponentType.COMPANION_COMPUTER
            cfg = Configuration.create_with_component_type(ctype)
            cfg.system_id = self.sysid
            cfg.component_id = self.compid
            self._sdk = Mavsdk(cfg)
            try:
                await loop.run_in_executor(None, self._sdk.add_any_connection_with_handle, self.url)
            except ConnectionError as exc:
                raise LinkError(f"{self.url}: MAVSDK cannot open the connection: {exc}") from exc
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
                self._subscribe_plugins()
            log.info("MAVSDK: autopilot %d found on %s", self.target_system, self.url)
            if self.stream_rates:
                await self.request_streams(self.stream_rates)
        except BaseException:
            await self.close()
            raise

    async def close(self) -> None:
        """Destroy MAVSDK (stops its setpoint repeats; PX4's offboard-loss failsafe then applies). Idempotent."""
        if self._closed:
            return
        self._closed = True
        err = LinkError("link closed")
        for fut in list(self._pending):
            if not fut.done():
                fut.set_exception(err)
        for _, fut in self._status_waiters:
            if not fut.done():
                fut.set_exception(err)
        self._status_waiters.clear()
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
            if not fut.done():
                sleeper = asyncio.ensure_future(self.clock.sleep_until(
                    self.clock.now_ns() + int(timeout_s * 1e9)))
                try:
                    await asyncio.wait((fut, sleeper), return_when=asyncio.FIRST_COMPLETED)
                finally:
                    sleeper.cancel()
            if not fut.done():
                raise LinkTimeout(f"{what}: MAVSDK gave no answer within {timeout_s} s")
            return fut.result()
        finally:
            self._pending.discard(fut)

    def _require(self) -> None:
        if self._closed:
            raise LinkError("link closed")
        if self._system is None:
            raise LinkError("autopilot not discovered yet (await start() first)")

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
        return (self.last_heartbeat_ns is not None and
                self.clock.now_ns() - self.last_heartbeat_ns < 3e9)

    @property
    def stats(self) -> dict[str, int]:
        out = dict(self.counters)
        out["rx_frames"] += self._rx_skipped
        out["inbox_dropped"] = self._inbox_dropped
        out["inbox_depth"] = len(self._inbox)
        return out

    def _emit(self, sample: Sample, t_ns: int) -> None:
        for fn in self._sample_listeners:
            try:
                fn(sample, t_ns)
            except Exception:
                self.counters["listener_errors"] += 1
                log.exception("sample listener raised")

    def _notify_out(self, name: str, fields: dict[str, Any]) -> None:
        if not self._msg_listeners:
            return
        t_ns = self.clock.now_ns()
        for fn in self._msg_listeners:
            try:
                fn("out", name, fields, b"", t_ns)
            except Exception:
                self.counters["listener_errors"] += 1
                log.exception("message listener raised")

    def _set_status(self, s: VehicleStatus) -> None:
        self._status = s
        self._emit(s, s.t_rx_ns)
        for pred, fut in list(self._status_waiters):
            if not fut.done() and pred(s):
                fut.set_result(s)

    async def wait_for_status(self, pred: Callable[[VehicleStatus], bool], timeout_s: float = 5.0) -> VehicleStatus:
        """First status (current one included) satisfying ``pred``; LinkTimeout otherwise."""
        if self._status is not None and pred(self._status):
            return self._status
        assert self._loop is not None
        fut = self._loop.create_future()
        entry = (pred, fut)
        self._status_waiters.append(entry)
        try:
            return await self._guard(fut, timeout_s, "vehicle status condition")
        finally:
            self._status_waiters.remove(entry)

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
            rec = {"mavpackettype": name, **fields}
            for fn in self._msg_listeners:
                try:
                    fn("in", name, rec, b"", t_ns)
                except Exception:
                    self.counters["listener_errors"] += 1
                    log.exception("message listener raised")
        if src_sys != self.target_system or src_comp != self.target_component:
            return
        try:
            m = SimpleNamespace(**fields)
            if name == "HEARTBEAT":
                self.last_heartbeat_ns = t_ns
                if self.telemetry == "direct":
                    self._set_status(VehicleStatus(t_ns, bool(m.base_mode & convert.MAV_MODE_FLAG_SAFETY_ARMED),
                                                   m.custom_mode, m.system_status, self._landed_state))
            elif name == "STATUSTEXT":
                text = str(m.text).rstrip("\x00")
                self.statustexts.append((t_ns, m.severity, text))
                log.log(_STATUSTEXT_LEVELS.get(m.severity, logging.INFO), "autopilot: %s", text)
            elif self.telemetry != "direct":
                return
            elif name == "ATTITUDE":
                self._emit(convert.attitude_from_attitude(m), t_ns)
            elif name == "ATTITUDE_QUATERNION":
                self._emit(convert.attitude_from_quaternion(m), t_ns)
            elif name == "HIGHRES_IMU":
                self._emit(convert.imu_from_highres(m), t_ns)
            elif name == "LOCAL_POSITION_NED":
                self._emit(convert.local_position_from(m), t_ns)
            elif name == "DISTANCE_SENSOR":
                s = convert.distance_from(m)
                if s is not None:
                    self._emit(s, t_ns)
            elif name == "EXTENDED_SYS_STATE":
                self._landed_state = m.landed_state
                s0 = self._status
                if s0 is not None:
                    self._set_status(VehicleStatus(t_ns, s0.armed, s0.custom_mode, s0.system_status,
                                                   m.landed_state))
        except AttributeError as exc:
            self.counters["bad_frames"] += 1
            log.debug("MAVSDK JSON for %s lacks a field: %s", name, exc)

    # ------------------------------------------------------------------ receiving: plugins
    def _subscribe_plugins(self) -> None:
        tel = self._tel
        now = self.clock.now_ns
        tel.subscribe_attitude_euler(lambda e, ud: self._post((self._p_euler, e, now())))
        tel.subscribe_attitude_angular_velocity_body(lambda a, ud: self._post((self._p_rates, a, now())))
        tel.subscribe_position_velocity_ned(lambda p, ud: self._post((self._p_posvel, p, now())))
        tel.subscribe_imu(lambda i, ud: self._post((self._p_imu, i, now())))
        tel.subscribe_distance_sensor(lambda d, ud: self._post((self._p_distance, d, now())))
        tel.subscribe_armed(lambda a, ud: self._post((self._p_armed, a, now())))
        tel.subscribe_flight_mode(lambda f, ud: self._post((self._p_mode, f, now())))
        tel.subscribe_landed_state(lambda s, ud: self._post((self._p_landed, s, now())))

    def _p_euler(self, e: Any, t_ns: int) -> None:
        self._last_euler = e
        if e.timestamp_us:
            self._last_t_boot_s = e.timestamp_us / 1e6

    def _p_rates(self, a: Any, t_ns: int) -> None:
        e = self._last_euler   # MAVSDK delivers euler before the rates of the same ATTITUDE
        if e is None:
            return
        self._emit(AttitudeSample(e.timestamp_us / 1e6, math.radians(e.roll_deg), math.radians(e.pitch_deg),
                                  math.radians(e.yaw_deg), a.roll_rad_s, a.pitch_rad_s, a.yaw_rad_s), t_ns)

    def _p_posvel(self, p: Any, t_ns: int) -> None:
        self._emit(LocalPositionSample(self._last_t_boot_s,
                                       (p.position.north_m, p.position.east_m, p.position.down_m),
                                       (p.velocity.north_m_s, p.velocity.east_m_s, p.velocity.down_m_s)), t_ns)

    def _p_imu(self, i: Any, t_ns: int) -> None:
        if i.timestamp_us:
            self._last_t_boot_s = i.timestamp_us / 1e6
        a, g = i.acceleration_frd, i.angular_velocity_frd
        self._emit(ImuSample(i.timestamp_us / 1e6, (a.forward_m_s2, a.right_m_s2, a.down_m_s2),
                             (g.forward_rad_s, g.right_rad_s, g.down_rad_s)), t_ns)

    def _p_distance(self, d: Any, t_ns: int) -> None:
        pitch = d.orientation.pitch_deg            # MAVSDK reports PITCH_270 as pitch_deg = 270
        if math.isfinite(pitch) and abs((pitch + 180.0) % 360.0 - 180.0 + 90.0) > 1.0:
            return                                 # keep downward-facing sensors only
        lo, hi, cur = d.minimum_distance_m, d.maximum_distance_m, d.current_distance_m
        self._emit(DistanceSample(self._last_t_boot_s, cur if lo <= cur <= hi else math.nan, lo, hi), t_ns)

    def _p_status(self, t_ns: int) -> None:
        if self._armed is None or self._flight_mode is None:
            return                  # both come from HEARTBEAT; wait until MAVSDK reported each once
        main, sub = FLIGHT_MODE_TO_PX4.get(self._flight_mode, (0, 0))
        self._set_status(VehicleStatus(t_ns, self._armed, convert.px4_custom_mode(main, sub), 0,
                                       self._landed_state))

    def _p_armed(self, armed: bool, t_ns: int) -> None:
        self._armed = bool(armed)
        self._p_status(t_ns)

    def _p_mode(self, mode: Any, t_ns: int) -> None:
        self._flight_mode = getattr(mode, "name", str(mode))
        self._p_status(t_ns)

    def _p_landed(self, state: Any, t_ns: int) -> None:
        self._landed_state = int(state)
        self._p_status(t_ns)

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
        r, p, y, th = sp.roll_rate_rad_s, sp.pitch_rate_rad_s, sp.yaw_rate_rad_s, sp.thrust_norm
        if not (math.isfinite(r) and math.isfinite(p) and math.isfinite(y) and math.isfinite(th)):
            raise ValueError(f"refusing to send a non-finite setpoint: {sp}")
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
            self._notify_out("SET_ATTITUDE_TARGET", {
                "mavpackettype": "SET_ATTITUDE_TARGET", "time_boot_ms": int(t_boot_ms) & 0xFFFFFFFF,
                "target_system": self.target_system, "target_component": self.target_component,
                "type_mask": 128, "q": [0.0, 0.0, 0.0, 0.0], "body_roll_rate": r, "body_pitch_rate": p,
                "body_yaw_rate": y, "thrust": th})

    def _result_of(self, command: int, since_seq: int, default: int) -> int:
        res = self._acks.get(command)
        return res[0] if res is not None and res[1] > since_seq else default

    async def _plugin_call(self, start: Callable[[Callable], None], command: int, what: str,
                           timeout_s: float) -> None:
        """Run a ``*_async(callback)`` plugin call; map Action/Offboard results to our errors."""
        self._require()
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
        self._require()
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

    async def hold(self) -> None:
        await self.set_px4_mode(PX4_MAIN_AUTO, PX4_AUTO_LOITER)

    async def land(self) -> None:
        await self.set_px4_mode(PX4_MAIN_AUTO, PX4_AUTO_LAND)

    async def takeoff(self) -> None:
        await self.set_px4_mode(PX4_MAIN_AUTO, PX4_AUTO_TAKEOFF)

    async def start_offboard(self) -> None:
        await self.set_px4_mode(PX4_MAIN_OFFBOARD)

    async def command_long(self, command: int, *params: float, timeout_s: float = 1.5,
                           retries: int = 3) -> int:
        """COMMAND_LONG through ``MavlinkDirect.send_command_async`` (MAVSDK retransmits and
        handles IN_PROGRESS); returns 0 or raises CommandRejected / LinkTimeout. Unused params = 0.
        ``timeout_s * (retries + 1)`` bounds the whole call on the injected clock."""
        from mavsdk.plugins.mavlink_direct import MavlinkMessage

        self._require()
        if len(params) > 7:
            raise ValueError(f"COMMAND_LONG takes at most 7 params, got {len(params)}")
        p = [float(v) for v in params] + [0.0] * (7 - len(params))
        if not all(math.isfinite(v) for v in p):
            raise ValueError("MavlinkDirect JSON cannot carry NaN/inf params")
        fields = {"target_system": self.target_system, "target_component": self.target_component,
                  "command": int(command), "confirmation": 0,
                  **{f"param{i + 1}": v for i, v in enumerate(p)}}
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
        self._require()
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

    async def request_streams(self, rates: Mapping[int, float]) -> dict[int, int | None]:
        """Like :meth:`PymavlinkLink.request_streams`: msg_id -> MAV_RESULT (None = no answer); never raises."""
        out: dict[int, int | None] = {}
        for msg_id, hz in rates.items():
            try:
                await self.set_message_interval(msg_id, hz)
                out[msg_id] = MAV_RESULT_ACCEPTED
            except CommandRejected as exc:
                out[msg_id] = exc.result
                log.warning("stream %d at %g Hz refused: %s", msg_id, hz, exc)
            except LinkTimeout:
                out[msg_id] = None
                log.warning("stream %d at %g Hz: no answer", msg_id, hz)
        self.stream_results.update(out)
        return out

    # ------------------------------------------------------------------ parameters
    async def _param_call(self, fn: Callable[..., Any], *args: Any, what: str) -> Any:
        from mavsdk.plugins.param import ParamError

        self._require()
        assert self._loop is not None
        try:
            return await self._loop.run_in_executor(None, fn, *args)
        except ParamError as exc:
            if exc.result.name == "TIMEOUT":
                raise LinkTimeout(f"{what}: timeout (MAVSDK)") from exc
            raise LinkError(f"{what}: {exc.result.name} (MAVSDK)") from exc

    async def param_read(self, name: str, timeout_s: float = 1.0) -> tuple[float | int, int]:
        """``get_param_int``, falling back to ``get_param_float`` on WRONG_TYPE -> (value, 6 or 9).

        MAVSDK applies its own timeout/retries; ``timeout_s`` is not used.
        """
        from mavsdk.plugins.param import ParamError

        self._require()
        assert self._loop is not None
        try:
            v = await self._loop.run_in_executor(None, self._param.get_param_int, name)
            return int(v), 6
        except ParamError as exc:
            if exc.result.name != "WRONG_TYPE":
                if exc.result.name == "TIMEOUT":
                    raise LinkTimeout(f"param_read({name}): timeout (MAVSDK)") from exc
                raise LinkError(f"param_read({name}): {exc.result.name} (MAVSDK)") from exc
        v = await self._param_call(self._param.get_param_float, name, what=f"param_read({name})")
        return float(v), 9

    async def param_set(self, name: str, value: float | int, param_type: int,
                        timeout_s: float = 1.0) -> float | int:
        """``set_param_int`` (MAV_PARAM_TYPE_INT32 = 6) or ``set_param_float`` (REAL32 = 9); MAVSDK
        waits for the echoed PARAM_VALUE. Returns the value read back."""
        if param_type == 6:
            if isinstance(value, float) and value != int(value):
                raise ValueError(f"INT32 parameter {name} needs an integer value, got {value!r}")
            await self._param_call(self._param.set_param_int, name, int(value), what=f"param_set({name})")
        elif param_type == 9:
            await self._param_call(self._param.set_param_float, name, float(value), what=f"param_set({name})")
        else:
            raise ValueError(f"MAVSDK backend supports MAV_PARAM_TYPE 6 (INT32) and 9 (REAL32), got {param_type}")
        self._notify_out("PARAM_SET", {"mavpackettype": "PARAM_SET", "param_id": name,
                                       "param_value": value, "param_type": param_type})
        echo, _ = await self.param_read(name)
        return echo

    async def param_fetch_all(self, timeout_s: float = 30.0) -> dict[str, tuple[float | int, int]]:
        """``Param.get_all_params`` -> name -> (value, MAV_PARAM_TYPE)."""
        ap = await self._param_call(self._param.get_all_params, what="get_all_params")
        out: dict[str, tuple[float | int, int]] = {p.name: (int(p.value), 6) for p in ap.int_params}
        out.update({p.name: (float(p.value), 9) for p in ap.float_params})
        return out
