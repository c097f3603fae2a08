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

Warm start (pitfall 7): the observer and RC start at the first :meth:`step` (during the hover),
the observer at the measured state, the RC at its steady state for the measured outputs with
``delta_hat = 0``. Re-planning does not reset them, so ``delta_hat`` (e.g. a hover-thrust error) is
converged by ``t0``.

Latency (pitfall 9): ``ControllerConfig.latency_s`` delays the inputs fed to the RC and the
observer; whole ticks by a delay line, the fractional part by interpolating two ticks.

Determinism: plain float arithmetic in a fixed order, no clocks, no randomness: the same sequence
of (estimate, t) produces bit-identical setpoints (replay).

The per-tick work runs on plain Python floats for the 2-state SISO channels (about 8 us per
tick in CPython, ``benchmarks/bench_controller.py``); the numpy functions of :mod:`.observer`,
:mod:`.robust` and :mod:`.lqt` are the same algebra (tested equal) and handle any shape, but the
:class:`Controller` itself is built for the four 2-state rate-interface channels.

:meth:`Controller.step` assumes it is called once per period ``dt``: a skipped tick is treated as
one period (the filters then see a 2 dt interval as dt; harmless for a single skip). :meth:`plan`
takes about 5 ms (reference, clearance check, four sweeps): more than one 250 Hz period.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from companion.controller.actuation import actuate_raw
from companion.controller.config import CHANNELS, ControllerConfig, PlanError
from companion.controller.lqt import LqtPlan, StationaryLaw, hold_plan, stationary_law, sweep
from companion.controller.models import DiscreteModel, LinearModel, discretize_zoh, rate_interface_models
from companion.controller.observer import Observer, design_observer
from companion.controller.reference import (
    ClearanceReport,
    GearGeometry,
    LandingReference,
    ReferenceShape,
    Slope,
    check_clearance,
    plan_landing_reference,
    touchdown_height,
)
from companion.controller.robust import RobustCompensator, delay_taps, design_rc, rc_warm_state
from companion.errors import ConfigError, DimensionError
from companion.types import RateThrustSetpoint, StateEstimate

__all__ = ["Controller", "Diagnostics", "LandingPlan", "PHASE_BEFORE", "PHASE_TRACKING", "PHASE_AFTER"]

PHASE_BEFORE = 0    # before t0 (or holding without a plan)
PHASE_TRACKING = 1  # t0 <= t < tf
PHASE_AFTER = 2     # t >= tf

_TWO_PI = 2.0 * math.pi


@dataclass(frozen=True, slots=True)
class Diagnostics:
    """Every internal of one tick, for recording. Channel tuples are ordered (height, roll, pitch, yaw).

    Attributes
    ----------
    t_s : float
        Controller time of the tick, s.
    plan_index : int
        Row of the LQT plan used (0 = before t0, N + 1 = after tf).
    phase : int
        :data:`PHASE_BEFORE`, :data:`PHASE_TRACKING` or :data:`PHASE_AFTER`.
    estimate_ok : bool
        The estimate was valid and finite (else the observer predicted and the RC held).
    y : (4,) tuple of float
        Measured outputs: height m, roll, pitch, yaw (unwrapped) rad.
    y_ref : (4,) tuple of float
        Reference at this tick.
    x_bar : (8,) tuple of float
        Observer state (z m, vz m/s, roll rad, roll' rad/s, pitch, pitch', yaw, yaw').
    u0 : (4,) tuple of float
        LQT input (thrust deviation; Euler-rate commands rad/s).
    v : (4,) tuple of float
        RC contribution added to ``u0`` (zeros when the RC is disabled).
    delta_hat : (4,) tuple of float
        The RC's filtered equivalent-input-disturbance estimate ``F delta_hat`` (= minus its output),
        in input units, also when the RC is disabled.
    u_cmd : (4,) tuple of float
        Requested virtual input ``u0 + v``.
    u_applied : (4,) tuple of float
        Virtual input actually applied after limits.
    saturated : (4,) tuple of bool
        (thrust, roll rate p, pitch rate q, yaw rate r) clipped.
    rc_enabled : bool
    """

    t_s: float
    plan_index: int
    phase: int
    estimate_ok: bool
    y: tuple[float, float, float, float]
    y_ref: tuple[float, float, float, float]
    x_bar: tuple[float, ...]
    u0: tuple[float, float, float, float]
    v: tuple[float, float, float, float]
    delta_hat: tuple[float, float, float, float]
    u_cmd: tuple[float, float, float, float]
    u_applied: tuple[float, float, float, float]
    saturated: tuple[bool, bool, bool, bool]
    rc_enabled: bool

    def as_dict(self) -> dict[str, float]:
        """Flat ``name -> float`` mapping (e.g. ``"u0.roll"``, ``"x_bar.height.1"``) for a recorder."""
        out: dict[str, float] = {"t_s": self.t_s, "plan_index": float(self.plan_index), "phase": float(self.phase),
                                 "estimate_ok": float(self.estimate_ok), "rc_enabled": float(self.rc_enabled)}
        for nm in ("y", "y_ref", "u0", "v", "delta_hat", "u_cmd", "u_applied"):
            for ch, val in zip(CHANNELS, getattr(self, nm)):
                out[f"{nm}.{ch}"] = float(val)
        for i, val in enumerate(self.x_bar):
            out[f"x_bar.{CHANNELS[i // 2]}.{i % 2}"] = float(val)
        for ax, val in zip(("thrust", "p", "q", "r"), self.saturated):
            out[f"saturated.{ax}"] = float(val)
        return out


