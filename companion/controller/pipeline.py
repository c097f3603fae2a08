"""The landing controller: reference -> LQT (eq. 13) with observer (15) -> RC (16-30) -> actuation.

Per tick (:meth:`Controller.step`, called once per loop period ``dt = 1/loop_rate_hz``)::

    measurements (height, vz; roll/pitch/yaw and their Euler rates from the PX4 body rates)
      -> observer update  xbar[k] from xbar[k-1], u_obs over the last period (delayed), ym[k-1], ym[k]
      -> RC update        v[k] from y[k-1], y[k] and the applied input over the last period (delayed)
      -> LQT law          u0 = -K_i xbar + ff_i,  i = plan index at t
      -> u = u0 + v       (v = 0 when rc_enabled is False; the RC still runs, for diagnostics)
      -> actuation        body rates + thrust_norm, limits; applied virtual input u_app
      -> delay line       push (u_app, u_app - v): the RC gets u_app, the observer u_app - v
                          (= u0 without saturation; the nominal input the plant effectively got)

Timing: ``t_s`` of :meth:`step` and ``t0_s`` of :meth:`plan` are on the same (controller) clock,
seconds. ``t0`` is when the landing transition starts (usually the planning time); from ``t0``
to ``tf = t0 + duration`` the plan follows the reference; before ``t0`` and after ``tf`` the
stationary LQT law holds the end values (see :mod:`.lqt`). Before any :meth:`plan`, the controller
holds (hover) at the outputs of the first estimate (level attitude), or at what :meth:`hold` set.

Warm start: the observer and RC start at the first :meth:`step` (during the hover),
the observer at the measured state, the RC at its steady state for the measured outputs with
``delta_hat = 0``. Re-planning does not reset them, so ``delta_hat`` (e.g. a hover-thrust error) is
converged by ``t0``.

Latency: ``ControllerConfig.latency_s`` delays the inputs fed to the RC and the
observer; whole ticks by a delay line, the fractional part by interpolating two ticks.

Determinism: plain float arithmetic in a fixed order, no clocks, no randomness: the same sequence
of (estimate, t) produces bit-identical setpoints (replay).

Lateral mode (``ControllerConfig.lateral_enabled``, :mod:`.lateral`)
--------------------------------------------------------------------
Roll and pitch become the angle/rate half of two coupled axes ``(p, v, angle, rate, d)`` in the
heading frame of the touchdown yaw (forward <- pitch, right <- roll). Per tick, additionally::

    pos/vel (heading frame), thrust-direction acceleration a = G(-z_b,h/z_b,d) from the attitude
      -> (p, v) observer (steady Kalman gain; input a + d_hat) and lateral RC on the velocity
         (input a, output v_rc; d_hat = -v_rc: wind / drag error as an acceleration)
      -> height channel: the slope rise under the moving vehicle c = -(n_h . a_tot) / n_d is a
         known input (a_tot = a + d_hat - drag v; observer, RC and law see h'' = gain u + c), and the
         LQT input is scaled by the thrust gain the height RC measured at t0
      -> roll / pitch law u = ff - K (p, v, angle, rate, d_hat): time-varying LQT about the planned
         counter-roll approach; the attitude RC is added as before, but the attitude channels model
         the rate loop with ``lateral.rate_tau_s`` and get the input delayed by latency + its dead time.

Before ``t0`` (and with no plan) the axes hold the landing point (``pos_ned_m`` = 0) with a
stationary LQR and the wind feed-forward; after ``tf`` the position feedback is off and the
attitude is held at the slope. :meth:`Controller.rewarm` restarts the filters when the setpoints
start to be applied (OFFBOARD): before, PX4 flew and the filters saw inputs that were never
applied. ``lateral_enabled = False`` is bit-identical to the controller without the lateral mode.

The per-tick work runs on plain Python floats for the 2-state SISO channels (:mod:`.channels`;
speed: ``benchmarks/bench_controller.py``); the numpy functions of :mod:`.observer`,
:mod:`.robust` and :mod:`.lqt` are the same algebra (tested equal) and handle any shape, but the
:class:`Controller` itself is built for the four 2-state rate-interface channels.

:meth:`Controller.step` assumes it is called once per period ``dt``: a skipped tick is treated as
one period (the filters then see a 2 dt interval as dt; harmless for a single skip). :meth:`plan`
(reference, clearance check, sweeps: :mod:`.planner`) takes several loop periods; :meth:`plan_request`
and :meth:`compute_plan` split it so the solve can run away from the control loop.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from companion.controller.actuation import actuate_raw
from companion.controller.channels import (
    Channel,
    LateralAxis,
    TickInputs,
    axis_states_from_estimate,
    delayed,
    delayed_by_path,
    propagate,
    euler_rates,
    lateral_measurement,
    slope_rise,
    warm_channels,
)
from companion.controller.config import CHANNELS, ControllerConfig, PlanError
from companion.controller.design import ControllerDesign, DelayTap, design_controller
from companion.controller.diagnostics import (
    LATERAL_AXES,
    LATERAL_DIAG_FIELDS,
    PHASE_AFTER,
    PHASE_BEFORE,
    PHASE_TRACKING,
    Diagnostics,
)
from companion.controller.lateral import AXES, AxisLaw
from companion.controller.lqt import LqtPlan
from companion.controller.plan import AxisState, LandingPlan, PlanRequest
from companion.controller.planner import (
    LATERAL_PLAN_ROUNDS,
    hold_plans,
    lateral_hold_laws,
    plan_landing,
    predict_lateral,
)
from companion.controller.reference import GearGeometry, Slope
from companion.controller.robust import delay_taps
from companion.errors import ConfigError
from companion.types import RateThrustSetpoint, StateEstimate

__all__ = ["Controller", "Diagnostics", "LandingPlan", "PlanRequest", "PHASE_BEFORE", "PHASE_TRACKING", "PHASE_AFTER",
           "LATERAL_AXES", "LATERAL_DIAG_FIELDS"]

_TWO_PI = 2.0 * math.pi

#: Index in :data:`CHANNELS` of the attitude channel of each lateral axis (:data:`AXES`): forward <- pitch,
#: right <- roll.
_AXIS_CHANNELS = (CHANNELS.index("pitch"), CHANNELS.index("roll"))

class Controller:
    """Slope-landing controller (LQT + observer + RC + actuation) for the PX4 rate interface.

    Parameters
    ----------
    config : ControllerConfig
    slope : Slope
        Touchdown attitude (roll, pitch) and yaw target.
    gear : GearGeometry
        Feet positions (body FRD, relative to the CoM).

    Raises
    ------
    ConfigError, DimensionError
        Any inconsistent parameter (see :func:`~.design.design_controller`).

    The fixed design's parts stay readable as ``models``, ``discrete``, ``observers``,
    ``compensators``, ``stationary`` (per channel) and, in lateral mode, ``lateral_geometry``,
    ``lateral_discrete``, ``lateral_observers``, ``lateral_compensators``, ``lateral_hold`` (per
    axis) and ``lateral_height_stationary``.
    """

    #: Lateral mode: a hold (no plan) holds the landing point, or the point this far from the current
    #: position towards it, m.
    HOLD_REACH_M = 0.5

    #: Lateral mode: rounds of (lateral plan -> height delay for leg clearance) of :meth:`compute_plan`.
    LATERAL_PLAN_ROUNDS = LATERAL_PLAN_ROUNDS

    def __init__(self, config: ControllerConfig, slope: Slope, gear: GearGeometry) -> None:
        d = design_controller(config, slope, gear)
        self._design: ControllerDesign = d
        self._config = config
        self._slope = slope
        self._gear = gear
        self._dt = d.dt
        self._hover = config.vehicle.hover_thrust
        self._limits = config.limits
        self.models, self.discrete, self.stationary = d.models, d.discrete, d.stationary
        self.observers, self.compensators = d.observers, d.compensators
        self._ch = [Channel(d.observers[ch], d.compensators[ch]) for ch in CHANNELS]
        self._tap = d.tap
        self._latency_s: float | None = None
        self._pred_m = 0      # roll / pitch / height feedback on the state this many periods ahead (set_latency)
        self._pred_cz1 = self._pred_cz = 0.0
        self._rc_enabled = config.rc_enabled
        self._lateral = config.lateral_enabled
        ld = d.lateral
        if ld is not None:
            self.lateral_geometry, self.lateral_discrete, self.lateral_hold = ld.geometry, ld.discrete, ld.hold
            self.lateral_observers, self.lateral_compensators = ld.observers, ld.compensators
            self.lateral_height_stationary = ld.height_stationary
            self._lat = [LateralAxis(ld.observers[ax], ld.compensators[ax], ld.drag) for ax in AXES]
            self._tap_att, self._tap_z = ld.tap_att, ld.tap_z
            tb = config.lateral.max_correction_tilt_rad
            self._tilt_budget: float | None = tb if math.isfinite(tb) else None
            # constants of the per-tick lateral measurement and slope rise
            self._lat_nh, self._gain_z, self._lat_cs, self._lat_g = ld.n_up, ld.gain_z, ld.heading_cs, ld.g
        self.reset()

    # ------------------------------------------------------------------ properties
    @property
    def config(self) -> ControllerConfig:
        return self._config

    @property
    def slope(self) -> Slope:
        return self._slope

    @property
    def gear(self) -> GearGeometry:
        return self._gear

    @property
    def touchdown_height_m(self) -> float:
        """Height target at ``tf`` (CoM above the slope, vertical), m."""
        return self._design.touchdown_height

    @property
    def rc_enabled(self) -> bool:
        """Whether the RC output is added to the LQT input (the RC always runs)."""
        return self._rc_enabled

    @rc_enabled.setter
    def rc_enabled(self, value: bool) -> None:
        self._rc_enabled = bool(value)

    @property
    def latency_s(self) -> float:
        """Link latency the delay lines and the plan's lead use now, s (``config.latency_s`` unless
        :meth:`set_latency` changed it)."""
        return self._config.latency_s if self._latency_s is None else self._latency_s

    def set_latency(self, latency_s: float) -> None:
        """Use ``latency_s`` (s, >= 0) instead of ``config.latency_s`` for the RC and observer delay
        lines (all paths: yaw ``latency``, roll/pitch ``latency + lateral.rate_delay_s``, height
        ``latency + lateral.thrust_delay_s``) and for the lead of the next plan's rate feed-forward.

        Keeps the filters and the delay line's entries (it is deepened if needed): the new taps
        read older or newer entries of the same history. Call it where a jump of the modelled
        delay is harmless, before a plan is requested (the landing's plan and its delay lines then
        agree for the whole landing).

        Raises
        ------
        ConfigError
            Negative or non-finite latency, or more than 1000 loop periods.
        """
        if not (math.isfinite(latency_s) and latency_s >= 0.0) or latency_s * self._config.loop_rate_hz > 1000:
            raise ConfigError(f"latency_s: expected finite in [0, 1000 loop periods], got {latency_s!r}")
        dt = self._dt
        self._latency_s = float(latency_s)
        self._tap = DelayTap(*delay_taps(latency_s, dt))
        ticks = self._tap.ticks
        if self._lateral:
            lc = self._config.lateral
            self._tap_att = DelayTap(*delay_taps(latency_s + lc.rate_delay_s, dt))
            self._tap_z = DelayTap(*delay_taps(latency_s + lc.thrust_delay_s, dt))
            ticks = max(ticks, self._tap_att.ticks, self._tap_z.ticks)
            extra = int(round((latency_s - self._config.latency_s) / dt))
            self._pred_m = min(max(extra, 0), self._tap_att.ticks) if lc.predict_extra_delay else 0
            # the slope rise cz enters the height observer's input on top of the entries: over the
            # prediction it is taken constant (its effect on (x1, x2): sum of Ad^j Bd)
            c = self._ch[0].pred_c
            e1 = e2 = 0.0
            for _ in range(min(self._pred_m, self._tap_z.ticks)):
                e1, e2 = c[0] * e1 + c[1] * e2 + c[4], c[2] * e1 + c[3] * e2 + c[5]
            self._pred_cz1, self._pred_cz = e1, e2
        depth = ticks + 2
        if depth > self._hist.maxlen:
            old = list(self._hist)
            self._clear_delay_line(depth)
            self._hist.extend(old)

    @property
    def current_plan(self) -> LandingPlan | None:
        """The landing plan in force (None while holding)."""
        return self._plan

    @property
    def initialised(self) -> bool:
        """True once the filters have been warm-started by a valid estimate."""
        return self._init

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Forget everything (filters, plans, delay line): the next :meth:`step` warm-starts again."""
        self._init = False
        self._plan: LandingPlan | None = None
        self._lqt: tuple[LqtPlan, ...] | None = None
        self._lateral_laws: tuple[AxisLaw, AxisLaw] | None = None
        self._cz = 0.0
        self._rho = 1.0
        self._t0 = 0.0
        self._n = 0
        self._yaw_raw = 0.0
        self._yaw_unw = 0.0
        self._idx = 0
        ticks = self._tap.ticks if not self._lateral else max(self._tap.ticks, self._tap_att.ticks, self._tap_z.ticks)
        self._clear_delay_line(ticks + 2)

    def _clear_delay_line(self, depth: int) -> None:
        zero = (0.0,) * 8
        self._hist: deque[TickInputs] = deque([zero] * depth, maxlen=depth)

    def _outputs(self, est: StateEstimate) -> tuple[float, float, float, float]:
        yaw = est.yaw_rad
        if self._init:
            yaw = self._yaw_unw + math.remainder(yaw - self._yaw_raw, _TWO_PI)
        return est.height_m, est.roll_rad, est.pitch_rad, yaw

    @staticmethod
    def _check_estimate(est: StateEstimate, what: str) -> None:
        if not isinstance(est, StateEstimate):
            raise PlanError(f"{what}: expected a StateEstimate, got {type(est).__name__}")
        if not (est.valid and est.is_finite()):
            raise PlanError(f"{what}: estimate is invalid or not finite")

    def _install(self, plans: tuple[LqtPlan, ...], t0: float, n: int,
                 lateral: tuple[AxisLaw, AxisLaw] | None = None) -> None:
        for c, p in zip(self._ch, plans):
            c.load(p)
        if lateral is not None:
            # the coupled laws replace the pitch (forward axis) and roll (right axis) channel laws
            for law, ci, lat in zip(lateral, _AXIS_CHANNELS, self._lat):
                self._ch[ci].load_coupled(law)
                lat.load(law.gains, law.g_acc, law.pos_ref, law.vel_ref, law.tilt_per_pos, law.tilt_per_vel)
        self._lqt = plans
        self._lateral_laws = lateral
        self._t0 = t0
        self._n = n

    def _axis_states(self) -> dict[str, AxisState]:
        """The filters' ``(p, v, angle, rate, d)`` per lateral axis."""
        return {ax: AxisState(lat.x1, lat.x2, self._ch[ci].x1, self._ch[ci].x2, -lat.vr)
                for ax, lat, ci in zip(AXES, self._lat, _AXIS_CHANNELS)}

    def _lateral_state(self, est: StateEstimate) -> dict[str, AxisState]:
        """Initial ``(p, v, angle, rate, d)`` per axis: the filters once warm, else the estimate."""
        if self._init:
            return self._axis_states()
        return axis_states_from_estimate(est, self._lat_cs)

    def hold(self, estimate: StateEstimate, *, level: bool = True, t_s: float = 0.0) -> None:
        """Hold (hover) at the estimate's height and yaw; attitude level (or current if ``level=False``).

        Cancels a landing plan. Does not touch the filters.
        """
        self._check_estimate(estimate, "hold")
        h, r, p, y = self._outputs(estimate)
        if level:
            r = p = 0.0
        plans = hold_plans(self._design, (h, r, p, y), t_s)
        lateral = None
        if self._lateral:
            # hold over the landing point (the origin of pos_ned_m), at most HOLD_REACH_M from here
            x0 = self._lateral_state(estimate)
            lim = self.HOLD_REACH_M
            p_hold = {ax: min(max(0.0, x0[ax].pos - lim), x0[ax].pos + lim) for ax in AXES}
            lateral = lateral_hold_laws(self._design, p_hold, (p, r))
        self._plan = None
        self._install(plans, float(t_s), 0, lateral)

    def retarget_height(self, height_m: float, rate_m_s: float = 0.0) -> None:
        """Move the height target of the hold in force to ``height_m`` (m), moving at ``rate_m_s``
        (m/s, up), keeping everything else.

        Cheap (two list entries; a go-around's climb calls it every tick): the stationary hold law's
        feed-forward is linear in its target (``ff = ff_per_y y``), and the rate enters as the
        velocity state's reference (``+ k2 rate``: the law then feeds back the velocity error, a
        moving target is tracked without the lag ``rate k2 / k1``). Only while holding (after
        :meth:`hold`, no plan in force).

        Raises
        ------
        PlanError
            A landing plan is in force, or ``height_m`` is not finite.
        """
        if self._plan is not None or self._n != 0:
            raise PlanError("retarget_height: only while holding (a landing plan is in force)")
        if not (math.isfinite(height_m) and math.isfinite(rate_m_s)):
            raise PlanError(f"retarget_height: expected a finite height and rate, got {height_m!r}, {rate_m_s!r}")
        ch = self._ch[0]
        ff = float(self._design.stationary[CHANNELS[0]].ff_per_y[0, 0]) * height_m + ch.k2[0] * rate_m_s
        ch.ff = [ff, ff]
        ch.yr = [height_m, height_m]

    def plan(self, estimate: StateEstimate, t0_s: float) -> LandingPlan:
        """Plan the landing from the estimate's outputs, starting at ``t0_s``, and sweep the LQT.

        The reference runs from the current outputs (height, roll, pitch, yaw) to the touchdown
        target (touchdown height, slope roll/pitch, yaw target) over ``[t0, t0 + N dt]``,
        ``N = round(duration_s / dt)``, with leg clearance kept (see :mod:`.reference`). Before
        ``t0`` the controller holds ``yhat(t0)``. Filters are not reset (warm start).

        The same as ``install_plan(compute_plan(plan_request(estimate, t0_s)))``.

        Raises
        ------
        PlanError
            Invalid estimate, non-finite ``t0_s``, or leg clearance infeasible from this state.
        """
        lp = self.compute_plan(self.plan_request(estimate, t0_s))
        self.install_plan(lp)
        return lp

    def plan_request(self, estimate: StateEstimate, t0_s: float) -> PlanRequest:
        """Snapshot what the plan needs from the filters now (cheap; call it on the control thread)."""
        self._check_estimate(estimate, "plan")
        if not math.isfinite(t0_s):
            raise PlanError(f"plan.t0_s: expected finite, got {t0_s!r}")
        y0 = self._outputs(estimate)
        if not self._lateral:
            return PlanRequest(estimate, float(t0_s), y0, latency_s=self._latency_s)
        hover_eff = self._hover + (self._ch[0].vr if self._init and self._rc_enabled else 0.0)
        return PlanRequest(estimate, float(t0_s), y0, self._lateral_state(estimate), hover_eff, self._latency_s)

    def compute_plan(self, req: PlanRequest) -> LandingPlan:
        """Solve the landing plan of a :meth:`plan_request` (heavy: several loop periods, more in
        lateral mode; :func:`~.planner.plan_landing`).

        Reads only the request and the controller's fixed design, writes nothing: safe to run in a
        worker thread while :meth:`step` runs on the control thread.
        """
        return plan_landing(self._design, req, self.LATERAL_PLAN_ROUNDS)

    def install_plan(self, lp: LandingPlan) -> None:
        """Make a computed plan the one in force (control thread; O(N) list copies)."""
        self._plan = lp
        if lp.hover_eff is not None and self._config.lateral.thrust_gain_from_hover:
            self._rho = min(max(lp.hover_eff / self._hover, 0.5), 2.0)
        self._install(lp.lqt, lp.t0_s, lp.n_steps, lp.lateral)

    def predicted_touchdown_error(self) -> tuple[float, float, float, float] | None:
        """Nominal (linear-model) prediction of ``y(tf) - yd`` from the current observer state.

        None while holding (no landing plan) or before the first tick.
        """
        if self._plan is None or not self._init:
            return None
        yd = self._plan.reference.yd
        out = [c.predict_terminal(self._idx) - yd[i] for i, c in enumerate(self._ch)]
        if self._lateral_laws is not None:   # roll / pitch: the coupled axis' nominal closed loop
            states = self._axis_states()
            for ax, law, chi in zip(AXES, self._lateral_laws, _AXIS_CHANNELS):
                x = predict_lateral(law, self.lateral_discrete[ax], np.array(states[ax]), self._idx)
                out[chi] = float(x[2]) - yd[chi]
        return tuple(out)  # type: ignore[return-value]

    def lateral_touchdown_prediction(self) -> dict[str, tuple[float, float]] | None:
        """Lateral mode: predicted ``(position, velocity)`` error at ``tf`` per axis (nominal model)."""
        if self._lateral_laws is None or self._plan is None or not self._init:
            return None
        out = {}
        states = self._axis_states()
        for ax, law in zip(AXES, self._lateral_laws):
            x = predict_lateral(law, self.lateral_discrete[ax], np.array(states[ax]), self._idx)
            out[ax] = (float(x[0] - law.pos_ref[-1]), float(x[1] - law.vel_ref[-1]))
        return out

    def lateral_tracking(self) -> dict[str, tuple[float, float, float, float]] | None:
        """Lateral mode with a plan: per axis the filters' position and velocity error against the
        plan's row now, and the planned position and velocity at ``tf`` (m, m/s; heading frame).

        Cheap (no prediction over the remaining rows, unlike :meth:`lateral_touchdown_prediction`):
        for a per-tick check on the control thread. None while holding.
        """
        if self._lateral_laws is None or self._plan is None or not self._init:
            return None
        out = {}
        for ax, law, lat in zip(AXES, self._lateral_laws, self._lat):
            i = min(self._idx, law.pos_ref.shape[0] - 1)
            out[ax] = (lat.x1 - float(law.pos_ref[i]), lat.x2 - float(law.vel_ref[i]),
                       float(law.pos_ref[-1]), float(law.vel_ref[-1]))
        return out

    # ------------------------------------------------------------------ filters
    def _warm_start(self, est: StateEstimate) -> None:
        self._yaw_raw = self._yaw_unw = est.yaw_rad
        if self._lateral:
            warm_channels(self._ch, est, self._lat, self._lat_cs, self._lat_g)
        else:
            warm_channels(self._ch, est)
        self._init = True

    def rewarm(self, estimate: StateEstimate) -> None:
        """Re-start the observers and RCs from this estimate (steady state, ``delta_hat`` = 0) and clear
        the input delay line; plans and holds are kept.

        For the moment the controller's setpoints start to be applied (PX4 entering OFFBOARD): before
        it, the filters compared the plant with inputs it never got and their disturbance estimates
        are meaningless (in wind, where PX4's hold lets the vehicle drift and the lateral hold keeps
        asking for attitude, they wind up). The RC then converges again during the settle hover.

        Raises
        ------
        PlanError
            Invalid estimate.
        """
        self._check_estimate(estimate, "rewarm")
        self._clear_delay_line(self._hist.maxlen)
        self._cz = 0.0
        yaw_u = self._outputs(estimate)[3] if self._init else estimate.yaw_rad
        self._warm_start(estimate)
        self._yaw_unw = yaw_u
        self._ch[3].warm(yaw_u, self._ch[3].m1, yaw_u)

    _CHANNEL_STATE = ("x1", "x2", "z1", "z2", "m0", "m1", "yp", "vr")

    def adopt_filters(self, other: "Controller", estimate: StateEstimate, t_s: float) -> None:
        """Continue from ``other``'s filters (observers, RCs with their disturbance estimates,
        input delay line, yaw unwrapping) and hold at ``estimate``: ``other`` is the same vehicle's
        controller designed for another slope (the slope survey replaces the prior's design by the
        estimate's), so its states mean the same here and the RC need not converge again.

        Raises
        ------
        PlanError
            Invalid estimate.
        """
        if not other._init or other._lateral != self._lateral or other._hist.maxlen != self._hist.maxlen:
            self.rewarm(estimate)
            self.hold(estimate, t_s=t_s)
            return
        for mine, theirs in zip(self._ch, other._ch):
            for name in self._CHANNEL_STATE:
                setattr(mine, name, getattr(theirs, name))
        if self._lateral:
            for mine, theirs in zip(self._lat, other._lat):
                for name in self._CHANNEL_STATE + ("w_prev",):
                    setattr(mine, name, getattr(theirs, name))
        self._hist = deque(other._hist, maxlen=other._hist.maxlen)
        self._yaw_raw, self._yaw_unw = other._yaw_raw, other._yaw_unw
        self._cz, self._rho = other._cz, other._rho
        self._init = True
        self.hold(estimate, t_s=t_s)

    # ------------------------------------------------------------------ hot path
    def step(self, estimate: StateEstimate, t_s: float) -> tuple[RateThrustSetpoint, Diagnostics]:
        """One control tick.

        Parameters
        ----------
        estimate : StateEstimate
            Height above the slope (vertical) and its rate (up), attitude (ZYX Euler), body rates.
        t_s : float
            Controller time, s (same clock as :meth:`plan`'s ``t0_s``).

        Returns
        -------
        setpoint : RateThrustSetpoint
            Always finite and within ``config.limits``.
        diagnostics : Diagnostics
        """
        est = estimate
        rates = est.rates_frd_rad_s
        height, vz = est.height_m, est.vz_up_m_s
        roll, pitch, yaw = est.roll_rad, est.pitch_rad, est.yaw_rad
        isf = math.isfinite
        ok = (est.valid and isf(height) and isf(vz) and isf(roll) and isf(pitch) and isf(yaw)
              and isf(rates[0]) and isf(rates[1]) and isf(rates[2]))
        first = not self._init
        if first:
            if not ok:
                return self._failsafe(t_s)
            self._warm_start(est)
            if self._lqt is None:
                self.hold(est, t_s=t_s if isf(t_s) else 0.0)
        if ok:
            droll, dpitch, dyaw = euler_rates(rates[0], rates[1], rates[2], roll, pitch)
            yaw_u = self._yaw_unw + math.remainder(yaw - self._yaw_raw, _TWO_PI)
            self._yaw_raw = yaw
            self._yaw_unw = yaw_u
            meas = (height, vz, roll, droll, pitch, dpitch, yaw_u, dyaw)
        else:
            yaw_u = self._yaw_unw
            meas = None
        i = self._plan_row(t_s)
        lat_m = None
        cz = cz_now = 0.0
        if self._lateral:
            pos, vel = est.pos_ned_m, est.vel_ned_m_s
            if ok and isf(pos[0]) and isf(pos[1]) and isf(vel[0]) and isf(vel[1]):
                lat_m = lateral_measurement(est, self._lat_cs, self._lat[1].g[i])
            cz_now = slope_rise(self._lat, lat_m, self._rc_enabled, self._lat_nh, self._gain_z)
            cz = 0.5 * ((cz_now if first else self._cz) + cz_now)    # mean over the last period
            self._cz = cz_now
        if not first:
            self._update_filters(meas, cz, lat_m)
        if ok:
            return self._command(t_s, i, True, cz_now, (height, roll, pitch, yaw_u), roll, pitch)
        # attitude from the observer's prediction
        return self._command(t_s, i, False, cz_now, (height, roll, pitch, yaw_u), self._ch[1].x1, self._ch[2].x1)

    def _plan_row(self, t_s: float) -> int:
        """Row of the plan in force at ``t_s`` (0 before ``t0``, ``n + 1`` after ``tf``); the last row
        again for a non-finite time."""
        if not math.isfinite(t_s):
            return self._idx
        i = int(round((t_s - self._t0) / self._dt)) + 1
        if i < 0:
            i = 0
        elif i > self._n + 1:
            i = self._n + 1
        self._idx = i
        return i

    def _update_filters(self, meas: tuple[float, ...] | None, cz: float,
                        lat_m: tuple[float, ...] | None) -> None:
        """Observer and RC updates with the inputs the plant got over the last period (prediction
        only, RC held, without a valid measurement ``meas``); in lateral mode also the axes."""
        if self._lateral:
            a_h, a_r, a_p, a_y, o_h, o_r, o_p, o_y = delayed_by_path(self._hist, self._tap, self._tap_att, self._tap_z)
        else:
            a_h, a_r, a_p, a_y, o_h, o_r, o_p, o_y = delayed(self._hist, self._tap)
        ch0, ch1, ch2, ch3 = self._ch
        if self._lateral:
            o_h += cz
            a_h += cz
        if meas is not None:
            height, vz, roll, droll, pitch, dpitch, yaw_u, dyaw = meas
            ch0.update(height, vz, height, o_h, a_h)
            ch1.update(roll, droll, roll, o_r, a_r)
            ch2.update(pitch, dpitch, pitch, o_p, a_p)
            ch3.update(yaw_u, dyaw, yaw_u, o_y, a_y)
        else:
            ch0.predict(o_h)
            ch1.predict(o_r)
            ch2.predict(o_p)
            ch3.predict(o_y)
        if self._lateral:
            lf, lr = self._lat
            use_d = self._rc_enabled
            if lat_m is not None:
                pf, pr, vf, vr, af, ar = lat_m
                lf.update(pf, vf, af, use_d)
                lr.update(pr, vr, ar, use_d)
            else:
                lf.predict(use_d)
                lr.predict(use_d)

    def _command(self, t_s: float, i: int, ok: bool, cz_now: float, y: tuple[float, float, float, float],
                 att_roll: float, att_pitch: float) -> tuple[RateThrustSetpoint, Diagnostics]:
        """The tick's command from the updated filters: LQT input ``u0`` of plan row ``i`` (in lateral
        mode roll and pitch with the coupled axes' position, velocity and disturbance terms, the
        height with the slope rise ``cz_now``), ``u = u0 + v`` (+ the thrust-gain correction in
        lateral mode), limits at the attitude ``(att_roll, att_pitch)``, the delay-line entry, and
        the diagnostics (measured outputs ``y``)."""
        ch0, ch1, ch2, ch3 = self._ch
        u0a = ch0.ff[i] - ch0.k1[i] * ch0.x1 - ch0.k2[i] * ch0.x2
        u0b = ch1.ff[i] - ch1.k1[i] * ch1.x1 - ch1.k2[i] * ch1.x2
        u0c = ch2.ff[i] - ch2.k1[i] * ch2.x1 - ch2.k2[i] * ch2.x2
        u0d = ch3.ff[i] - ch3.k1[i] * ch3.x1 - ch3.k2[i] * ch3.x2
        if self._lateral:
            lf, lr = self._lat
            use_d = self._rc_enabled
            df = -lf.vr if use_d else 0.0
            dr = -lr.vr if use_d else 0.0
            m = self._pred_m
            if m:   # feedback on the (angle, rate) the inputs in transit will have made of it
                tk = self._tap_att.ticks
                r1, r2 = propagate(ch1.pred_c, ch1.x1, ch1.x2, self._hist, tk, m, 5)
                p1, p2 = propagate(ch2.pred_c, ch2.x1, ch2.x2, self._hist, tk, m, 6)
                u0b = ch1.ff[i] - ch1.k1[i] * r1 - ch1.k2[i] * r2
                u0c = ch2.ff[i] - ch2.k1[i] * p1 - ch2.k2[i] * p2
                # height: its own path's inputs (the observer's input is the entry + the slope rise)
                h1, h2 = propagate(ch0.pred_c, ch0.x1, ch0.x2, self._hist, self._tap_z.ticks, min(m, self._tap_z.ticks), 4)
                h2 += self._pred_cz * cz_now
                h1 += self._pred_cz1 * cz_now
                u0a = ch0.ff[i] - ch0.k1[i] * h1 - ch0.k2[i] * h2
            u0c -= lf.kp[i] * lf.x1 + lf.kv[i] * lf.x2 + lf.kd[i] * df
            u0b -= lr.kp[i] * lr.x1 + lr.kv[i] * lr.x2 + lr.kd[i] * dr
            budget = self._tilt_budget
            if budget is not None:      # the correction toward the plan within the tilt budget
                u0c += lf.bounded_correction(i, budget, self._dt)
                u0b += lr.bounded_correction(i, budget, self._dt)
            u0a -= cz_now
        va, vb, vc, vd = ch0.vr, ch1.vr, ch2.vr, ch3.vr
        if self._rc_enabled:
            ua_, ub_, uc_, ud_ = u0a + va, u0b + vb, u0c + vc, u0d + vd
        else:
            va = vb = vc = vd = 0.0
            ua_, ub_, uc_, ud_ = u0a, u0b, u0c, u0d
        if self._lateral:
            # thrust-gain correction measured at t0 (hover thrust error = gain error); the RC and the
            # observer see the nominal-equivalent input
            xz = (self._rho - 1.0) * u0a
            ua_ += xz
        else:
            xz = 0.0     # x - 0.0 is x, bit for bit
        (p, q, r, thrust, app_h, app_r, app_p, app_y,
         sat_t, sat_p, sat_q, sat_r) = actuate_raw(ua_, ub_, uc_, ud_, att_roll, att_pitch, self._hover, self._limits)
        self._hist.append((app_h - xz, app_r, app_p, app_y, app_h - va - xz, app_r - vb, app_p - vc, app_y - vd))
        n = self._n
        lat_diag = None
        if self._lateral:
            lat_diag = (lf.x1, lf.x2, -lf.vr, lf.pr[i], lf.w_prev, lr.x1, lr.x2, -lr.vr, lr.pr[i], lr.w_prev)
        diag = Diagnostics(
            t_s, i, PHASE_BEFORE if i == 0 or n == 0 else (PHASE_AFTER if i > n else PHASE_TRACKING), ok,
            y,
            (ch0.yr[i], ch1.yr[i], ch2.yr[i], ch3.yr[i]),
            (ch0.x1, ch0.x2, ch1.x1, ch1.x2, ch2.x1, ch2.x2, ch3.x1, ch3.x2),
            (u0a, u0b, u0c, u0d), (va, vb, vc, vd), (-ch0.vr, -ch1.vr, -ch2.vr, -ch3.vr),
            (ua_, ub_, uc_, ud_), (app_h, app_r, app_p, app_y), (sat_t, sat_p, sat_q, sat_r), self._rc_enabled,
            lat_diag)
        return RateThrustSetpoint(p, q, r, thrust), diag

    def _failsafe(self, t_s: float) -> tuple[RateThrustSetpoint, Diagnostics]:
        """No valid estimate yet: hover thrust (level-assumed), zero rates; filters stay uninitialised."""
        (p, q, r, thrust, app_h, app_r, app_p, app_y,
         sat_t, sat_p, sat_q, sat_r) = actuate_raw(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, self._hover, self._limits)
        nan4 = (math.nan,) * 4
        z4 = (0.0,) * 4
        diag = Diagnostics(t_s, 0, PHASE_BEFORE, False, nan4, nan4, (math.nan,) * 8, z4, z4, z4, z4,
                           (app_h, app_r, app_p, app_y), (sat_t, sat_p, sat_q, sat_r), self._rc_enabled)
        return RateThrustSetpoint(p, q, r, thrust), diag
