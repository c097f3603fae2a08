"""The flight of ``companion identify``: the mission machinery with an excitation instead of a landing.

Sequence (:class:`IdentifyMission`, a :class:`~companion.mission.Mission`): connect; read PX4's
MPC_THR_HOVER and rate gains (and check the safety parameters as ``fly`` does); TIMESYNC requests
at ``identify.timesync_hz`` from then on; without ``--takeover``: ``identify.ground_s`` at rest on
the ground (rangefinder and IMU), arm, AUTO_TAKEOFF (and DO_REPOSITION above
``mission.landing_point_ne_m`` when set); then the hold (:mod:`.excite`) pre-streamed, OFFBOARD,
the schedule (hover, collective doublets, rate doublets per axis), and the vehicle handed back to
PX4's Hold. Any bound of the hold (height, tilt, horizontal drift, yaw) exceeded, stale telemetry,
OFFBOARD lost, or Ctrl-C: the mission's failsafe hands the vehicle to Hold and stops with the reason.

Everything received and sent is kept in :class:`FlightData` (companion clock for sends and
receptions, PX4's clock for the samples' own stamps) for :mod:`.analyse`, and recorded to MCAP
when a recorder is given.
"""

from __future__ import annotations

import asyncio
import dataclasses
import logging
import math
from dataclasses import dataclass, field
from typing import Any

from companion.clock import Clock
from companion.config import AppConfig
from companion.errors import FailsafeError, LinkError
from companion.identify.excite import HoldRef, HoldState, excitation, hold_errors, hold_step, schedule
from companion.link.base import AutopilotLink
from companion.mission import Mission
from companion.recording.base import Recorder
from companion.types import AttitudeSample, DistanceSample, ImuSample, LocalPositionSample
from mavcommon.px4 import PX4_AUTO_LOITER, PX4_MAIN_AUTO, PX4_MAIN_OFFBOARD

log = logging.getLogger(__name__)

#: PX4 parameters identify reads and reports (what PX4 believes; identify trusts what it measures)
PX4_PARAMS = ("MPC_THR_HOVER", "MC_ROLLRATE_P", "MC_ROLLRATE_I", "MC_ROLLRATE_D", "MC_ROLLRATE_K",
              "MC_PITCHRATE_P", "MC_PITCHRATE_I", "MC_PITCHRATE_D", "MC_PITCHRATE_K",
              "MC_YAWRATE_P", "MC_YAWRATE_I", "MC_YAWRATE_K")
ATTITUDE_TARGET = "ATTITUDE_TARGET"


@dataclass
class FlightData:
    """What identify flew and saw. Times in s: ``t`` companion clock, ``t_px4`` PX4's stamp.

    Rows: ``sp`` (t, p, q, r, thrust) sent; ``att`` (t_px4, t, roll, pitch, yaw, p, q, r);
    ``imu`` (t_px4, t, ax, ay, az, gx, gy, gz); ``pos`` (t_px4, t, n, e, d, vn, ve, vd); ``rng``
    (t_px4, t, distance, below_min); ``timesync`` (t_send, t_px4, t_recv); ``blocks`` name ->
    (t0, t1) companion time; ``px4_params`` name -> value; ``px4_thrust`` (t, thrust) PX4's own
    ATTITUDE_TARGET before we took over.
    """

    sp: list[tuple[float, ...]] = field(default_factory=list)
    att: list[tuple[float, ...]] = field(default_factory=list)
    imu: list[tuple[float, ...]] = field(default_factory=list)
    pos: list[tuple[float, ...]] = field(default_factory=list)
    rng: list[tuple[float, ...]] = field(default_factory=list)
    timesync: list[tuple[float, float, float]] = field(default_factory=list)
    blocks: dict[str, tuple[float, float]] = field(default_factory=dict)
    px4_params: dict[str, float] = field(default_factory=dict)
    px4_thrust: list[tuple[float, float]] = field(default_factory=list)
    takeover: bool = True
    stopped: str = ""           # the reason when the flight did not complete

    def air_time_s(self) -> float:
        """OFFBOARD time of the identification (from OFFBOARD to the hand-back), s."""
        b = self.blocks.get("offboard")
        return b[1] - b[0] if b else math.nan


async def identify_preflight(mission: "IdentifyMission") -> None:
    """Read PX4's hover thrust and rate gains, then check the safety parameters ``fly`` checks.

    The hover thrust and the gains are what identify measures, so they are checked against the
    values PX4 has (never refused for differing from the configuration); the offboard-loss and
    forwarding parameters must be safe.
    """
    from companion.params_tool import preflight_param_check
    for name in PX4_PARAMS:
        try:
            val, _ = await mission.link.param_read(name)
        except (LinkError, TimeoutError) as exc:
            log.warning("identify: cannot read %s (%s)", name, exc)
            continue
        mission.data.px4_params[name] = float(val)
    expected = {k: v for k, v in mission.data.px4_params.items()
                if k == "MPC_THR_HOVER" or k.startswith(("MC_ROLLRATE", "MC_PITCHRATE"))}
    if len(expected) == 9:
        problems = await preflight_param_check(mission.link, expected, retries=3)
        if problems:
            raise FailsafeError("unsafe PX4 parameters: " + "; ".join(problems))
    else:
        raise FailsafeError("cannot read MPC_THR_HOVER and the MC_ROLLRATE_*/MC_PITCHRATE_* gains")


