"""The flight core: estimator + controller + per-tick safety checks, with no I/O and no clock.

Everything that changes its state is one of three calls — :meth:`FlightCore.on_sample`,
:meth:`FlightCore.command`, :meth:`FlightCore.tick` — each given the time it happens at. The
recorder logs every call, so ``companion replay`` re-drives a fresh core with the same calls and
gets the same setpoints (bit-identical in lockstep runs).
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import math
from dataclasses import dataclass
from typing import Any

from companion.config import AppConfig
from companion.estimation.estimator import Estimator, EstimatorConfig
from companion.link.base import Sample
from companion.types import AttitudeSample, RateThrustSetpoint, StateEstimate


class Phase(enum.Enum):
    IDLE = "idle"            # no estimate yet: sends nothing
    HOLD = "hold"            # hover at the takeover point (pre-stream, settle, RC warm-up)
    LANDING = "landing"      # LQT+RC over [t0, tf]
    CUT = "cut"              # touchdown: thrust ramped down to cut_thrust, zero rates
    ABORTED = "aborted"      # a failsafe fired: the mission hands the vehicle to PX4


@dataclass
class TickResult:
    """What one tick produced (read-only by convention; not frozen: built every tick, see Diagnostics)."""

    setpoint: RateThrustSetpoint | None
    phase: Phase
    estimate: StateEstimate | None
    raw_diag: Any = None          # the controller's Diagnostics (or a small dict)
    fault: str | None = None

    @functools.cached_property
    def diag(self) -> dict[str, float]:
        """Flat name -> number view of every controller internal (built only when asked)."""
        return _diag_dict(self.raw_diag) if self.raw_diag is not None else {}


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

    # ------------------------------------------------------------------ inputs
    def on_sample(self, sample: Sample, t_ns: int) -> None:
        if self.estimator.update(sample) and isinstance(sample, AttitudeSample):
            self.last_att_rx_ns = t_ns

    def command(self, name: str, t_ns: int, **args: Any) -> None:
        """Mission commands: ``hold`` (start holding here), ``rewarm`` (OFFBOARD engaged: restart
        the filters from the current estimate), ``plan`` (snapshot for a landing at
        ``t0 = now + lead_s``), ``land`` (install that plan; without a ``plan`` before: plan with
        t0 = now), ``abort``."""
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
        elif name == "abort":
            self.fault = self.fault or str(args.get("reason", "abort"))
            self.phase = Phase.ABORTED
        else:
            raise ValueError(f"unknown core command {name!r}")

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
        est = self.estimator.estimate()
        if self.phase in (Phase.IDLE, Phase.ABORTED) or est is None:
            return TickResult(None, self.phase, est, None, self.fault)
        fault = self._check(est, t_ns)
        if fault is not None and self.phase in (Phase.HOLD, Phase.LANDING):
            self.fault = fault
            self.phase = Phase.ABORTED
            return TickResult(None, self.phase, est, None, fault)
        if self.phase == Phase.LANDING and self.tf_s is not None and t_s >= self.tf_s:
            m = self.cfg.mission
            down = est.height_m - self.controller.touchdown_height_m <= m.touchdown_detect_m
            if down or t_s >= self.tf_s + m.touchdown_timeout_s:
                # touchdown: at or after tf, once the gear is down (or the wait is over), cut thrust
                # so PX4's land detector fires (thrust <= MPC_MANTHR_MIN + 0.01); quickly when the
                # gear is down (a slow ramp lifts the vehicle off again: it bounces and slides)
                self.phase = Phase.CUT
                self.cut_start_s = t_s
                self.cut_hold_s = m.touchdown_hold_s if down else m.touchdown_timeout_hold_s
                self.cut_from_thrust = self.last_setpoint.thrust_norm if self.last_setpoint else 0.0
        if self.phase == Phase.CUT:
            assert self.cut_start_s is not None
            hold = self.cut_hold_s
            a = 1.0 if hold <= 0 else min(1.0, (t_s - self.cut_start_s) / hold)
            thrust = (1 - a) * self.cut_from_thrust + a * self.cfg.mission.cut_thrust
            sp = RateThrustSetpoint(0.0, 0.0, 0.0, min(thrust, self.cut_from_thrust) if a < 1 else
                                    self.cfg.mission.cut_thrust)
            self.last_setpoint = sp
            return TickResult(sp, self.phase, est, {"cut_fraction": a})
        sp, diag = self.controller.step(est, t_s)
        if not sp.is_finite():
            self.fault = "controller produced a non-finite setpoint"
            self.phase = Phase.ABORTED
            return TickResult(None, self.phase, est, None, self.fault)
        self.last_setpoint = sp
        if self.phase is Phase.HOLD:
            self._hold_ref = diag.y_ref
        if self.phase is Phase.LANDING or (self.phase is Phase.HOLD and self.engaged):
            # also while hovering before t0: a hover that is already diving must not start a landing;
            # not before OFFBOARD, while PX4's mode flies the vehicle away from the pre-stream hold
            err = self._tracking_fault(est, diag.y_ref)
            if err is not None:
                self.fault = err
                self.phase = Phase.ABORTED
                return TickResult(None, self.phase, est, diag, err)
        return TickResult(sp, self.phase, est, diag)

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

    def _tracking_fault(self, est: StateEstimate, y_ref: tuple[float, ...]) -> str | None:
        """Tracking error so large that the touchdown would miss: abort while there is height."""
        fs = self.cfg.failsafe
        ref_h = y_ref[0]
        if math.isfinite(ref_h) and abs(est.height_m - ref_h) > fs.max_height_error_m:
            return (f"predicted touchdown error too large: height {est.height_m:.3f} m vs reference "
                    f"{ref_h:.3f} m")
        lim = math.radians(fs.max_attitude_error_deg)
        for ch, val, ref in (("roll", est.roll_rad, y_ref[1]), ("pitch", est.pitch_rad, y_ref[2])):
            if math.isfinite(ref) and abs(val - ref) > lim:
                return (f"predicted touchdown error too large: {ch} {math.degrees(val):.1f}° vs "
                        f"reference {math.degrees(ref):.1f}°")
        return None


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
