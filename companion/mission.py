"""The landing mission: takeover (or take-off), OFFBOARD, settle, LQT+RC landing, touchdown, disarm.

The mission is the only place that sequences the vehicle. It owns the control-loop task and reacts
to failsafes (stale telemetry, estimator fault, offboard rejected or lost, link loss, tracking error
too large, user abort). On a failsafe in the air it hands the vehicle to PX4 (Hold by default, or
Land) and stops streaming; PX4's own COM_OF_LOSS_T failsafe covers the case where even that
command cannot get through.
"""

from __future__ import annotations

import asyncio
import dataclasses
import enum
import json
import logging
import math
import sys
from dataclasses import dataclass, field
from typing import Any

from companion.clock import Clock
from companion.config import AppConfig, to_dict
from companion.core import FlightCore, Phase, TickResult
from companion.errors import CommandRejected, FailsafeError, LinkError, LinkTimeout
from companion.link.base import AutopilotLink
from companion.loop import LoopStats, prepare_runtime, run_fixed_rate
from companion.planning import PlanWorker, PlanWorkerError
from companion.recording.base import NullRecorder, Recorder
from companion.types import VehicleStatus
from mavcommon.px4 import (MAV_LANDED_STATE_IN_AIR, MAV_LANDED_STATE_ON_GROUND, MAV_LANDED_STATE_TAKEOFF,
                           PX4_AUTO_LAND, PX4_AUTO_LOITER, PX4_AUTO_TAKEOFF, PX4_MAIN_AUTO, PX4_MAIN_OFFBOARD)

log = logging.getLogger(__name__)

#: GIL switch interval while a worker thread solves the landing plan: the control task waits at most
#: about this long for the interpreter (CPython's default is 5 ms, longer than a 250 Hz period).
PLAN_SWITCH_INTERVAL_S = 0.0002


def _resolve(fut: asyncio.Future[None]) -> None:
    if not fut.done():
        fut.set_result(None)


async def _in_thread(fn: Any) -> Any:
    """Run ``fn`` in a worker thread with a short GIL switch interval (restored afterwards)."""
    old = sys.getswitchinterval()
    sys.setswitchinterval(min(old, PLAN_SWITCH_INTERVAL_S))
    try:
        return await asyncio.to_thread(fn)
    finally:
        sys.setswitchinterval(old)


PLAN_ATTEMPTS = 3
#: how long the full mission retries arming while PX4's preflight checks refuse it (after boot PX4
#: refuses for a few seconds: "heading estimate invalid")
ARM_RETRY_S = 15.0


def next_plan_lead(lead_s: float, solve_s: float, attempt: int, max_lead_s: float) -> float | None:
    """Lead for the next landing-plan request after a solve of ``solve_s`` finished after its t0.

    The next request leaves twice the measured solve time (a loaded machine is rarely faster on the
    next try), never less than before and at most ``max_lead_s`` (the first solve may include the
    plan worker's start; the filters' snapshot must not get too old to land from); None when the
    attempts are used up.
    """
    if attempt >= PLAN_ATTEMPTS:
        return None
    return min(max(lead_s, 2.0 * solve_s), max(lead_s, max_lead_s))


async def param_preflight(mission: "Mission") -> None:
    """Refuse to fly when PX4 parameters the controller relies on have unsafe values."""
    from companion.params_tool import expected_for_preflight, preflight_param_check
    expected = expected_for_preflight(mission.cfg.controller.vehicle.hover_thrust_norm)
    problems = await preflight_param_check(mission.link, expected, retries=3)
    if problems:
        raise FailsafeError("unsafe PX4 parameters: " + "; ".join(problems))


class Outcome(enum.Enum):
    LANDED = "landed and disarmed"
    ABORTED = "aborted"


@dataclass
class MissionResult:
    outcome: Outcome
    reason: str = ""
    t0_s: float | None = None
    tf_s: float | None = None
    loop: LoopStats = field(default_factory=LoopStats)
    rejected: dict[str, int] = field(default_factory=dict)
    latency_estimate_s: float | None = None    # online estimate of the link latency (last accepted fit)
    latency_used_s: float | None = None        # the latency the landing flew with (frozen at its plan)
    slope_estimate: dict[str, Any] | None = None   # slope.source "auto": the survey's fit and verdict
    go_arounds: int = 0                        # go-arounds flown before the final touchdown (or hand-over)
    go_around_reasons: list[str] = field(default_factory=list)
    commit: dict[str, float] | None = None     # the last approach at its commit point (companion.goaround)

    @property
    def ok(self) -> bool:
        return self.outcome is Outcome.LANDED


