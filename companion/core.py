"""The flight core: estimator + controller + per-tick safety checks, with no I/O and no clock.

Everything that changes its state is one of three calls — :meth:`FlightCore.on_sample`,
:meth:`FlightCore.command`, :meth:`FlightCore.tick` — each given the time it happens at. The
recorder logs every call, so ``companion replay`` re-drives a fresh core with the same calls and
gets the same setpoints (bit-identical in lockstep runs).

Touchdown: the thrust is cut only once the contact detector (:mod:`companion.touchdown`) senses the
ground. From the planned touchdown on (tf and the touchdown height reached, or tf +
``mission.touchdown_timeout_s``) the vehicle keeps sinking at the plan's final sink rate (within
``touchdown.min_sink_m_s .. max_sink_m_s``) through the controller's own height loop, its height
reference moving down with that rate; no contact within :func:`~companion.touchdown.no_contact_bound_s`
aborts (the mission hands the vehicle to PX4), never a cut in the air.
"""

from __future__ import annotations

import collections
import dataclasses
import enum
import functools
import math
from dataclasses import dataclass
from typing import Any

import logging

import numpy as np

from companion.config import AppConfig
from companion import goaround as ga
from companion import touchdown as td
from companion.estimation.estimator import Estimator, EstimatorConfig, slope_normal_ned
from companion.estimation.latency import DelayFit, LatencyTracker, rate_delay_from_fit
from companion.link.base import Sample
from companion.types import AttitudeSample, ImuSample, LocalPositionSample, RateThrustSetpoint, StateEstimate

log = logging.getLogger(__name__)


#: the plan's final sink rate is the mean slope of its height reference over this long before tf
PLAN_SINK_WINDOW_S = 0.1
#: low-pass time constant of the hover thrust measured during the landing (evidence (a) of touchdown)
HOVER_TAU_S = 0.2


class Phase(enum.Enum):
    IDLE = "idle"            # no estimate yet: sends nothing
    HOLD = "hold"            # hover at the takeover point (pre-stream, settle, RC warm-up)
    LANDING = "landing"      # LQT+RC over [t0, tf]
    CUT = "cut"              # touchdown: thrust ramped down to cut_thrust, zero rates
    GO_AROUND = "go_around"  # landing given up before the commit point: climbing back to the start height
    ABORTED = "aborted"      # a failsafe fired: the mission hands the vehicle to PX4


@dataclass
class TickResult:
    """What one tick produced (read-only by convention; not frozen: built every tick, see Diagnostics)."""

    setpoint: RateThrustSetpoint | None
    phase: Phase
    estimate: StateEstimate | None
    raw_diag: Any = None          # the controller's Diagnostics (or a small dict)
    fault: str | None = None
    touchdown: dict[str, float] | None = None   # the contact detector's decision, once armed
    latency: dict[str, float] | None = None     # the online delay fit, on the ticks one is made

    @functools.cached_property
    def diag(self) -> dict[str, float]:
        """Flat name -> number view of every controller internal and the touchdown detector's
        decision (built only when asked)."""
        d = _diag_dict(self.raw_diag) if self.raw_diag is not None else {}
        if self.touchdown:
            d = {**d, **self.touchdown}
        return d