class IdentifyMission(Mission):
    """The identification flight (module docstring). ``data`` holds the result of :meth:`run`."""

    def __init__(self, cfg: AppConfig, link: AutopilotLink, clock: Clock, *,
                 recorder: Recorder | None = None, stop: asyncio.Event | None = None) -> None:
        # no landing plan is solved: no plan-worker process
        cfg = dataclasses.replace(cfg, mission=dataclasses.replace(cfg.mission, plan_worker="inline"))
        super().__init__(cfg, link, clock, recorder=recorder, stop=stop)
        self.icfg = cfg.identify
        self.segs = schedule(self.icfg)
        self.data = FlightData()
        self._ref: HoldRef | None = None
        self._hold = HoldState()
        self._engaged = False
        self._t_exc0_ns: int | None = None
        self._block = "hold"
        self._ts_pending: dict[int, int] = {}
        link.add_sample_listener(self._keep_sample)
        link.add_message_listener(self._keep_message)

    # ---------------------------------------------------------------- data
    def _keep_sample(self, s: Any, t_ns: int) -> None:
        t = t_ns * 1e-9
        if isinstance(s, AttitudeSample):
            self.data.att.append((s.t_boot_s, t, s.roll_rad, s.pitch_rad, s.yaw_rad,
                                  s.rollspeed_rad_s, s.pitchspeed_rad_s, s.yawspeed_rad_s))
        elif isinstance(s, ImuSample):
            self.data.imu.append((s.t_boot_s, t, *s.acc_frd_m_s2, *s.gyro_frd_rad_s))
        elif isinstance(s, LocalPositionSample):
            self.data.pos.append((s.t_boot_s, t, *s.pos_ned_m, *s.vel_ned_m_s))
        elif isinstance(s, DistanceSample):
            self.data.rng.append((s.t_boot_s, t, s.distance_m, float(s.below_min)))

    def _keep_message(self, direction: str, name: str, fields: dict[str, Any], raw: bytes, t_ns: int) -> None:
        if direction != "in":
            return
        if name == "TIMESYNC" and fields.get("tc1", 0) != 0:
            sent = self._ts_pending.pop(int(fields.get("ts1", -1)), None)
            if sent is not None:
                self.data.timesync.append((sent * 1e-9, fields["tc1"] * 1e-9, t_ns * 1e-9))
        elif name == ATTITUDE_TARGET and not self._engaged:
            th = fields.get("thrust")
            if th is not None and math.isfinite(th):
                self.data.px4_thrust.append((t_ns * 1e-9, float(th)))

    async def _timesync_loop(self) -> None:
        send = getattr(self.link, "send_message", None)
        codec = getattr(self.link, "codec", None)
        if send is None or codec is None:
            log.warning("identify: this link backend cannot send TIMESYNC; no round-trip latency")
            return
        period = int(1e9 / self.icfg.timesync_hz)
        while True:
            t = self.clock.now_ns()
            self._ts_pending[t] = t
            if len(self._ts_pending) > 64:
                self._ts_pending.pop(next(iter(self._ts_pending)))
            try:
                send(codec.mav.timesync_encode(0, t))
            except (LinkError, OSError) as exc:
                log.warning("identify: TIMESYNC not sent (%s)", exc)
            await self.clock.sleep_until(t + period)

    # ---------------------------------------------------------------- flight
    def _command(self, name: str, **args: Any) -> None:
        if name == "rewarm":        # PX4 flies our setpoints from here: the hold starts afresh
            self._hold = HoldState()
            self._engaged = True
        super()._command(name, **args)

    def _raise_if_failed(self) -> None:
        super()._raise_if_failed()
        if self.state == "identify" and not self._in_offboard():
            st = self.link.status
            raise FailsafeError(f"offboard lost: vehicle now in custom_mode 0x{st.custom_mode:08x}"
                                if st else "offboard lost")

    def _hover_guess(self) -> float:
        """Thrust to hold from: PX4's own collective while it hovered (ATTITUDE_TARGET), else
        MPC_THR_HOVER, else the configuration's hover thrust."""
        recent = [th for _, th in self.data.px4_thrust[-20:] if 0.05 < th < 0.95]
        if recent:
            recent.sort()
            return recent[len(recent) // 2]
        return self.data.px4_params.get("MPC_THR_HOVER", self.cfg.controller.vehicle.hover_thrust)

    async def _fly(self, takeover: bool, result: Any) -> None:
        self.data.takeover = takeover
        await self._connect()
        ts_task = asyncio.create_task(self._timesync_loop(), name="timesync")
        try:
            self._set_state("waiting_for_estimate")
            await self._wait_for(lambda: self.core.estimator.att is not None and self.core.estimator.pos is not None
                                 and self.link.status is not None, 10.0, "attitude and position telemetry")
            if not takeover:
                st = self.link.status
                if st is not None and st.armed:
                    raise FailsafeError("refusing the ground measurement: vehicle already armed "
                                        "(use --takeover in the air)")
                self._set_state("ground", seconds=self.icfg.ground_s)
                t0 = self.clock.now_ns()
                await self._watch(self.icfg.ground_s)
                self.data.blocks["ground"] = (t0 * 1e-9, self.clock.now_ns() * 1e-9)
                await self._take_off()
            await self._wait_for(lambda: self.core.estimator.ready(), 5.0, "an estimate with the rangefinder")
            self._verify_hover()
            est = self.core.estimator.estimate()
            assert est is not None
            self._ref = HoldRef(est.pos_ned_m, est.yaw_rad, self._hover_guess())
            await self._enter_offboard()
            self._t_exc0_ns = t_exc0 = self.clock.now_ns()
            total = self.segs[-1].t1_s
            self._set_state("identify", seconds=total, hover_guess=self._ref.hover_thrust_norm)
            await self._watch(total)
            t_end = self.clock.now_ns()
            self.data.blocks.update({s.name: (t_exc0 * 1e-9 + s.t0_s, t_exc0 * 1e-9 + s.t1_s) for s in self.segs})
            self.data.blocks["offboard"] = (t_exc0 * 1e-9, t_end * 1e-9)
            self._set_state("hand_back")
            await self.link.set_px4_mode(PX4_MAIN_AUTO, PX4_AUTO_LOITER)
            await self._wait_for(lambda: self.link.status is not None
                                 and self.link.status.main_mode != PX4_MAIN_OFFBOARD, 3.0,
                                 "Hold in HEARTBEAT after the identification")
            self._set_state("in_hold")
        except FailsafeError as exc:
            self.data.stopped = exc.reason
            raise
        finally:
            ts_task.cancel()
            try:
                await ts_task
            except asyncio.CancelledError:
                pass
            await self._stop_loop()

    # ---------------------------------------------------------------- tick
    def _tick(self, t_ns: int) -> bool:
        self._resolve_after_tick()
        est = self.core.estimator.estimate()
        ref = self._ref
        if est is None or ref is None:
            return True
        fault = self.core.check_estimate(est, t_ns)
        if fault is not None:
            self._loop_fault = fault
            return False
        t_s = t_ns * 1e-9
        if self._t_exc0_ns is not None:
            d_rates, d_thrust, block = excitation(self.icfg, self.segs, (t_ns - self._t_exc0_ns) * 1e-9)
        else:
            d_rates, d_thrust, block = (0.0, 0.0, 0.0), 0.0, "prestream"
        if block != self._block:
            self._block = block
            self.rec.log("/identify/block", t_ns, {"block": block})
        lim = self.cfg.controller.limits
        sp, self._hold = hold_step(self.icfg, ref, self._hold, est, t_s, d_rates, d_thrust,
                                   (lim.thrust_min_norm, lim.thrust_max_norm))
        if self._engaged:
            err = self._bound_fault(ref, est)
            if err is not None:
                self._loop_fault = f"identify stopped in {block}: {err}"
                return False
        try:
            self.link.send_rates(sp, int(t_ns // 1_000_000) & 0xFFFFFFFF)
        except (LinkError, OSError, ValueError) as exc:
            self._loop_fault = f"link loss: cannot send setpoint ({exc})"
            return False
        self.data.sp.append((t_s, sp.roll_rate_rad_s, sp.pitch_rate_rad_s, sp.yaw_rate_rad_s, sp.thrust_norm))
        if self._recording:
            self.rec.log("/control/setpoint", t_ns, {
                "roll_rate_rad_s": sp.roll_rate_rad_s, "pitch_rate_rad_s": sp.pitch_rate_rad_s,
                "yaw_rate_rad_s": sp.yaw_rate_rad_s, "thrust_norm": sp.thrust_norm, "phase": block})
        return True

    def _bound_fault(self, ref: HoldRef, est: Any) -> str | None:
        c = self.icfg
        dh, dxy, tilt, dyaw = hold_errors(ref, est)
        if abs(dh) > c.max_height_error_m:
            return f"height {dh:+.2f} m from the hold height (bound {c.max_height_error_m} m)"
        if math.degrees(tilt) > c.max_tilt_deg:
            return f"tilt {math.degrees(tilt):.1f}° (bound {c.max_tilt_deg}°)"
        if dxy > c.max_position_error_m:
            return f"drifted {dxy:.2f} m from the hold point (bound {c.max_position_error_m} m)"
        if math.degrees(abs(dyaw)) > c.max_yaw_error_deg:
            return f"yaw {math.degrees(dyaw):+.1f}° from the hold heading (bound {c.max_yaw_error_deg}°)"
        return None