@dataclass(frozen=True, slots=True, eq=False)
class LandingPlan:
    """Result of :meth:`Controller.plan`.

    Attributes
    ----------
    reference : LandingReference
    lqt : (4,) tuple of LqtPlan
    clearance : ClearanceReport
        Leg clearance along the reference.
    """

    reference: LandingReference
    lqt: tuple[LqtPlan, ...]
    clearance: ClearanceReport

    @property
    def t0_s(self) -> float:
        return self.reference.t0_s

    @property
    def tf_s(self) -> float:
        return self.reference.tf_s


class _Channel:
    """Plain-float observer + RC + LQT law of one 2-state SISO channel (hot path)."""

    __slots__ = ("obs_c", "pred_c", "rc_c", "x1", "x2", "z1", "z2", "m0", "m1", "yp", "vr",
                 "k1", "k2", "ff", "yr", "obs", "rc")

    def __init__(self, obs: Observer, rc: RobustCompensator) -> None:
        self.obs = obs
        self.rc = rc
        q = obs.c_meas.shape[0]
        gp = np.zeros((2, 2))
        gn = np.zeros((2, 2))
        gp[:, :q] = obs.g_prev
        gn[:, :q] = obs.g_next
        f = float
        self.obs_c = (f(obs.phi[0, 0]), f(obs.phi[0, 1]), f(obs.phi[1, 0]), f(obs.phi[1, 1]),
                      f(obs.g_u[0, 0]), f(obs.g_u[1, 0]),
                      f(gp[0, 0]), f(gp[0, 1]), f(gp[1, 0]), f(gp[1, 1]),
                      f(gn[0, 0]), f(gn[0, 1]), f(gn[1, 0]), f(gn[1, 1]))
        self.pred_c = (f(obs.ad[0, 0]), f(obs.ad[0, 1]), f(obs.ad[1, 0]), f(obs.ad[1, 1]),
                       f(obs.bd[0, 0]), f(obs.bd[1, 0]))
        self.rc_c = (f(rc.phi[0, 0]), f(rc.phi[0, 1]), f(rc.phi[1, 0]), f(rc.phi[1, 1]),
                     f(rc.g_prev[0]), f(rc.g_prev[1]), f(rc.g_next[0]), f(rc.g_next[1]),
                     f(rc.g_u[0]), f(rc.g_u[1]), f(rc.c[0]), f(rc.c[1]), f(rc.d_y))
        self.x1 = self.x2 = self.z1 = self.z2 = self.m0 = self.m1 = self.yp = self.vr = 0.0
        self.k1: list[float] = []
        self.k2: list[float] = []
        self.ff: list[float] = []
        self.yr: list[float] = []

    def load(self, plan: LqtPlan) -> None:
        self.k1 = plan.gains[:, 0, 0].tolist()
        self.k2 = plan.gains[:, 0, 1].tolist()
        self.ff = plan.ff[:, 0].tolist()
        self.yr = plan.y_ref[:, 0].tolist()

    def warm(self, m0: float, m1: float, y: float) -> None:
        q = self.obs.c_meas.shape[0]
        x = self.obs.pinv_c @ np.array([m0, m1][:q])
        z = rc_warm_state(self.rc, y, 0.0)
        self.x1, self.x2 = float(x[0]), float(x[1])
        self.z1, self.z2 = float(z[0]), float(z[1])
        self.m0, self.m1, self.yp = m0, m1, y
        self.vr = self.rc_c[10] * self.z1 + self.rc_c[11] * self.z2 + self.rc_c[12] * y

    def update(self, m0: float, m1: float, y: float, u_obs: float, u_app: float) -> None:
        o11, o12, o21, o22, ou1, ou2, p11, p12, p21, p22, n11, n12, n21, n22 = self.obs_c
        x1, x2, q0, q1 = self.x1, self.x2, self.m0, self.m1
        self.x1 = o11 * x1 + o12 * x2 + ou1 * u_obs + p11 * q0 + p12 * q1 + n11 * m0 + n12 * m1
        self.x2 = o21 * x1 + o22 * x2 + ou2 * u_obs + p21 * q0 + p22 * q1 + n21 * m0 + n22 * m1
        r11, r12, r21, r22, rp1, rp2, rn1, rn2, ru1, ru2, c1, c2, dy = self.rc_c
        z1, z2, yp = self.z1, self.z2, self.yp
        z1, z2 = (r11 * z1 + r12 * z2 + rp1 * yp + rn1 * y + ru1 * u_app,
                  r21 * z1 + r22 * z2 + rp2 * yp + rn2 * y + ru2 * u_app)
        self.z1, self.z2 = z1, z2
        self.vr = c1 * z1 + c2 * z2 + dy * y
        self.m0, self.m1, self.yp = m0, m1, y

    def predict(self, u_obs: float) -> None:
        a11, a12, a21, a22, b1, b2 = self.pred_c
        x1, x2 = self.x1, self.x2
        self.x1 = a11 * x1 + a12 * x2 + b1 * u_obs
        self.x2 = a21 * x1 + a22 * x2 + b2 * u_obs

    def predict_terminal(self, i: int) -> float:
        """Nominal closed-loop output at tf from the current xbar, starting at plan row ``i``."""
        a11, a12, a21, a22, b1, b2 = self.pred_c
        x1, x2 = self.x1, self.x2
        k1, k2, ff = self.k1, self.k2, self.ff
        for j in range(max(i, 1), len(k1) - 1):
            u = ff[j] - k1[j] * x1 - k2[j] * x2
            x1, x2 = a11 * x1 + a12 * x2 + b1 * u, a21 * x1 + a22 * x2 + b2 * u
        return x1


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
        Any inconsistent parameter (the message names it): weight shapes against the channel
        models, observer poles / measured states, uncontrollable or unobservable channels, a slope
        beyond ``max_slope_rad``, a height reference not ending at ``tf``.
    """

    def __init__(self, config: ControllerConfig, slope: Slope, gear: GearGeometry) -> None:
        if not isinstance(config, ControllerConfig):
            raise ConfigError(f"config: expected ControllerConfig, got {type(config).__name__}")
        if not isinstance(slope, Slope):
            raise ConfigError(f"slope: expected Slope, got {type(slope).__name__}")
        if not isinstance(gear, GearGeometry):
            raise ConfigError(f"gear: expected GearGeometry, got {type(gear).__name__}")
        for nm in ("roll_rad", "pitch_rad"):
            if abs(getattr(slope, nm)) > config.max_slope_rad:
                raise ConfigError(f"slope.{nm}: |{getattr(slope, nm)!r}| exceeds max_slope_rad "
                                  f"{config.max_slope_rad!r}")
        if config.height.ref_end_fraction != 1.0:
            raise ConfigError("height.ref_end_fraction: must be 1 (touchdown at tf)")
        self._config = config
        self._slope = slope
        self._gear = gear
        self._dt = config.dt_s
        self._n_steps = int(round(config.duration_s / self._dt))
        self._hover = config.vehicle.hover_thrust
        self._limits = config.limits
        self.models: dict[str, LinearModel] = rate_interface_models(config.vehicle)
        self.discrete: dict[str, DiscreteModel] = {}
        self.observers: dict[str, Observer] = {}
        self.compensators: dict[str, RobustCompensator] = {}
        self.stationary: dict[str, StationaryLaw] = {}
        self._shapes: list[ReferenceShape] = []
        for ch in CHANNELS:
            cc = config.channel(ch)
            model = self.models[ch]
            for nm, w, k in (("q1", cc.q1, model.m), ("s1", cc.s1, model.m), ("r", cc.r, model.p)):
                shp = (len(w), len(w[0]))
                if shp != (k, k):
                    raise DimensionError(f"{ch}.{nm}: expected shape {(k, k)} instead of {shp}")
            if len(cc.rc_f_rad_s) != model.p:
                raise DimensionError(f"{ch}.rc_f_rad_s: expected {model.p} values instead of {len(cc.rc_f_rad_s)}")
            if len(cc.obs_poles_rad_s) != model.n:
                raise DimensionError(f"{ch}.obs_poles_rad_s: expected {model.n} poles instead of "
                                     f"{len(cc.obs_poles_rad_s)}")
            if any(i >= model.n for i in cc.obs_measured) or len(cc.obs_measured) > 2:
                raise DimensionError(f"{ch}.obs_measured: expected indices in [0, {model.n}), got {cc.obs_measured!r}")
            dm = discretize_zoh(model, self._dt)
            self.discrete[ch] = dm
            try:
                self.stationary[ch] = stationary_law(dm, cc.q1, cc.r)
                self.observers[ch] = design_observer(model, self._dt, measured=cc.obs_measured,
                                                     poles=cc.obs_poles_rad_s)
                self.compensators[ch] = design_rc(model, cc.rc_f_rad_s[0], self._dt)
            except (ConfigError, DimensionError) as exc:
                raise type(exc)(f"{ch}: {exc}") from exc
            self._shapes.append(ReferenceShape(cc.ref_alpha_1_s, cc.ref_beta, cc.ref_start_fraction,
                                               cc.ref_end_fraction))
        self._touchdown_height = touchdown_height(slope, gear)
        self._ch = [_Channel(self.observers[ch], self.compensators[ch]) for ch in CHANNELS]
        self._ticks, self._frac = delay_taps(config.latency_s, self._dt)
        self._rc_enabled = config.rc_enabled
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
        return self._touchdown_height

    @property
    def rc_enabled(self) -> bool:
        """Whether the RC output is added to the LQT input (the RC always runs)."""
        return self._rc_enabled

    @rc_enabled.setter
    def rc_enabled(self, value: bool) -> None:
        self._rc_enabled = bool(value)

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
        self._t0 = 0.0
        self._n = 0
        self._yaw_raw = 0.0
        self._yaw_unw = 0.0
        self._idx = 0
        zero = (0.0,) * 8
        self._hist: deque[tuple[float, ...]] = deque([zero] * (self._ticks + 2), maxlen=self._ticks + 2)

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

    def _install(self, plans: tuple[LqtPlan, ...], t0: float, n: int) -> None:
        for c, p in zip(self._ch, plans):
            c.load(p)
        self._lqt = plans
        self._t0 = t0
        self._n = n

    def hold(self, estimate: StateEstimate, *, level: bool = True, t_s: float = 0.0) -> None:
        """Hold (hover) at the estimate's height and yaw; attitude level (or current if ``level=False``).

        Cancels a landing plan. Does not touch the filters.
        """
        self._check_estimate(estimate, "hold")
        h, r, p, y = self._outputs(estimate)
        if level:
            r = p = 0.0
        target = (h, r, p, y)
        cfg = self._config
        plans = tuple(hold_plan(self.discrete[ch], cfg.channel(ch).q1, cfg.channel(ch).r, [target[i]], t_s,
                                stationary=self.stationary[ch])
                      for i, ch in enumerate(CHANNELS))
        self._plan = None
        self._install(plans, float(t_s), 0)

    def plan(self, estimate: StateEstimate, t0_s: float) -> LandingPlan:
        """Plan the landing from the estimate's outputs, starting at ``t0_s``, and sweep the LQT.

        The reference runs from the current outputs (height, roll, pitch, yaw) to the touchdown
        target (touchdown height, slope roll/pitch, yaw target) over ``[t0, t0 + N dt]``,
        ``N = round(duration_s / dt)``, with leg clearance kept (see :mod:`.reference`). Before
        ``t0`` the controller holds ``yhat(t0)``. Filters are not reset (warm start).

        Raises
        ------
        PlanError
            Invalid estimate, non-finite ``t0_s``, or leg clearance infeasible from this state.
        """
        self._check_estimate(estimate, "plan")
        if not math.isfinite(t0_s):
            raise PlanError(f"plan.t0_s: expected finite, got {t0_s!r}")
        y0 = self._outputs(estimate)
        n = self._n_steps
        dur = n * self._dt
        cfg = self._config
        ref = plan_landing_reference(y0, self._slope, self._gear, float(t0_s), dur, self._shapes,
                                     margin_m=cfg.clearance_margin_m)
        t = t0_s + self._dt * np.arange(n + 1)
        yr, _, _ = ref.evaluate(t)
        plans = tuple(sweep(self.discrete[ch], cfg.channel(ch).q1, cfg.channel(ch).s1, cfg.channel(ch).r,
                            yr[:, i], float(t0_s), stationary=self.stationary[ch])
                      for i, ch in enumerate(CHANNELS))
        lp = LandingPlan(ref, plans, check_clearance(ref, self._slope, self._gear))
        self._plan = lp
        self._install(plans, float(t0_s), n)
        return lp

    def predicted_touchdown_error(self) -> tuple[float, float, float, float] | None:
        """Nominal (linear-model) prediction of ``y(tf) - yd`` from the current observer state.

        None while holding (no landing plan) or before the first tick.
        """
        if self._plan is None or not self._init:
            return None
        yd = self._plan.reference.yd
        return tuple(c.predict_terminal(self._idx) - yd[i] for i, c in enumerate(self._ch))  # type: ignore[return-value]

    # ------------------------------------------------------------------ hot path
    def _warm_start(self, est: StateEstimate) -> None:
        rd = est.rates_frd_rad_s
        roll, pitch = est.roll_rad, est.pitch_rad
        sr, cr = math.sin(roll), math.cos(roll)
        cp = math.cos(pitch)
        if abs(cp) < 1e-3:
            cp = math.copysign(1e-3, cp)
        w = rd[1] * sr + rd[2] * cr
        droll = rd[0] + w * math.sin(pitch) / cp
        dpitch = rd[1] * cr - rd[2] * sr
        dyaw = w / cp
        self._yaw_raw = self._yaw_unw = est.yaw_rad
        ch = self._ch
        ch[0].warm(est.height_m, est.vz_up_m_s, est.height_m)
        ch[1].warm(roll, droll, roll)
        ch[2].warm(pitch, dpitch, pitch)
        ch[3].warm(est.yaw_rad, dyaw, est.yaw_rad)
        self._init = True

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
        roll = est.roll_rad
        pitch = est.pitch_rad
        yaw = est.yaw_rad
        height = est.height_m
        vz = est.vz_up_m_s
        isf = math.isfinite
        ok = (est.valid and isf(height) and isf(vz) and isf(roll) and isf(pitch) and isf(yaw)
              and isf(rates[0]) and isf(rates[1]) and isf(rates[2]))
        if not self._init:
            if not ok:
                return self._failsafe(t_s)
            self._warm_start(est)
            if self._lqt is None:
                self.hold(est, t_s=t_s if isf(t_s) else 0.0)
            first = True
        else:
            first = False
        ch0, ch1, ch2, ch3 = self._ch

        # measurements
        if ok:
            sr, cr = math.sin(roll), math.cos(roll)
            cp = math.cos(pitch)
            if -1e-3 < cp < 1e-3:
                cp = 1e-3 if cp >= 0.0 else -1e-3
            w = rates[1] * sr + rates[2] * cr
            droll = rates[0] + w * math.sin(pitch) / cp
            dpitch = rates[1] * cr - rates[2] * sr
            dyaw = w / cp
            yaw_u = self._yaw_unw + math.remainder(yaw - self._yaw_raw, _TWO_PI)
            self._yaw_raw = yaw
            self._yaw_unw = yaw_u
        else:
            yaw_u = self._yaw_unw

        # observer + RC updates with the input the plant got over the last period
        if not first:
            hist = self._hist
            fr = self._frac
            a = hist[1]
            if fr:
                b = hist[0]
                g = 1.0 - fr
                ua = (g * a[0] + fr * b[0], g * a[1] + fr * b[1], g * a[2] + fr * b[2], g * a[3] + fr * b[3],
                      g * a[4] + fr * b[4], g * a[5] + fr * b[5], g * a[6] + fr * b[6], g * a[7] + fr * b[7])
            else:
                ua = a
            if ok:
                ch0.update(height, vz, height, ua[4], ua[0])
                ch1.update(roll, droll, roll, ua[5], ua[1])
                ch2.update(pitch, dpitch, pitch, ua[6], ua[2])
                ch3.update(yaw_u, dyaw, yaw_u, ua[7], ua[3])
            else:
                ch0.predict(ua[4])
                ch1.predict(ua[5])
                ch2.predict(ua[6])
                ch3.predict(ua[7])

        # plan index
        if isf(t_s):
            i = int(round((t_s - self._t0) / self._dt)) + 1
            if i < 0:
                i = 0
            elif i > self._n + 1:
                i = self._n + 1
            self._idx = i
        else:
            i = self._idx

        # LQT law
        u0a = ch0.ff[i] - ch0.k1[i] * ch0.x1 - ch0.k2[i] * ch0.x2
        u0b = ch1.ff[i] - ch1.k1[i] * ch1.x1 - ch1.k2[i] * ch1.x2
        u0c = ch2.ff[i] - ch2.k1[i] * ch2.x1 - ch2.k2[i] * ch2.x2
        u0d = ch3.ff[i] - ch3.k1[i] * ch3.x1 - ch3.k2[i] * ch3.x2
        va, vb, vc, vd = ch0.vr, ch1.vr, ch2.vr, ch3.vr
        if self._rc_enabled:
            ua_, ub_, uc_, ud_ = u0a + va, u0b + vb, u0c + vc, u0d + vd
        else:
            va = vb = vc = vd = 0.0
            ua_, ub_, uc_, ud_ = u0a, u0b, u0c, u0d

        if ok:
            o = actuate_raw(ua_, ub_, uc_, ud_, roll, pitch, self._hover, self._limits)
        else:  # attitude from the observer's prediction
            o = actuate_raw(ua_, ub_, uc_, ud_, ch1.x1, ch2.x1, self._hover, self._limits)
        self._hist.append((o[4], o[5], o[6], o[7], o[4] - va, o[5] - vb, o[6] - vc, o[7] - vd))
        sp = RateThrustSetpoint(o[0], o[1], o[2], o[3])
        n = self._n
        diag = Diagnostics(
            t_s, i, PHASE_BEFORE if i == 0 or n == 0 else (PHASE_AFTER if i > n else PHASE_TRACKING), ok,
            (height, roll, pitch, yaw_u),
            (ch0.yr[i], ch1.yr[i], ch2.yr[i], ch3.yr[i]),
            (ch0.x1, ch0.x2, ch1.x1, ch1.x2, ch2.x1, ch2.x2, ch3.x1, ch3.x2),
            (u0a, u0b, u0c, u0d), (va, vb, vc, vd), (-ch0.vr, -ch1.vr, -ch2.vr, -ch3.vr),
            (ua_, ub_, uc_, ud_), (o[4], o[5], o[6], o[7]), (o[8], o[9], o[10], o[11]), self._rc_enabled)
        return sp, diag

    def _failsafe(self, t_s: float) -> tuple[RateThrustSetpoint, Diagnostics]:
        """No valid estimate yet: hover thrust (level-assumed), zero rates; filters stay uninitialised."""
        o = actuate_raw(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, self._hover, self._limits)
        nan4 = (math.nan,) * 4
        z4 = (0.0,) * 4
        diag = Diagnostics(t_s, 0, PHASE_BEFORE, False, nan4, nan4, (math.nan,) * 8, z4, z4, z4, z4,
                           (o[4], o[5], o[6], o[7]), (o[8], o[9], o[10], o[11]), self._rc_enabled)
        return RateThrustSetpoint(o[0], o[1], o[2], o[3]), diag