class FlightCore:
    """Owns the estimator and controller; ``tick`` is the whole control step."""

    def __init__(self, cfg: AppConfig, rc_enabled: bool = True) -> None:
        from companion.controller.pipeline import Controller  # noqa: PLC0415 (heavy import)
        from companion.controller.reference import GearGeometry, Slope
        self.cfg = cfg
        est_cfg = EstimatorConfig(**{**_fields(cfg.estimator),
                                     "slope_roll_rad": math.radians(cfg.slope.roll_deg),
                                     "slope_pitch_rad": math.radians(cfg.slope.pitch_deg)})
        self.estimator = Estimator(est_cfg)
        ccfg = cfg.controller if cfg.controller.rc_enabled == rc_enabled else dataclasses.replace(
            cfg.controller, rc_enabled=rc_enabled)
        self.controller = Controller(
            ccfg, Slope(math.radians(cfg.slope.roll_deg), math.radians(cfg.slope.pitch_deg), 0.0),
            GearGeometry.symmetric(cfg.gear.radius_m, cfg.gear.height_m, layout=cfg.gear.layout))
        self.controller_rc_enabled = rc_enabled
        self.phase = Phase.IDLE
        self.t0_s: float | None = None
        self.tf_s: float | None = None
        self.cut_start_s: float | None = None
        self.cut_from_thrust = 0.0
        self.cut_hold_s = cfg.mission.touchdown_hold_s
        # touchdown: detector memory, the sink hold from the planned touchdown on, measured hover
        self.td_state = td.TouchdownState()
        self.td_diag: dict[str, float] | None = None
        self.sink_start_s: float | None = None
        self.sink_h0_m = 0.0
        self.sink_m_s = 0.0
        self.sink_bound_s = math.inf
        self.sink_by_timeout = False
        self._plan_sink = math.nan
        self._prev_ref: tuple[float, float] | None = None
        self.hover_thrust_meas: float | None = None
        # the fast paths' cues measured in the settle hover, and the thresholds they give
        self.td_noise = td.NoiseStats()
        self.td_fast: td.FastThresholds | None = None
        self._td_fast_n = -1
        lag_ticks = 1 + int(cfg.touchdown.thrust_lag_s * 1e9 / cfg.loop.period_ns)
        self._thrust_hist: collections.deque[float] = collections.deque(maxlen=lag_ticks)
        support_ticks = max(1, int(round(cfg.touchdown.support_window_s * 1e9 / cfg.loop.period_ns)))
        self._acc_hist: collections.deque[float] = collections.deque(maxlen=support_ticks)
        self.last_att_rx_ns: int | None = None
        self.last_setpoint: RateThrustSetpoint | None = None
        self.fault: str | None = None
        self.ticks = 0
        self._checked_est: StateEstimate | None = None
        self._checked_finite = False
        self.plan_request: Any = None      # pending "plan" (a PlanRequest) until "land"
        self.planned: tuple[Any, Any] | None = None   # (request, LandingPlan) once computed
        self.engaged = False               # "rewarm" seen: PX4 flies our setpoints (OFFBOARD)
        self._hold_ref: tuple[float, ...] | None = None   # last output reference while holding
        # online estimate of the rate path's delay (rate setpoint -> ATTITUDE rates), fed to the
        # controller's delay lines and plan lead when the landing is planned
        lc = cfg.controller.lateral
        tau = (lc.rate_tau_s[1] if cfg.controller.lateral_enabled and lc.rate_tau_s is not None
               else cfg.controller.vehicle.rate_tau_s[0])
        self.rate_delay_s = lc.rate_delay_s if cfg.controller.lateral_enabled and lc.rate_tau_s is not None else 0.0
        self.latency_tracker = LatencyTracker(cfg.latency, cfg.loop.period_ns * 1e-9, tau)
        self.latency_estimate_s: float | None = None   # link latency the latest accepted fit stands for
        self.latency_used_s: float | None = None       # the one the landing flies with (set at "plan")
        # go-around (companion.goaround): how many the landing may still fly, why each was flown
        self.go_arounds_left = cfg.goaround.retries
        self.go_around_reasons: list[str] = []
        self.go_around_exhausted = False   # a go-around was needed with none left: the fault says why
        self.commit: ga.CommitPoint | None = None   # planned commit point of the landing in force
        self.committed = False
        self.climb: ga.ClimbProfile | None = None    # the go-around's height reference while climbing
        self.start_height_m: float | None = None     # height the first landing started from
        self._range_rejects0 = 0
        self._plan_problem: str | None = None
        self.commit_state: dict[str, float] | None = None   # the approach at its commit point (diagnostics)
        self._slope_n = slope_normal_ned(math.radians(cfg.slope.roll_deg), math.radians(cfg.slope.pitch_deg))
        self._slope_tilt = math.acos(max(-1.0, min(1.0, -self._slope_n[2])))
        # slope survey (issue 18): pattern start (controller time) and the landing point it circles
        self.survey_t0_s: float | None = None
        self._survey_lp: tuple[float, float] | None = None
        self._prepared_slope: tuple[tuple[float, float], Any] | None = None

    # ------------------------------------------------------------------ inputs
    def on_sample(self, sample: Sample, t_ns: int) -> None:
        if self.estimator.update(sample):
            if isinstance(sample, AttitudeSample):
                self.last_att_rx_ns = t_ns
            elif self.phase is Phase.HOLD and self.engaged:
                self._measure_noise(sample)

    def command(self, name: str, t_ns: int, **args: Any) -> None:
        """Mission commands: ``hold`` (start holding here), ``rewarm`` (OFFBOARD engaged: restart
        the filters from the current estimate), ``plan`` (snapshot for a landing at
        ``t0 = now + lead_s``), ``land`` (install that plan; without a ``plan`` before: plan with
        t0 = now), ``abort``; the slope survey's ``survey`` (fly ``[survey]``'s pattern from now,
        the plane offset frozen) and ``set_slope`` (``roll_rad``, ``pitch_rad``, ``offset_m``: estimator
        and controller use this plane from now on; ends the survey)."""
        t_s = t_ns * 1e-9
        if name == "hold":
            est = self.estimator.estimate()
            if est is None:
                raise RuntimeError("hold requested before the first estimate")
            if self.estimator.landing_point_ne is None:
                lp = args.get("landing_point_ne")
                self.estimator.landing_point_ne = (tuple(lp) if lp is not None else
                                                   (est.pos_ned_m[0], est.pos_ned_m[1]))
            self.phase = Phase.HOLD
        elif name == "plan":
            # snapshot the filters now for a landing that starts lead_s later; the solve runs in
            # compute_plan (or the mission's plan worker), "land" installs it at a tick boundary
            self._apply_latency()
            self._request_plan(name, t_s + float(args.get("lead_s", 0.0)))
        elif name == "land":
            # no "plan" before (older logs, direct use): plan from here, t0 = now
            if self.plan_request is None and not self._request_plan(name, t_s):
                return
            try:
                plan = self.compute_plan()
            except (ValueError, ArithmeticError) as exc:   # PlanError is a ValueError
                self._plan_failed(exc)
                return
            finally:
                self.plan_request = None
                self.planned = None
            self.controller.install_plan(plan)
            self.t0_s = float(plan.t0_s)
            self.tf_s = float(plan.tf_s)
            self.phase = Phase.LANDING
            if self.cfg.goaround.enabled and hasattr(plan, "reference") and hasattr(self.controller, "retarget_height"):
                self._arm_go_around(plan)   # (a stand-in controller without plans' references: no go-around)
        elif name == "rewarm":
            # once PX4 is in OFFBOARD our setpoints drive the vehicle: restart the observer and
            # RC from the current estimate (before, they compared the plant with ignored inputs)
            # and, if PX4's own mode flew the vehicle off the pre-stream hold beyond the tracking
            # limits (after a take-off it may still climb by tens of cm), hold where it is now
            est = self.estimator.estimate()
            if est is not None and est.valid and est.is_finite() and hasattr(self.controller, "rewarm"):
                self.controller.rewarm(est)
                if (self.phase is Phase.HOLD and self.controller.current_plan is None
                        and self._hold_ref is not None and self._tracking_fault(est, self._hold_ref) is not None):
                    self.controller.hold(est, t_s=t_s)
            self.engaged = True
        elif name == "survey":
            self._start_survey(t_s)
        elif name == "set_slope":
            off = args.get("offset_m")
            self._set_slope(float(args["roll_rad"]), float(args["pitch_rad"]), None if off is None else float(off),
                            t_s)
        elif name == "abort":
            self.fault = self.fault or str(args.get("reason", "abort"))
            self.phase = Phase.ABORTED
        else:
            raise ValueError(f"unknown core command {name!r}")

    # ------------------------------------------------------------- slope survey
    def _start_survey(self, t_s: float) -> None:
        """Start the survey pattern: the hold point moves along :func:`pattern_offset_ne` from the
        landing point (lateral mode; otherwise the vehicle just holds), and the plane offset is
        frozen so the height stays relative to the prior plane while the ground under it changes."""
        e = self.estimator
        if e.landing_point_ne is None:
            raise RuntimeError("survey requested before hold")
        self._survey_lp = (float(e.landing_point_ne[0]), float(e.landing_point_ne[1]))
        self.survey_t0_s = t_s if self.cfg.controller.lateral_enabled else None
        if e.plane_c is not None and e.pos is not None:
            e.plane_c, e.plane_c_rate = e.plane_at(e.pos.t_boot_s), 0.0
        e.freeze_plane = True

    def _survey_move(self, t_s: float) -> None:
        from companion.estimation.survey import pattern_offset_ne
        assert self.survey_t0_s is not None and self._survey_lp is not None
        t = t_s - self.survey_t0_s
        dn, de = pattern_offset_ne(t, self.cfg.survey)
        lp = self._survey_lp
        self.estimator.landing_point_ne = (lp[0] + dn, lp[1] + de)
        if t >= self.cfg.survey.duration_s:
            self.estimator.landing_point_ne = lp
            self.survey_t0_s = None

    def prepare_slope(self, roll_rad: float, pitch_rad: float) -> Any:
        """Build the controller for a slope (heavy: ~0.3 s; writes nothing the tick reads, so a
        worker thread may run it); ``set_slope`` with the same angles installs it."""
        ctrl = self._build_controller(roll_rad, pitch_rad)
        self._prepared_slope = ((roll_rad, pitch_rad), ctrl)
        return ctrl

    def _build_controller(self, roll_rad: float, pitch_rad: float) -> Any:
        from companion.controller.pipeline import Controller  # noqa: PLC0415 (heavy import)
        from companion.controller.reference import GearGeometry, Slope
        cfg = self.cfg
        old = self.controller
        return Controller(old.config, Slope(roll_rad, pitch_rad, 0.0),
                          GearGeometry.symmetric(cfg.gear.radius_m, cfg.gear.height_m, layout=cfg.gear.layout))

    def _set_slope(self, roll_rad: float, pitch_rad: float, offset_m: float | None, t_s: float) -> None:
        """Estimator and controller on a new slope (the survey's estimate); the controller is a new
        one with the latency in force, continuing from the old one's filters (RC disturbance
        estimates included), holding here."""
        prep = self._prepared_slope
        self._prepared_slope = None
        ctrl = prep[1] if prep is not None and prep[0] == (roll_rad, pitch_rad) else \
            self._build_controller(roll_rad, pitch_rad)
        old = self.controller
        if hasattr(ctrl, "set_latency") and old.latency_s != ctrl.latency_s:
            ctrl.set_latency(old.latency_s)
        ctrl.rc_enabled = old.rc_enabled
        if self._survey_lp is not None:
            self.estimator.landing_point_ne = self._survey_lp
        self.survey_t0_s = None
        self.estimator.freeze_plane = False
        self.estimator.set_slope(roll_rad, pitch_rad, offset_m)
        if hasattr(self, "_slope_n"):      # the go-around's climb and levelling geometry
            self._slope_n = slope_normal_ned(roll_rad, pitch_rad)
            self._slope_tilt = math.acos(max(-1.0, min(1.0, -self._slope_n[2])))
        est = self.estimator.estimate()
        if est is not None and est.valid and est.is_finite() and hasattr(ctrl, "adopt_filters"):
            ctrl.adopt_filters(old, est, t_s)
        self.controller = ctrl
        self._hold_ref = None
        self.latency_tracker.reset()

    def _apply_latency(self) -> None:
        """Freeze the online latency estimate for the landing about to be planned: the controller's
        delay lines switch to it now (during the hover, before t0) and the plan leads by it.

        Only here: the taps of the RC and observer delay lines are part of their loops, and a jump
        of the modelled delay is a step disturbance of the RC's estimate; during the settle hover
        it is small (the inputs barely change over a few ticks) and the RC has until t0
        (``mission.plan_lead_s``) to absorb it, while during the landing the plan's feed-forward
        lead must stay what its sweep assumed. Within ``latency.deadband_s`` of the configured
        latency (the fit's spread) the configured one is kept, so a vehicle the configuration
        describes flies exactly as configured.
        """
        if not hasattr(self.controller, "set_latency"):
            return
        est = self.latency_estimate_s
        if (self.cfg.latency.enabled and est is not None
                and abs(est - self.cfg.controller.latency_s) > self.cfg.latency.deadband_s):
            self.controller.set_latency(est)
        self.latency_used_s = self.controller.latency_s

    def _track_latency(self, sp: RateThrustSetpoint, est: StateEstimate) -> dict[str, float] | None:
        """Feed one tick to the delay fit while PX4 flies our setpoints (hold and landing); the
        window restarts after a gap."""
        tr = self.latency_tracker
        if not (self.engaged and self.phase in (Phase.HOLD, Phase.LANDING) and est.valid):
            tr.reset()
            return None
        r = est.rates_frd_rad_s
        fit = tr.push((sp.roll_rate_rad_s, sp.pitch_rate_rad_s), (r[0], r[1]))
        if fit is None:
            return None
        ok = tr.accepts(fit)
        if ok:
            self.latency_estimate_s = rate_delay_from_fit(fit.delay_s - self.cfg.latency.fit_offset_s, self.rate_delay_s)
            if (self.phase is Phase.HOLD and self.controller.current_plan is None
                    and self.plan_request is None):   # not between a plan's snapshot and its install
                self._apply_latency()
        return latency_diag(fit, ok, self.rate_delay_s, self.latency_estimate_s,
                            getattr(self.controller, "latency_s", self.cfg.controller.latency_s))

    def _request_plan(self, what: str, t0_s: float) -> bool:
        """Snapshot the filters for a landing at ``t0_s`` (False: the plan failed, core aborted)."""
        est = self.estimator.estimate()
        if est is None:
            raise RuntimeError(f"{what} requested before the first estimate")
        self.planned = None
        try:
            self.plan_request = self.controller.plan_request(est, t0_s)
        except (ValueError, ArithmeticError) as exc:
            self.plan_request = None
            self._plan_failed(exc)
            return False
        return True

    def compute_plan(self) -> Any:
        """Solve the pending ``plan`` request (heavy, writes nothing the tick reads: a worker thread
        may run it while the loop ticks). Idempotent; ``land`` calls it if nobody did."""
        req = self.plan_request
        if req is None:
            raise RuntimeError("no plan requested")
        planned = self.planned
        if planned is None or planned[0] is not req:
            planned = (req, self.controller.compute_plan(req))
            self.planned = planned
        return planned[1]

    def set_plan(self, req: Any, plan: Any) -> None:
        """Hand in a plan solved elsewhere (the plan worker) for the pending request ``req``."""
        if req is self.plan_request:
            self.planned = (req, plan)

    def _plan_failed(self, exc: BaseException) -> None:
        self.fault = f"landing plan failed: {exc}"
        self.phase = Phase.ABORTED

    # -------------------------------------------------------------------- tick
    def tick(self, t_ns: int) -> TickResult:
        self.ticks += 1
        t_s = t_ns * 1e-9
        if self.survey_t0_s is not None:
            self._survey_move(t_s)
        est = self.estimator.estimate()
        if self.phase in (Phase.IDLE, Phase.ABORTED) or est is None:
            return TickResult(None, self.phase, est, None, self.fault)
        fault = self._check(est, t_ns)
        if fault is not None and self.phase in (Phase.HOLD, Phase.LANDING, Phase.GO_AROUND):
            self.fault = fault
            self.phase = Phase.ABORTED
            return TickResult(None, self.phase, est, None, fault)
        if self.phase == Phase.LANDING and self.tf_s is not None:
            fault = self._touchdown(est, t_s)
            if fault is not None:
                self.fault = fault
                self.phase = Phase.ABORTED
                return TickResult(None, self.phase, est, None, fault, self.td_diag)
        if self.phase == Phase.CUT:
            assert self.cut_start_s is not None
            hold = self.cut_hold_s
            a = 1.0 if hold <= 0 else min(1.0, (t_s - self.cut_start_s) / hold)
            thrust = (1 - a) * self.cut_from_thrust + a * self.cfg.mission.cut_thrust
            sp = RateThrustSetpoint(0.0, 0.0, 0.0, min(thrust, self.cut_from_thrust) if a < 1 else
                                    self.cfg.mission.cut_thrust)
            self.last_setpoint = sp
            return TickResult(sp, self.phase, est, {"cut_fraction": a}, None, self.td_diag)
        if self.phase is Phase.GO_AROUND:
            self._climb_step(est, t_s)
        sp, diag = self.controller.step(est, t_s)
        est_c = est
        if self.sink_start_s is not None:
            sp, est_c = self._sink_hold(est, t_s, sp)
        if not sp.is_finite():
            self.fault = "controller produced a non-finite setpoint"
            self.phase = Phase.ABORTED
            return TickResult(None, self.phase, est, None, self.fault)
        self.last_setpoint = sp
        lat_diag = self._track_latency(sp, est) if self.cfg.latency.enabled else None
        self._thrust_hist.append(sp.thrust_norm)
        if self.phase == Phase.LANDING and self.sink_start_s is None and not (
                self.td_diag and self.td_diag.get("td_stopped")):
            self._measure_hover(est)
        if (self.phase == Phase.LANDING and self.tf_s is not None
              and t_s < self.tf_s - 2e-9 * self.cfg.loop.period_ns):   # the last ticks jump to the end value
            self._track_plan_sink(t_s, diag.y_ref[0])
        if self.phase is Phase.HOLD:
            self._hold_ref = diag.y_ref
        if self.phase is Phase.LANDING or self.phase is Phase.GO_AROUND or (self.phase is Phase.HOLD and self.engaged):
            # also while hovering before t0: a hover that is already diving must not start a landing;
            # not before OFFBOARD, while PX4's mode flies the vehicle away from the pre-stream hold
            # climbing out: the height only (the attitude that made it go around is being levelled)
            err = self._tracking_fault(est_c, diag.y_ref, height_only=self.phase is Phase.GO_AROUND)
            if self.phase is Phase.LANDING and self.commit is not None and not self.committed:
                # before the commit point a landing going wrong goes around instead (companion.goaround)
                reason = self._go_around_reason(est, t_s, diag.y_ref, err)
                if reason is not None:
                    err = self._go_around(est, t_s, reason)
                    if err is None:
                        return TickResult(sp, self.phase, est, diag, None, self.td_diag, lat_diag)
            if err is not None:
                self.fault = err
                self.phase = Phase.ABORTED
                return TickResult(None, self.phase, est, diag, err, self.td_diag, lat_diag)
        return TickResult(sp, self.phase, est, diag, None, self.td_diag, lat_diag)

    # --------------------------------------------------------------- go-around
    def _climb_accel(self) -> float:
        """Acceleration the go-around's climb reference asks for, m/s^2 (<= 0: no climb possible):
        ``climb_accel_fraction`` of the collective headroom at the slope attitude's tilt, about the
        hover thrust the height RC measured (else the configured one)."""
        hover = self.controller.current_plan.hover_eff if (
            self.controller.current_plan is not None and self.controller.current_plan.hover_eff) else None
        hover = hover or self.cfg.controller.vehicle.hover_thrust_norm
        a_up = ga.climb_accel_m_s2(self.cfg.controller.limits.thrust_max_norm, hover, self._slope_tilt)
        return self.cfg.goaround.climb_accel_fraction * a_up

    def _arm_go_around(self, plan: Any) -> None:
        """At the landing's install: its planned commit point (from the height reference, every
        10 ms), the approach's baselines, and the start height the first landing began at."""
        g = self.cfg.goaround
        if self.start_height_m is None:
            self.start_height_m = float(plan.reference.y0[0])
        lag = (self.cfg.touchdown.thrust_lag_s + self.cfg.loop.period_ns * 1e-9
               + max(0.0, (self.latency_used_s or 0.0) - self.cfg.controller.latency_s))
        accel = self._climb_accel()
        ts = np.arange(plan.t0_s, plan.tf_s + 1e-9, 0.01)
        h, dh, _ = plan.reference.segments[0].evaluate(ts)
        drop = self.cfg.gear.radius_m * math.sin(self._slope_tilt)
        self.commit = ga.commit_point(ts.tolist(), np.ravel(h).tolist(), (-np.ravel(dh)).tolist(),
                                      self.controller.touchdown_height_m, lag, accel, drop, g.clearance_margin_m)
        self.committed = accel <= 0.0
        e = self.estimator.rejected
        self._range_rejects0 = e["range_invalid"] + e["range_out_of_limits"]
        lp = plan.lateral_plan
        self._plan_problem = (f"plan infeasible: the lateral plan exceeds the rotor limits (peak "
                              f"{lp.peak_accel_rad_s2:.1f} rad/s^2)"
                              if g.on_rotor_limit_plan and lp is not None and not lp.feasible else None)

    def _go_around_reason(self, est: StateEstimate, t_s: float, y_ref: tuple[float, ...],
                          tracking: str | None) -> str | None:
        """Per tick before the commit point: why to go around now (None: carry on). Latches the
        commit once the planned commit time or the live commit height is reached."""
        c = self.commit
        assert c is not None
        above = est.height_m - self.controller.touchdown_height_m
        committing = t_s >= c.t_s or above <= ga.commit_height_m(
            -est.vz_up_m_s, c.lag_s, c.accel_m_s2, c.levelling_drop_m, self.cfg.goaround.clearance_margin_m)
        e = self.estimator
        newest = max(e.att.t_boot_s, e.pos.t_boot_s, e.rng.t_boot_s) if e.rng is not None else math.nan
        range_age = newest - max(e.rng.t_boot_s, e.range_below_min_t) if e.rng is not None else math.inf
        rej = e.rejected["range_invalid"] + e.rejected["range_out_of_limits"] - self._range_rejects0
        x = ga.Approach(tracking or self._plan_problem, range_age, rej, committing)
        if committing:
            att, vn, vt, lp = self._predict_touchdown(est, t_s, y_ref)
            x = ga.Approach(x.tracking_fault, range_age, rej, True, vn, vt, lp)
            self.commit_state = {"t_s": t_s, "t_to_tf_s": (self.tf_s or t_s) - t_s, "above_td_m": above,
                                 "sink_m_s": -est.vz_up_m_s, "attitude_error_rad": att, "normal_speed_m_s": vn,
                                 "tangential_speed_m_s": x.tangential_speed_m_s,
                                 "landing_point_error_m": x.landing_point_error_m}
        reason = ga.assess(self.cfg.goaround, x)
        if reason is None and committing:
            self.committed = True
        return reason

    def _predict_touchdown(self, est: StateEstimate, t_s: float,
                           y_ref: tuple[float, ...]) -> tuple[float, float, float, float]:
        """The touchdown state predicted on the commit tick from how the plan is being tracked
        (cheap: the errors now, carried to ``tf`` undamped, which the closed loop only shrinks):
        attitude error (max roll / pitch tracking error; recorded, not judged: see
        :mod:`companion.goaround`), normal speed (the plan's final sink + the vertical speed error now, along the
        normal), speed along the slope and distance from the landing point (lateral mode: the
        planned values at tf + the axes' errors now; else the current horizontal ones)."""
        att = max(abs(est.roll_rad - y_ref[1]) if math.isfinite(y_ref[1]) else 0.0,
                  abs(est.pitch_rad - y_ref[2]) if math.isfinite(y_ref[2]) else 0.0)
        plan = self.controller.current_plan
        _h, dh, _ = plan.reference.segments[0].evaluate(t_s)
        cos_t = math.cos(self._slope_tilt)
        vn = (plan.reference.touchdown_sink_m_s + abs(est.vz_up_m_s - float(np.ravel(dh)[0]))) * cos_t
        lat = self.controller.lateral_tracking()
        if lat is not None:
            vt = math.hypot(*(v_tf + ev for _ep, ev, _p_tf, v_tf in lat.values()))
            lp = math.hypot(*(p_tf + ep for ep, _ev, p_tf, _v_tf in lat.values()))
        else:
            v = est.vel_ned_m_s
            vt = math.hypot(v[0], v[1]) / max(cos_t, 0.5)
            lp = math.hypot(est.pos_ned_m[0], est.pos_ned_m[1])
        return att, vn, vt, lp

    def _go_around(self, est: StateEstimate, t_s: float, reason: str) -> str | None:
        """Start the climb back to the start height (phase GO_AROUND; None), or, with no
        go-around left, the fault that aborts the landing (PX4 Land: ``go_around_exhausted``)."""
        if self.go_arounds_left <= 0:
            self.go_around_exhausted = True
            return f"{reason} (no go-around left after {len(self.go_around_reasons)})"
        self.go_arounds_left -= 1
        self.go_around_reasons.append(reason)
        g = self.cfg.goaround
        h1 = self.start_height_m if self.start_height_m is not None else est.height_m
        self.climb = ga.ClimbProfile.plan(t_s, est.height_m, est.vz_up_m_s, h1, self._climb_accel(),
                                          g.climb_speed_m_s)
        # level, over the landing point (lateral hold), at the climb reference's height
        self.controller.hold(est, level=True, t_s=t_s)
        self.controller.retarget_height(*self.climb.at(t_s))
        self.phase = Phase.GO_AROUND
        self.commit, self.committed = None, False
        self.td_state, self.td_diag = td.TouchdownState(), None
        self.sink_start_s, self.sink_by_timeout, self.sink_bound_s = None, False, math.inf
        self._plan_sink, self._prev_ref, self.hover_thrust_meas = math.nan, None, None
        return None

    def _climb_step(self, est: StateEstimate, t_s: float) -> None:
        """One climb tick: the hold's height target follows the climb profile; back in HOLD once
        the profile ended with the vehicle at the start height, at rest."""
        c = self.climb
        assert c is not None
        h, v = c.at(t_s)
        self.controller.retarget_height(h, v)
        if (c.done(t_s) and abs(est.height_m - c.h1_m) <= self.cfg.goaround.arrive_tolerance_m
                and abs(est.vz_up_m_s) < 0.1):
            self.climb = None
            self.phase = Phase.HOLD

    # --------------------------------------------------------------- touchdown
    def _touchdown(self, est: StateEstimate, t_s: float) -> str | None:
        """Planned touchdown -> sink hold; detector step; contact -> CUT; no contact in time -> fault."""
        m, tcfg = self.cfg.mission, self.cfg.touchdown
        assert self.tf_s is not None
        h_td = self.controller.touchdown_height_m
        above = est.height_m - h_td
        if self.sink_start_s is None and t_s >= self.tf_s:
            by_timeout = t_s >= self.tf_s + m.touchdown_timeout_s
            if above <= m.touchdown_detect_m or by_timeout:
                self.sink_start_s, self.sink_h0_m = t_s, est.height_m
                self.sink_m_s = td.sink_speed(tcfg, self._plan_sink)
                self.sink_bound_s = td.no_contact_bound_s(tcfg, self.sink_m_s,
                                                          self.cfg.controller.vehicle.mass_kg)
                self.sink_by_timeout = by_timeout
        fast = self._fast_thresholds()   # derived on the landing's first tick, well before touchdown
        armed = self.sink_start_s is not None or t_s >= self.tf_s or above <= tcfg.arm_height_m
        if not armed:
            return None
        x = self._touchdown_input(est, t_s)
        dec = td.step(tcfg, self.td_state, x, fast)
        self.td_state = dec.state
        sink = self.sink_start_s is not None
        self.td_diag = {**dec.diag(), **fast.diag(), "td_acc_up_m_s2": x.acc_up_m_s2, "td_thrust_ratio": x.thrust_ratio,
                        "td_range_rate_m_s": x.range_rate_m_s, "td_vz_up_m_s": x.vz_up_m_s, "td_impulse_m_s": x.impulse_m_s, "td_sink_hold": float(sink), "td_sink_m_s": self.sink_m_s,
                        "td_sink_elapsed_s": t_s - self.sink_start_s if sink else 0.0,
                        "td_bound_s": self.sink_bound_s}
        if dec.state.contact:
            # contact sensed: cut thrust so PX4's land detector fires (thrust <= MPC_MANTHR_MIN +
            # 0.01); quickly (a slow ramp lifts the vehicle off again: it bounces and slides)
            self.phase = Phase.CUT
            self.cut_start_s = t_s
            self.cut_hold_s = m.touchdown_timeout_hold_s if self.sink_by_timeout else m.touchdown_hold_s
            self.cut_from_thrust = self.last_setpoint.thrust_norm if self.last_setpoint else 0.0
            return None
        if sink and t_s - self.sink_start_s > self.sink_bound_s:
            assert self.sink_start_s is not None
            return (f"no touchdown contact sensed {t_s - self.sink_start_s:.2f} s after the planned "
                    f"touchdown (sinking {self.sink_m_s:.2f} m/s, bound {self.sink_bound_s:.2f} s): "
                    f"height estimate {est.height_m:.3f} m vs touchdown height {h_td:.3f} m")
        return None

    def _sink_hold(self, est: StateEstimate, t_s: float,
                   sp: RateThrustSetpoint) -> tuple[RateThrustSetpoint, StateEstimate]:
        """Thrust that holds a slow sink: PD on a height reference falling at ``sink_m_s`` from the
        planned touchdown, around the hover thrust as flown (the controller's rates kept). On the
        ground the falling reference pushes the thrust below hover: evidence (a) of the detector.
        Returns the setpoint and the estimate as the tracking check sees it (height relative to
        the sink reference, offset to the touchdown height the controller's reference ends at)."""
        assert self.sink_start_s is not None
        tcfg = self.cfg.touchdown
        dt = t_s - self.sink_start_s
        h_ref = self.sink_h0_m - self.sink_m_s * dt
        w = tcfg.sink_hold_bandwidth_rad_s
        acc = w * w * (h_ref - est.height_m) + 2.0 * w * (-self.sink_m_s - est.vz_up_m_s)
        tilt_cos = max(0.5, math.cos(est.roll_rad) * math.cos(est.pitch_rad))
        hover = self.hover_thrust_meas or self.cfg.controller.vehicle.hover_thrust_norm
        thrust = hover * (1.0 + acc / td.GRAVITY_M_S2) / tilt_cos
        thrust = min(1.0, max(self.cfg.mission.cut_thrust, thrust))
        sp = RateThrustSetpoint(sp.roll_rate_rad_s, sp.pitch_rate_rad_s, sp.yaw_rate_rad_s, thrust)
        est_c = dataclasses.replace(est, height_m=self.controller.touchdown_height_m + est.height_m - h_ref)
        return sp, est_c

    def _measure_noise(self, sample: Sample) -> None:
        """Settle hover (held, engaged): one IMU or position sample of the fast paths' cues."""
        e = self.estimator
        if isinstance(sample, ImuSample) and e.acc_up is not None:
            self.td_noise = td.add_acc(self.td_noise, sample.t_boot_s, e.acc_up)
        elif isinstance(sample, LocalPositionSample):
            w = self.cfg.touchdown.impulse_window_s
            self.td_noise = td.add_impulse(self.td_noise, sample.t_boot_s, e.velocity_impulse(w),
                                           e.velocity_impulse(w, lag=1))

    def _fast_thresholds(self) -> td.FastThresholds:
        """The fast paths' thresholds from the hover noise measured so far (derived once per new
        measurement: the hover's sums do not change during the landing)."""
        n = self.td_noise.n_acc + self.td_noise.n_imp
        if self.td_fast is None or n != self._td_fast_n:
            self.td_fast, self._td_fast_n = td.fast_thresholds(self.cfg.touchdown, self.td_noise), n
            f = self.td_fast
            log.info("touchdown fast paths: hard impact %.2f m/s^2 (hover accel sigma %.3f m/s^2, "
                     "mean %.3f, k %.2f), impulse %.3f m/s (hover sigma %.4f m/s, rho %.2f, k %.2f)",
                     f.hard_impact_m_s2, f.acc_sigma_m_s2, f.acc_mean_m_s2, f.k_acc, f.impulse_dv_m_s,
                     f.imp_sigma_m_s, f.imp_rho, f.k_imp)
        return self.td_fast

    def max_contact_wait_s(self) -> float:
        """Longest possible wait for contact after the planned touchdown (slowest sink)."""
        tcfg = self.cfg.touchdown
        return td.no_contact_bound_s(tcfg, tcfg.min_sink_m_s, self.cfg.controller.vehicle.mass_kg)

    def _touchdown_input(self, est: StateEstimate, t_s: float) -> td.TouchdownInput:
        e = self.estimator
        tilt_cos = math.cos(est.roll_rad) * math.cos(est.pitch_rad)
        hover = self.hover_thrust_meas or self.cfg.controller.vehicle.hover_thrust_norm
        thrust = max(self._thrust_hist) if self._thrust_hist else math.nan
        w = self.cfg.touchdown.impulse_window_s
        acc_up = e.acc_up if e.acc_up is not None else math.nan
        self._acc_hist.append(acc_up)
        full = len(self._acc_hist) == self._acc_hist.maxlen
        return td.TouchdownInput(
            t_s=t_s, vz_up_m_s=est.vz_up_m_s,
            range_rate_m_s=e.range_rate(self.cfg.touchdown.range_rate_window_s),
            acc_up_m_s2=e.acc_up if e.acc_up is not None else math.nan,
            thrust_ratio=thrust * tilt_cos / hover, landed_state=e.landed_state,
            above_td_m=est.height_m - self.controller.touchdown_height_m,
            impulse_m_s=e.velocity_impulse(w), impulse_prev_m_s=e.velocity_impulse(w, lag=1),
            thrust_felt_ratio=(sum(self._thrust_hist) / len(self._thrust_hist) * tilt_cos / hover
                               if self._thrust_hist else math.nan),
            acc_up_mean_m_s2=sum(self._acc_hist) / len(self._acc_hist) if full else math.nan)

    def _measure_hover(self, est: StateEstimate) -> None:
        """Hover thrust as flown just before touchdown: the felt thrust (commanded ``thrust_lag_s``
        ago) times cos(tilt), scaled by g / (g + vertical acceleration) from the IMU, low-passed
        over ``HOVER_TAU_S``. Measured at touchdown height, so ground effect is in it."""
        acc = self.estimator.acc_up
        if not self._thrust_hist or acc is None or not math.isfinite(acc):
            return
        g = td.GRAVITY_M_S2
        t = self._thrust_hist[0] * math.cos(est.roll_rad) * math.cos(est.pitch_rad) * g / max(0.5 * g, g + acc)
        h = self.hover_thrust_meas
        a = min(1.0, self.cfg.loop.period_ns * 1e-9 / HOVER_TAU_S)
        self.hover_thrust_meas = t if h is None else h + a * (t - h)

    def _track_plan_sink(self, t_s: float, ref_h: float) -> None:
        """The plan's final sink rate (m/s, down positive): mean slope of the height reference over
        the last ``PLAN_SINK_WINDOW_S`` before tf (one tick's difference is quantised)."""
        assert self.tf_s is not None
        if not math.isfinite(ref_h) or t_s < self.tf_s - PLAN_SINK_WINDOW_S:
            return
        if self._prev_ref is None:
            self._prev_ref = (t_s, ref_h)
        elif t_s > self._prev_ref[0]:
            self._plan_sink = -(ref_h - self._prev_ref[1]) / (t_s - self._prev_ref[0])

    def check_estimate(self, est: StateEstimate, t_ns: int) -> str | None:
        """The per-tick telemetry checks (non-finite, stale attitude, estimate not valid): a
        reason, or None (for a mission that flies its own setpoints, as ``companion identify``)."""
        return self._check(est, t_ns)

    def _check(self, est: StateEstimate, t_ns: int) -> str | None:
        if est is not self._checked_est:     # the estimator hands out the same object until a sample lands
            self._checked_est, self._checked_finite = est, est.is_finite()
        if not self._checked_finite:
            return "estimator fault: non-finite estimate"
        if self.last_att_rx_ns is not None:
            age = (t_ns - self.last_att_rx_ns) * 1e-9
            if age > self.cfg.failsafe.stale_telemetry_s:
                return f"stale telemetry: no attitude for {age * 1e3:.0f} ms"
        if not est.valid:      # valid is "freshness_fault() is None" for the same inputs
            fault = self.estimator.freshness_fault() or "estimate not valid"
            return f"estimator fault: {fault}"
        return None

    def _tracking_fault(self, est: StateEstimate, y_ref: tuple[float, ...], height_only: bool = False) -> str | None:
        """Tracking error so large that the touchdown would miss: abort while there is height."""
        fs = self.cfg.failsafe
        ref_h = y_ref[0]
        if math.isfinite(ref_h) and abs(est.height_m - ref_h) > fs.max_height_error_m:
            return (f"predicted touchdown error too large: height {est.height_m:.3f} m vs reference "
                    f"{ref_h:.3f} m")
        if height_only:
            return None
        lim = math.radians(fs.max_attitude_error_deg)
        for ch, val, ref in (("roll", est.roll_rad, y_ref[1]), ("pitch", est.pitch_rad, y_ref[2])):
            if math.isfinite(ref) and abs(val - ref) > lim:
                return (f"predicted touchdown error too large: {ch} {math.degrees(val):.1f}° vs "
                        f"reference {math.degrees(ref):.1f}°")
        return None