def sample_fields(sample: Any) -> dict[str, Any]:
    d = {"kind": type(sample).__name__}
    for f in dataclasses.fields(sample):
        v = getattr(sample, f.name)
        d[f.name] = list(v) if isinstance(v, tuple) else v
    return d


class Mission:
    def __init__(self, cfg: AppConfig, link: AutopilotLink, clock: Clock, *,
                 recorder: Recorder | None = None, rc_enabled: bool = True,
                 stop: asyncio.Event | None = None) -> None:
        self.cfg = cfg
        self.link = link
        self.clock = clock
        self.rec = recorder or NullRecorder()
        self._recording = not isinstance(self.rec, NullRecorder)
        self.core = FlightCore(cfg, rc_enabled=rc_enabled)
        self.stop = stop or asyncio.Event()
        self.stats = LoopStats()
        self.state = "init"
        self._loop_task: asyncio.Task | None = None
        self._loop_fault: str | None = None
        self.ticks: list[TickResult] = []
        self.keep_ticks = False
        self.on_tick = None   # optional callback(TickResult, t_ns) for the demo's metrics
        self.preflight_hook = None   # optional async fn(mission) run after connecting (param checks)
        self._gpi: dict[str, Any] | None = None
        self._planner: PlanWorker | None = None
        self._after_tick: list[asyncio.Future[None]] = []
        self._restore_runtime: Any = None
        self._survey_col: Any = None          # a SurveyCollector while the slope survey flies
        self.slope_estimate: dict[str, Any] | None = None
        self._handover_land = False   # the go-arounds are used up: PX4 Land, whatever failsafe.abort_action says

    # ---------------------------------------------------------------- plumbing
    def _set_state(self, state: str, **info: Any) -> None:
        self.state = state
        log.info("mission: %s %s", state, info or "")
        self.rec.log("/mission/state", self.clock.now_ns(), {"state": state, **info})

    def _on_sample(self, sample: Any, t_ns: int) -> None:
        if self._survey_col is not None:
            self._survey_col.add(sample)
        if isinstance(sample, VehicleStatus) and sample.landed_state == self.core.estimator.landed_state:
            return       # the core reads only landed_state (touchdown evidence): changes only
        if self._recording:
            self.rec.log("/core/sample", t_ns, sample_fields(sample))
        self.core.on_sample(sample, t_ns)

    def _on_message(self, direction: str, name: str, fields: dict[str, Any], raw: bytes, t_ns: int) -> None:
        if direction == "in" and name == "GLOBAL_POSITION_INT":
            self._gpi = fields

    def _command(self, name: str, **args: Any) -> None:
        t = self.clock.now_ns()
        self.rec.log("/core/command", t, {"name": name, "args": json.dumps(args)})
        self.core.command(name, t, **args)

    async def _command_after_tick(self, name: str, **args: Any) -> None:
        """Run a core command just after the next tick, so its cost (installing a plan: ~0.5 ms)
        lands in the slack before the following deadline instead of delaying a tick."""
        if self._loop_task is not None and not self._loop_task.done():
            fut: asyncio.Future[None] = asyncio.get_running_loop().create_future()
            self._after_tick.append(fut)
            while not fut.done():
                self._raise_if_failed()
                await asyncio.wait({fut, self._loop_task}, return_when=asyncio.FIRST_COMPLETED)
        self._command(name, **args)

    def _resolve_after_tick(self) -> None:
        """Wake the :meth:`_command_after_tick` waiters (called at the start of every tick)."""
        if self._after_tick:
            waiters, self._after_tick = self._after_tick, []
            for fut in waiters:
                if not fut.done():
                    fut.get_loop().call_soon(_resolve, fut)

    def _tick(self, t_ns: int) -> bool:
        self._resolve_after_tick()
        rec = self._recording
        if rec:
            self.rec.log("/core/tick", t_ns, {"t_ns": t_ns})
        res = self.core.tick(t_ns)
        if res.setpoint is not None:
            sp = res.setpoint
            try:
                self.link.send_rates(sp, int(t_ns // 1_000_000) & 0xFFFFFFFF)
            except (LinkError, OSError, ValueError) as exc:
                self._loop_fault = f"link loss: cannot send setpoint ({exc})"
                return False
        if rec:
            self._record_tick(res, t_ns)
        if self.on_tick is not None:
            self.on_tick(res, t_ns)
        if res.phase is Phase.ABORTED:
            self._loop_fault = res.fault or "aborted"
            return False
        return True

    def _record_tick(self, res: TickResult, t_ns: int) -> None:
        if res.setpoint is not None:
            sp = res.setpoint
            self.rec.log("/control/setpoint", t_ns, {
                "roll_rate_rad_s": sp.roll_rate_rad_s, "pitch_rate_rad_s": sp.pitch_rate_rad_s,
                "yaw_rate_rad_s": sp.yaw_rate_rad_s, "thrust_norm": sp.thrust_norm,
                "phase": res.phase.value})
        if res.estimate is not None:
            e = res.estimate
            self.rec.log("/estimate", t_ns, {
                "t_boot_s": e.t_boot_s, "height_m": e.height_m, "vz_up_m_s": e.vz_up_m_s,
                "roll_rad": e.roll_rad, "pitch_rad": e.pitch_rad, "yaw_rad": e.yaw_rad,
                "p_rad_s": e.rates_frd_rad_s[0], "q_rad_s": e.rates_frd_rad_s[1],
                "r_rad_s": e.rates_frd_rad_s[2], "north_m": e.pos_ned_m[0], "east_m": e.pos_ned_m[1],
                "down_m": e.pos_ned_m[2], "vn_m_s": e.vel_ned_m_s[0], "ve_m_s": e.vel_ned_m_s[1],
                "vd_m_s": e.vel_ned_m_s[2], "valid": e.valid})
        if res.diag:
            self.rec.log("/control/diag", t_ns, res.diag)
        if res.latency is not None:
            self.rec.log("/latency", t_ns, res.latency)

    def _on_timing(self, deadline: int, start: int, end: int, missed: int) -> None:
        if not self._recording:
            return
        self.rec.log("/loop/timing", end, {"deadline_ns": deadline, "start_ns": start,
                                            "end_ns": end, "missed": missed,
                                            "lateness_us": (start - deadline) / 1e3,
                                            "compute_us": (end - start) / 1e3})

    async def _sleep(self, dt_s: float) -> None:
        await self.clock.sleep_until(self.clock.now_ns() + int(dt_s * 1e9))

    async def _wait_for(self, pred, timeout_s: float, what: str, poll_s: float = 0.02) -> None:
        deadline = self.clock.now_ns() + int(timeout_s * 1e9)
        while not pred():
            self._raise_if_failed()
            if self.clock.now_ns() >= deadline:
                raise FailsafeError(f"timed out after {timeout_s:.1f} s waiting for {what}")
            await self._sleep(poll_s)

    def _raise_if_failed(self) -> None:
        if self.stop.is_set():
            raise FailsafeError("user abort (Ctrl-C)")
        if self._loop_fault is not None:
            raise FailsafeError(self._loop_fault)
        if self._loop_task is not None and self._loop_task.done():
            raise FailsafeError(self._loop_fault or "control loop stopped")
        st = self.link.status
        if self.state in ("settle", "survey", "survey_settle", "landing", "go_around") and not self._in_offboard():
            raise FailsafeError(f"offboard lost: vehicle now in custom_mode 0x{st.custom_mode:08x}"
                                if st else "offboard lost")
        if st is not None:
            age = (self.clock.now_ns() - st.t_rx_ns) * 1e-9
            if age > self.cfg.link.heartbeat_timeout_s:
                raise FailsafeError(f"link loss: no HEARTBEAT for {age:.1f} s")

    def _in_offboard(self) -> bool:
        st = self.link.status
        return st is not None and st.main_mode == PX4_MAIN_OFFBOARD

    # ---------------------------------------------------------------- mission
    async def run(self, takeover: bool = True) -> MissionResult:
        self.rec.metadata("config_json", {"config": json.dumps(to_dict(self.cfg)),
                                          "rc_enabled": json.dumps(self.core.controller_rc_enabled)})
        self.link.add_sample_listener(self._on_sample)
        # a message listener costs every frame a to_dict() and a copy: only who needs them
        if self._recording:
            self.link.add_message_listener(self.rec.log_mavlink)
        if not takeover:
            self.link.add_message_listener(self._on_message)   # GLOBAL_POSITION_INT for DO_REPOSITION
        result = MissionResult(Outcome.ABORTED, loop=self.stats)
        if self.cfg.mission.plan_worker == "process" and getattr(self.clock, "realtime", False):
            self._planner = PlanWorker(self.cfg, rc_enabled=self.core.controller_rc_enabled)
            try:
                await self._planner.start()     # the child imports and builds while we connect
            except OSError as exc:
                log.warning("cannot start the plan worker (%s): plans are solved in a thread", exc)
                self._planner = None
        try:
            await self._fly(takeover, result)
            result.outcome = Outcome.LANDED
        except FailsafeError as exc:
            result.reason = exc.reason
            self.rec.log("/failsafe", self.clock.now_ns(), {"reason": exc.reason, "state": self.state})
            log.error("failsafe: %s (state %s)", exc.reason, self.state)
            await self._hand_over(exc.reason)
        except (LinkError, CommandRejected) as exc:
            result.reason = f"{type(exc).__name__}: {exc}"
            self.rec.log("/failsafe", self.clock.now_ns(), {"reason": result.reason, "state": self.state})
            await self._hand_over(result.reason)
        finally:
            await self._stop_loop()
            if self._planner is not None:
                await self._planner.close()
                self._planner = None
            if self._restore_runtime is not None:
                self._restore_runtime()
                self._restore_runtime = None
            result.t0_s, result.tf_s = self.core.t0_s, self.core.tf_s
            result.rejected = dict(self.core.estimator.rejected)
            result.go_arounds = len(self.core.go_around_reasons)
            result.go_around_reasons = list(self.core.go_around_reasons)
            result.commit = self.core.commit_state
            result.latency_estimate_s = self.core.latency_estimate_s
            result.latency_used_s = self.core.latency_used_s
            result.slope_estimate = self.slope_estimate
        return result

    async def _connect(self) -> None:
        """Open the link, run the pre-flight hook, prepare the real-time runtime."""
        cfg = self.cfg
        self._set_state("connecting", url=cfg.link.url)
        await self.link.start(timeout_s=cfg.link.connect_timeout_s)
        if self.preflight_hook is not None:
            self._set_state("preflight_params")
            await self.preflight_hook(self)
        if getattr(self.clock, "realtime", False):
            # before the estimate is awaited: the one full collection here must not look like a
            # telemetry gap to the first tick
            self._restore_runtime = prepare_runtime(cfg.loop.realtime_priority, cfg.loop.gc_freeze)

    async def _enter_offboard(self) -> None:
        """Start the control loop, pre-stream its setpoints, switch PX4 to OFFBOARD."""
        cfg = self.cfg
        self._set_state("prestream")
        self._loop_task = asyncio.create_task(
            run_fixed_rate(self.clock, cfg.loop.period_ns, self._tick, stats=self.stats,
                           on_timing=self._on_timing), name="control-loop")
        stream_start = self.clock.now_ns()
        await self._wait_for(lambda: (self.clock.now_ns() - stream_start) * 1e-9 >= cfg.mission.prestream_s,
                             cfg.mission.prestream_s + 1.0, "pre-stream")
        self._set_state("request_offboard")
        try:
            await self.link.set_px4_mode(PX4_MAIN_OFFBOARD, 0)
        except CommandRejected as exc:
            raise FailsafeError(f"offboard rejected: DO_SET_MODE answered MAV_RESULT {exc.result}") from exc
        except LinkTimeout as exc:
            raise FailsafeError(f"offboard rejected: no COMMAND_ACK ({exc})") from exc
        # PX4 switches before it ACKs and flies our setpoints from then on, while its HEARTBEAT (1 Hz
        # on the API link) may show OFFBOARD up to a second later: restart the filters at the ACK
        await self._command_after_tick("rewarm")
        await self._wait_for(self._in_offboard, cfg.mission.offboard_ack_timeout_s, "OFFBOARD in HEARTBEAT")

    async def _fly(self, takeover: bool, result: MissionResult) -> None:
        cfg = self.cfg
        await self._connect()
        self._set_state("waiting_for_estimate")
        await self._wait_for(lambda: self.core.estimator.ready() and self.link.status is not None,
                             10.0, "attitude, position and rangefinder telemetry")
        if not takeover:
            await self._take_off()
        self._verify_hover()
        lp = cfg.mission.landing_point_ne_m
        self._command("hold", **({"landing_point_ne": list(lp)} if lp is not None else {}))
        await self._enter_offboard()
        self._set_state("settle", seconds=cfg.mission.settle_s)
        lead = cfg.mission.plan_lead_s
        await self._watch(max(0.0, cfg.mission.settle_s - lead))
        await self._survey()
        await self._land(lead)
        self._set_state("touchdown", contact=self.core.td_state.reason)
        await self._wait_disarm()
        self._set_state("disarmed")

    async def _survey(self) -> None:
        """``slope.source = "auto"``: fly the survey pattern above the landing point, fit the plane
        under it from every rangefinder, then land on the estimate (or refuse: FailsafeError).

        The core moves its hold point along the pattern (``survey`` command) with the plane offset
        frozen; the samples are collected here as they arrive; the fit (tens of ms) and the new
        controller (~0.3 s) are computed off the tick in real time (inline in lockstep); ``set_slope``
        installs both; then ``survey.settle_s`` of hover on the new controller before the plan.
        The estimate and its verdict go to ``/slope/estimate`` and :attr:`slope_estimate`.
        """
        cfg = self.cfg
        if cfg.slope.source != "auto":
            return
        import numpy as np   # noqa: PLC0415
        from companion.estimation.estimator import slope_normal_ned
        from companion.estimation.survey import SurveyCollector, survey_verdict
        sc = cfg.survey
        est = self.core.estimator
        mounts = {int(r[0]): (float(r[1]), float(r[2]), float(r[3])) for r in sc.rangefinders}
        primary = est.range_id if est.range_id is not None else max(0, cfg.estimator.rangefinder_id)
        mounts[primary] = tuple(cfg.estimator.rangefinder_pos_frd_m)
        col = SurveyCollector(mounts)
        lateral = cfg.controller.lateral_enabled
        seconds = sc.duration_s     # without the lateral channels: a hover over the point that long
        start_ns = self.clock.now_ns()
        self._set_state("survey", seconds=seconds, radius_m=sc.radius_m if lateral else 0.0,
                        rangefinders=sorted(mounts))
        self._survey_col = col
        try:
            await self._command_after_tick("survey")
            await self._watch(seconds + 0.1)
        finally:
            self._survey_col = None
        rng_lim = (est.rng.min_m, est.rng.max_m) if est.rng is not None else (0.05, 8.0)
        lp = est.landing_point_ne or (0.0, 0.0)
        prior = slope_normal_ned(math.radians(cfg.slope.roll_deg), math.radians(cfg.slope.pitch_deg))
        realtime = getattr(self.clock, "realtime", False)

        def fit() -> Any:
            rays = col.rays(sc.position_window_s)
            return survey_verdict(rays, sc, lp, prior, np.random.default_rng(0), rng_lim, col.group_std_m(sc))
        res = await _in_thread(fit) if realtime else fit()
        reason = res.reason
        prepared = None
        if res.ok:
            try:
                prepared = (await _in_thread(lambda: self.core.prepare_slope(res.roll_rad, res.pitch_rad))
                            if realtime else self.core.prepare_slope(res.roll_rad, res.pitch_rad))
            except (ValueError, ArithmeticError) as exc:     # ConfigError: beyond the controller's max slope
                reason = f"the controller cannot land on it: {exc}"
        info = {**res.to_dict(), "ok": res.ok and prepared is not None, "refused_reason": reason,
                "survey_s": (self.clock.now_ns() - start_ns) * 1e-9, "unknown_ids": sorted(col.unknown_ids)}
        self.slope_estimate = info
        self.rec.log("/slope/estimate", self.clock.now_ns(), {k: (json.dumps(v) if isinstance(v, list) else v)
                                                              for k, v in info.items()})
        log.info("slope survey: %s", info)
        if prepared is None:
            raise FailsafeError(f"slope survey refused: {reason}")
        await self._command_after_tick("set_slope", roll_rad=res.roll_rad, pitch_rad=res.pitch_rad,
                                       offset_m=res.offset_m)
        if self._planner is not None:     # its controller was built for the prior slope
            await self._planner.close()
            self._planner = None
        self._set_state("survey_settle", seconds=sc.settle_s, roll_deg=math.degrees(res.roll_rad),
                        pitch_deg=math.degrees(res.pitch_rad), normal_std_mrad=res.fit.normal_std_mrad)
        await self._watch(sc.settle_s)
        info["survey_s"] = (self.clock.now_ns() - start_ns) * 1e-9

    async def _land(self, lead_s: float) -> None:
        """Plan, fly and touch down; a landing the core gives up before its commit point
        (:mod:`companion.goaround`) climbs back to the start height, settles and is planned again,
        at most ``goaround.retries`` times. Returns at touchdown (phase CUT); a landing that still
        goes wrong with no go-around left aborts with PX4 Land as the hand-over."""
        cfg = self.cfg
        while True:
            await self._plan_landing(lead_s)
            self._set_state("landing", t0_s=self.core.t0_s, tf_s=self.core.tf_s,
                            attempt=len(self.core.go_around_reasons) + 1)
            if self.core.phase is Phase.ABORTED:
                raise FailsafeError(self.core.fault or "landing plan failed")
            # the core aborts itself when no contact is sensed within its bound (a loop fault here)
            try:
                await self._wait_for(lambda: self.core.phase in (Phase.CUT, Phase.GO_AROUND),
                                     cfg.mission.landing_duration_s + cfg.mission.touchdown_timeout_s
                                     + self.core.max_contact_wait_s() + 1.0, "touchdown", poll_s=0.01)
            except FailsafeError:
                self._handover_land = self.core.go_around_exhausted
                raise
            if self.core.phase is Phase.CUT:
                return
            n = len(self.core.go_around_reasons)
            reason = self.core.go_around_reasons[-1]
            climb = self.core.climb
            self.rec.log("/mission/event", self.clock.now_ns(),
                         {"event": "go_around", "reason": reason, "go_around": n,
                          "retries": cfg.goaround.retries,
                          "height_m": climb.h0_m if climb is not None else math.nan,
                          "climb_to_m": climb.h1_m if climb is not None else math.nan})
            log.warning("go-around %d of %d: %s", n, cfg.goaround.retries, reason)
            self._set_state("go_around", reason=reason, go_around=n)
            climb_s = (climb.t_end_s if climb is not None else 0.0) + 5.0
            await self._wait_for(lambda: self.core.phase is Phase.HOLD, climb_s,
                                 "the go-around climb back to the start height")
            self._set_state("settle", seconds=cfg.mission.settle_s, after_go_around=n)
            await self._watch(max(0.0, cfg.mission.settle_s - lead_s))

    async def _plan_landing(self, lead_s: float) -> None:
        """Plan the landing off the control tick and install it at t0.

        ``plan`` snapshots the filters for t0 = now + lead_s; the solve (tens of ms in lateral mode)
        runs in the plan worker process (or a thread, ``mission.plan_worker``) in real time, so no
        tick waits for it, and in the calling task in lockstep (simulated time stands still
        meanwhile). ``land`` installs the plan just after the first tick at or after t0. A solve
        that finishes after t0 is re-requested with a lead that covers the solve it just measured
        (:func:`next_plan_lead`); a plan is never installed late (its reference would already be
        descending from a state the vehicle left): after three late solves the landing is aborted.
        """
        period_s = self.cfg.loop.period_ns * 1e-9
        for attempt in range(1, PLAN_ATTEMPTS + 1):
            await self._command_after_tick("plan", lead_s=lead_s)
            if self.core.phase is Phase.ABORTED:
                raise FailsafeError(self.core.fault or "landing plan failed")
            req = self.core.plan_request
            t0_ns = int(round(req.t0_s * 1e9))
            start_ns = self.clock.now_ns()
            try:
                await self._solve_plan(req)
            except (ValueError, ArithmeticError):
                pass    # "land" solves again and reports the failure as a core fault
            solve_s = (self.clock.now_ns() - start_ns) * 1e-9
            late_s = (self.clock.now_ns() - t0_ns) * 1e-9
            if late_s <= period_s:
                break
            self.rec.log("/mission/event", self.clock.now_ns(),
                         {"event": "plan_late", "late_s": late_s, "solve_s": solve_s, "attempt": attempt})
            nxt = next_plan_lead(lead_s, solve_s, attempt, self.cfg.mission.max_plan_lead_s)
            if nxt is None:
                raise FailsafeError(f"landing plan late: ready {late_s * 1e3:.0f} ms after its t0 in "
                                    f"{attempt} attempts (last solve {solve_s:.2f} s; is the CPU "
                                    f"overloaded?)")
            log.warning("landing plan ready %.0f ms after its t0 (solve %.0f ms, attempt %d): "
                        "re-planning with %.0f ms of lead", late_s * 1e3, solve_s * 1e3, attempt, nxt * 1e3)
            lead_s = nxt
        self._raise_if_failed()
        while self.clock.now_ns() < t0_ns:
            self._raise_if_failed()
            await self.clock.sleep_until(t0_ns)
        await self._command_after_tick("land")

    async def _solve_plan(self, req: Any) -> None:
        """Solve the pending plan where ``mission.plan_worker`` says (inline in lockstep)."""
        how = self.cfg.mission.plan_worker if getattr(self.clock, "realtime", False) else "inline"
        if how == "process" and self._planner is not None:
            try:
                lp = await self._planner.solve(req)
            except PlanWorkerError as exc:
                log.warning("%s: solving the landing plan in this process", exc)
                self.rec.log("/mission/event", self.clock.now_ns(), {"event": "plan_worker_failed",
                                                                     "reason": str(exc)})
                await self._planner.close()
                self._planner = None
                await _in_thread(self.core.compute_plan)
                return
            self.core.set_plan(req, lp)
        elif how in ("process", "thread"):
            await _in_thread(self.core.compute_plan)
        else:
            self.core.compute_plan()

    async def _wait_disarm(self) -> None:
        """Wait for PX4's land detector + COM_DISARM_LAND; disarm explicitly if it does not come."""
        deadline = self.clock.now_ns() + int(self.cfg.mission.disarm_timeout_s * 1e9)
        while self.clock.now_ns() < deadline:
            st = self.link.status
            if st is not None and not st.armed:
                return
            if self.stop.is_set():
                # on the ground there is nothing to hand over: stop, PX4's land detector disarms
                raise FailsafeError("user abort (Ctrl-C) after touchdown: disarm left to PX4's land detector")
            self._raise_if_failed()          # loop fault, link loss (no HEARTBEAT)
            await self._sleep(0.05)
        log.warning("no auto-disarm after %.1f s: disarming explicitly", self.cfg.mission.disarm_timeout_s)
        self._set_state("explicit_disarm")
        await self.link.disarm(force=False)
        await self._wait_for(lambda: self.link.status is not None and not self.link.status.armed,
                             2.0, "disarm in HEARTBEAT")

    async def _watch(self, seconds: float) -> None:
        """Sleep ``seconds`` of mission time while checking mode and failsafes every 20 ms."""
        end = self.clock.now_ns() + int(seconds * 1e9)
        while self.clock.now_ns() < end:
            self._raise_if_failed()
            await self._sleep(0.02)

    def _verify_hover(self) -> None:
        st = self.link.status
        est = self.core.estimator.estimate()
        m = self.cfg.mission
        if st is None or not st.armed:
            raise FailsafeError("takeover refused: vehicle is not armed")
        if st.landed_state not in (MAV_LANDED_STATE_IN_AIR, 0):
            raise FailsafeError(f"takeover refused: vehicle not in air (landed_state {st.landed_state})")
        if est is None:
            raise FailsafeError("takeover refused: no estimate")
        if not (m.min_start_height_m <= est.height_m <= m.max_start_height_m):
            raise FailsafeError(f"takeover refused: height {est.height_m:.2f} m outside "
                                f"[{m.min_start_height_m}, {m.max_start_height_m}] m")
        tilt = math.degrees(math.hypot(est.roll_rad, est.pitch_rad))
        if tilt > m.max_start_tilt_deg:
            raise FailsafeError(f"takeover refused: tilt {tilt:.1f}° > {m.max_start_tilt_deg}°")

    async def _take_off(self) -> None:
        """Full mission from the ground with PX4's own modes: arm, AUTO_TAKEOFF, Hold, then
        DO_REPOSITION above the landing point (``mission.landing_point_ne_m``, PX4 local NED)."""
        m = self.cfg.mission
        st = self.link.status
        if st is not None and st.armed:
            raise FailsafeError("refusing to take off: vehicle already armed")
        await self._wait_for(lambda: self._gpi is not None, 5.0, "GLOBAL_POSITION_INT")
        await self._arm_for_takeoff()
        self._set_state("takeoff", height_m=m.takeoff_height_m)
        alt_amsl = self._gpi["alt"] / 1000.0 + m.takeoff_height_m
        nan = float("nan")
        await self.link.command_long(22, nan, nan, nan, nan, nan, nan, alt_amsl)   # MAV_CMD_NAV_TAKEOFF
        # PX4 is in Hold before the take-off already, and reports landed_state TAKEOFF while it climbs:
        # the take-off is over once it was seen running and PX4 is back in Hold, in the air
        seen = {"takeoff": False}

        def takeoff_done() -> bool:
            st = self.link.status
            if st is None:
                return False
            if (st.main_mode, st.sub_mode) == (PX4_MAIN_AUTO, PX4_AUTO_TAKEOFF) or \
                    st.landed_state == MAV_LANDED_STATE_TAKEOFF:
                seen["takeoff"] = True
            return (seen["takeoff"] and (st.main_mode, st.sub_mode) == (PX4_MAIN_AUTO, PX4_AUTO_LOITER)
                    and st.landed_state in (MAV_LANDED_STATE_IN_AIR, 0))
        await self._wait_for(takeoff_done, 30.0, "take-off to finish (PX4 switches to Hold, in air)")
        if m.landing_point_ne_m is not None:
            n_lp, e_lp = m.landing_point_ne_m
            pos = self.core.estimator.pos
            g = self._gpi
            assert pos is not None and g is not None
            lat0, lon0 = g["lat"] / 1e7, g["lon"] / 1e7
            dn, de = n_lp - pos.pos_ned_m[0], e_lp - pos.pos_ned_m[1]
            lat = lat0 + math.degrees(dn / 6378137.0)
            lon = lon0 + math.degrees(de / (6378137.0 * math.cos(math.radians(lat0))))
            self._set_state("reposition", north_m=n_lp, east_m=e_lp)
            # MAV_CMD_DO_REPOSITION: speed default, flag 1 = change mode, yaw unchanged, altitude kept
            await self.link.command_long(192, -1.0, 1.0, 0.0, nan, lat, lon, nan)

            def above_point() -> bool:
                p = self.core.estimator.pos
                return (p is not None and math.hypot(p.pos_ned_m[0] - n_lp, p.pos_ned_m[1] - e_lp)
                        < m.reposition_tolerance_m and math.hypot(*p.vel_ned_m_s) < 0.1)
            await self._wait_for(above_point, 30.0, "the vehicle above the landing point")
        self._set_state("hover_before_takeover")
        await self._sleep(2.0)
        await self._wait_for(lambda: self.core.estimator.ready(), 5.0, "an estimate above the slope")

    async def _arm_for_takeoff(self) -> None:
        """Arm from a mode that can arm, retrying while PX4's preflight checks refuse.

        After a landing in OFFBOARD PX4 disarms and stays in OFFBOARD, where it refuses to arm:
        Hold (AUTO.LOITER) is selected first. Right after boot PX4 refuses for a few seconds
        until its heading estimate is valid: the arm command is repeated for ``ARM_RETRY_S``.
        """
        st = self.link.status
        if st is not None and st.main_mode == PX4_MAIN_OFFBOARD:
            self._set_state("select_hold", note="PX4 does not arm in OFFBOARD")
            await self.link.set_px4_mode(PX4_MAIN_AUTO, PX4_AUTO_LOITER)
            await self._wait_for(lambda: self.link.status is not None
                                 and self.link.status.main_mode != PX4_MAIN_OFFBOARD, 3.0,
                                 "Hold in HEARTBEAT before arming")
        self._set_state("arming")
        deadline = self.clock.now_ns() + int(ARM_RETRY_S * 1e9)
        while True:
            try:
                await self.link.arm()
                break
            except CommandRejected as exc:
                if self.clock.now_ns() >= deadline:
                    raise
                log.warning("arming refused (MAV_RESULT %s): retrying", exc.result)
                self._raise_if_failed()
                await self._sleep(1.0)
        await self._wait_for(lambda: self.link.status is not None and self.link.status.armed, 2.0, "armed")

    async def _hand_over(self, reason: str) -> None:
        """Give the vehicle to PX4 (Hold, or Land) if it is in the air and we are flying it.

        Never overrides somebody else: if the HEARTBEAT shows a mode other than OFFBOARD (PX4's own
        failsafe, or a pilot), or the vehicle is on the ground, nothing is sent. The mode request
        is re-sent at most 3 times, each after re-reading the HEARTBEAT.
        """
        self._command("abort", reason=reason)
        await self._stop_loop()
        if self.state in ("touchdown", "disarmed"):
            return
        sub = PX4_AUTO_LAND if self.cfg.failsafe.abort_action == "land" or self._handover_land else PX4_AUTO_LOITER
        for attempt in range(3):
            st = self.link.status
            if st is None or not st.armed:
                return
            if st.main_mode != PX4_MAIN_OFFBOARD:
                self._set_state("px4_in_control", custom_mode=st.custom_mode)
                return
            if st.landed_state == MAV_LANDED_STATE_ON_GROUND:
                self._set_state("on_ground_armed", note="left to PX4's land detector")
                return
            try:
                await self.link.command_long(176, 1.0, float(PX4_MAIN_AUTO), float(sub),
                                             timeout_s=1.0, retries=0)
                self._set_state("handed_to_px4", mode="land" if sub == PX4_AUTO_LAND else "hold")
                return
            except CommandRejected as exc:
                log.error("PX4 refused the hand-over (MAV_RESULT %s)", exc.result)
            except LinkError as exc:
                log.error("hand-over attempt %d: %s", attempt + 1, exc)
        log.error("could not hand over to PX4; PX4's offboard-loss failsafe acts (COM_OF_LOSS_T)")
        self._set_state("handover_failed")

    async def _stop_loop(self) -> None:
        t = self._loop_task
        if t is not None and not t.done():
            t.cancel()
            try:
                await t
            except asyncio.CancelledError:
                pass