def latency_diag(fit: DelayFit, accepted: bool, rate_delay_s: float, estimate_s: float | None,
                 used_s: float) -> dict[str, float]:
    """The ``/latency`` record of one delay fit: the fitted rate-path delay, the link latency it
    stands for, the estimate in force (NaN before one was accepted), what the controller uses now."""
    nan = math.nan
    return {"fit_delay_s": fit.delay_s, "fit_latency_s": fit.delay_s - rate_delay_s, "fit_r2": fit.r2,
            "fit_excitation_rad_s": fit.excitation_rad_s, "fit_gain_roll": fit.gain[0],
            "fit_gain_pitch": fit.gain[1] if len(fit.gain) > 1 else nan, "accepted": float(accepted),
            "estimate_s": nan if estimate_s is None else estimate_s, "used_s": used_s}


def _fields(obj: Any) -> dict[str, Any]:
    return {f.name: getattr(obj, f.name) for f in dataclasses.fields(obj) if f.init}


_KEY_CACHE: dict[tuple[str, ...], tuple[str, ...]] = {}


def _diag_dict(diag: Any) -> dict[str, float]:
    if isinstance(diag, dict):
        return diag
    flat = getattr(diag, "as_flat_dict", None)
    if flat is not None:
        return flat()
    if hasattr(diag, "as_dict"):
        # flat names without dots, so Foxglove message paths (/control/diag.y_ref_roll) work
        d = diag.as_dict()
        keys = tuple(d)
        names = _KEY_CACHE.get(keys)
        if names is None:
            names = _KEY_CACHE[keys] = tuple(k.replace(".", "_") for k in keys)
        return dict(zip(names, d.values()))
    import dataclasses
    if dataclasses.is_dataclass(diag):
        return {k: v for k, v in dataclasses.asdict(diag).items()}
    return {}
