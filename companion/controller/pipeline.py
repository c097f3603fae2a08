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
start to be applied (OFFBOARD): before, PX4 flew and the filters saw inputs that were never applied. ``lateral_enabled = False`` is bit-identical to the controller
without the lateral mode.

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

from companion.controller.actuation import actuate_raw, euler_rates_from_body
from companion.controller.config import CHANNELS, ControllerConfig, PlanError
from companion.controller.lateral import (
    AXES,
    AxisLaw,
    CoupledDiscretisation,
    HoldLaw,
    LateralGeometry,
    LateralPlanResult,
    LawWeights,
    accel_and_slope,
    axis_laws,
    discretise_coupled,
    hold_law,
    hold_rows,
    plan_lateral,
)
from companion.controller.lqt import LqtPlan, StationaryLaw, hold_plan, stationary_law, sweep, sweep_ltv
from companion.controller.models import (
    DiscreteModel,
    LinearModel,
    discretize_zoh,
    rate_interface_models,
    rate_lag_channel,
)
from companion.controller.observer import Observer, design_observer
from companion.controller.reference import (
    ClearanceReport,
    GearGeometry,
    LandingReference,
    ReferenceShape,
    SampledSegment,
    SigmoidSegment,
    Slope,
    check_clearance,
    plan_landing_reference,
    touchdown_height,
)
from companion.controller.robust import RobustCompensator, delay_taps, design_rc, rc_warm_state
from companion.errors import ConfigError, DimensionError
from companion.types import RateThrustSetpoint, StateEstimate

__all__ = ["Controller", "Diagnostics", "LandingPlan", "PlanRequest", "PHASE_BEFORE", "PHASE_TRACKING", "PHASE_AFTER",
           "LATERAL_AXES", "LATERAL_DIAG_FIELDS"]

PHASE_BEFORE = 0    # before t0 (or holding without a plan)
PHASE_TRACKING = 1  # t0 <= t < tf
PHASE_AFTER = 2     # t >= tf

_TWO_PI = 2.0 * math.pi

LATERAL_AXES = AXES
LATERAL_DIAG_FIELDS = ("pos", "vel", "dist_acc", "pos_ref", "thrust_acc")


@dataclass(slots=True)
class Diagnostics:
    """Every internal of one tick, for recording. Channel tuples are ordered (height, roll, pitch, yaw).

    A per-tick record, read-only by convention: not a frozen dataclass, whose ``__init__`` (one
    ``object.__setattr__`` per field) costs 1.7 µs against 0.4 µs here, every tick.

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
    lateral : (10,) tuple of float or None
        Lateral mode only: per axis (forward, right) of the touchdown heading frame, the observer's
        position (m) and velocity (m/s), the RC's disturbance acceleration (m/s^2), the planned
        position (m) and the thrust-direction acceleration used by the RC (m/s^2)
        (:data:`LATERAL_DIAG_FIELDS`).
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
    lateral: tuple[float, ...] | None = None

    def as_dict(self) -> dict[str, float]:
        """Flat ``name -> float`` mapping (e.g. ``"u0.roll"``, ``"x_bar.height.1"``) for a recorder."""
        return self._flat(".")

    def as_flat_dict(self) -> dict[str, float]:
        """:meth:`as_dict` with ``_`` for ``.`` in the names (``u0_roll``: Foxglove message paths)."""
        return self._flat("_")

    def _flat(self, sep: str) -> dict[str, float]:
        lat = self.lateral
        shape = (len(self.y), len(self.y_ref), len(self.u0), len(self.v), len(self.delta_hat), len(self.u_cmd),
                 len(self.u_applied), len(self.x_bar), len(self.saturated), -1 if lat is None else len(lat), sep)
        keys = _DIAG_KEYS.get(shape)
        if keys is None:
            d = self._as_dict_any_shape()
            if shape[:7] != (4,) * 7 or shape[7] != 8 or shape[8] != 4 or shape[9] not in (-1, 10):
                return d if sep == "." else {k.replace(".", sep): v for k, v in d.items()}
            keys = _DIAG_KEYS[shape] = tuple(k.replace(".", sep) for k in d)
        return dict(zip(keys, map(float, (self.t_s, self.plan_index, self.phase, self.estimate_ok, self.rc_enabled,
                                          *self.y, *self.y_ref, *self.u0, *self.v, *self.delta_hat, *self.u_cmd,
                                          *self.u_applied, *self.x_bar, *self.saturated, *(lat or ())))))

    def _as_dict_any_shape(self) -> dict[str, float]:
        """:meth:`as_dict` built name by name (the layout of the usual shapes is cached from it)."""
        out: dict[str, float] = {"t_s": float(self.t_s), "plan_index": float(self.plan_index),
                                 "phase": float(self.phase), "estimate_ok": float(self.estimate_ok),
                                 "rc_enabled": float(self.rc_enabled)}
        for nm in ("y", "y_ref", "u0", "v", "delta_hat", "u_cmd", "u_applied"):
            for ch, val in zip(CHANNELS, getattr(self, nm)):
                out[f"{nm}.{ch}"] = float(val)
        for i, val in enumerate(self.x_bar):
            out[f"x_bar.{CHANNELS[i // 2]}.{i % 2}"] = float(val)
        for ax, val in zip(("thrust", "p", "q", "r"), self.saturated):
            out[f"saturated.{ax}"] = float(val)
        if self.lateral is not None:
            for j, ax in enumerate(LATERAL_AXES):
                for k, nm in enumerate(LATERAL_DIAG_FIELDS):
                    out[f"lateral.{ax}.{nm}"] = float(self.lateral[len(LATERAL_DIAG_FIELDS) * j + k])
        return out


#: :meth:`Diagnostics.as_dict` names of the controller's tuple shapes (lateral mode or not)
_DIAG_KEYS: dict[tuple[int, ...], tuple[str, ...]] = {}


@dataclass(frozen=True, slots=True, eq=False)
class PlanRequest:
    """Everything :meth:`Controller.compute_plan` reads from the controller's changing state.

    Taken by :meth:`Controller.plan_request` on the control thread; the heavy solve then runs from
    it alone (in a worker thread in real time), so the plan is a pure function of the request and
    replays bit for bit.
    """

    estimate: StateEstimate
    t0_s: float
    y0: tuple[float, float, float, float]
    x0: dict[str, tuple[float, float, float, float, float]] | None = None
    hover_eff: float = 0.0


@dataclass(frozen=True, slots=True, eq=False)
class LandingPlan:
    """Result of :meth:`Controller.plan`.

    Attributes
    ----------
    reference : LandingReference
    lqt : (4,) tuple of LqtPlan
    clearance : ClearanceReport
        Leg clearance along the reference.
    lateral : (2,) tuple of AxisLaw or None
        Lateral mode: the coupled laws of the forward (pitch) and right (roll) axes, which replace
        the roll and pitch entries of ``lqt`` (those are then the stationary slope-attitude holds used
        after ``tf``).
    lateral_plan : LateralPlanResult or None
        The planner's result (manoeuvre length, rotor-limit check).
    """

    reference: LandingReference
    lqt: tuple[LqtPlan, ...]
    clearance: ClearanceReport
    lateral: tuple[AxisLaw, AxisLaw] | None = None
    lateral_plan: LateralPlanResult | None = None
    n_steps: int = 0
    hover_eff: float | None = None     # lateral mode: the RC-corrected hover thrust the plan assumed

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


class _LateralAxis:
    """Plain-float (position, velocity) observer + lateral RC + the extra gains of one coupled axis.

    Observer: ``p' = v``, ``v' = -c v + a``, measuring (p, v), input ``a`` = thrust-direction
    acceleration + the RC's disturbance estimate. RC (paper eqs. 16-30 on the velocity channel
    ``v' = -c v + (a + delta)``, filter order 1 or 2): input the thrust-direction acceleration,
    output ``v_rc = -F delta_hat``; ``d_hat = -v_rc`` is the disturbance acceleration (wind) the
    LQT feeds forward through its ``d`` gain.
    """

    __slots__ = ("obs_c", "pred_c", "rc_c", "x1", "x2", "z1", "z2", "m0", "m1", "yp", "vr", "w_prev",
                 "kp", "kv", "kd", "g", "pr", "obs", "rc", "drag")

    def __init__(self, obs: Observer, rc: RobustCompensator, drag: float) -> None:
        self.obs, self.rc, self.drag = obs, rc, float(drag)
        f = float
        self.obs_c = (f(obs.phi[0, 0]), f(obs.phi[0, 1]), f(obs.phi[1, 0]), f(obs.phi[1, 1]),
                      f(obs.g_u[0, 0]), f(obs.g_u[1, 0]),
                      f(obs.g_prev[0, 0]), f(obs.g_prev[0, 1]), f(obs.g_prev[1, 0]), f(obs.g_prev[1, 1]),
                      f(obs.g_next[0, 0]), f(obs.g_next[0, 1]), f(obs.g_next[1, 0]), f(obs.g_next[1, 1]))
        self.pred_c = (f(obs.ad[0, 0]), f(obs.ad[0, 1]), f(obs.ad[1, 0]), f(obs.ad[1, 1]),
                       f(obs.bd[0, 0]), f(obs.bd[1, 0]))
        r = rc.order
        phi = np.zeros((2, 2))
        phi[:r, :r] = rc.phi
        gp, gn, gu, cc = (np.zeros(2) for _ in range(4))
        gp[:r], gn[:r], gu[:r], cc[:r] = rc.g_prev, rc.g_next, rc.g_u, rc.c
        self.rc_c = (f(phi[0, 0]), f(phi[0, 1]), f(phi[1, 0]), f(phi[1, 1]), f(gp[0]), f(gp[1]), f(gn[0]), f(gn[1]),
                     f(gu[0]), f(gu[1]), f(cc[0]), f(cc[1]), f(rc.d_y))
        self.x1 = self.x2 = self.z1 = self.z2 = self.m0 = self.m1 = self.yp = self.vr = self.w_prev = 0.0
        self.kp: list[float] = []
        self.kv: list[float] = []
        self.kd: list[float] = []
        self.g: list[float] = []
        self.pr: list[float] = []

    def load(self, law_gains: np.ndarray, g_acc: np.ndarray, pos_ref: np.ndarray) -> None:
        self.kp = law_gains[:, 0].tolist()
        self.kv = law_gains[:, 1].tolist()
        self.kd = law_gains[:, 4].tolist()
        self.g = np.asarray(g_acc, dtype=float).tolist()
        self.pr = np.asarray(pos_ref, dtype=float).tolist()

    def warm(self, p: float, v: float, w: float) -> None:
        self.x1, self.x2 = p, v
        r = self.rc.order
        z = np.zeros(2)
        z[:r] = rc_warm_state(self.rc, v, self.drag * v)     # steady state with delta_hat = 0
        self.z1, self.z2 = float(z[0]), float(z[1])
        self.m0, self.m1, self.yp, self.w_prev = p, v, v, w
        self.vr = self.rc_c[10] * self.z1 + self.rc_c[11] * self.z2 + self.rc_c[12] * v

    def update(self, p: float, v: float, w: float, use_d: bool) -> None:
        a = 0.5 * (self.w_prev + w)          # thrust-direction acceleration over the last period
        u_obs = a - self.vr if use_d else a
        o11, o12, o21, o22, ou1, ou2, p11, p12, p21, p22, n11, n12, n21, n22 = self.obs_c
        x1, x2, q0, q1 = self.x1, self.x2, self.m0, self.m1
        self.x1 = o11 * x1 + o12 * x2 + ou1 * u_obs + p11 * q0 + p12 * q1 + n11 * p + n12 * v
        self.x2 = o21 * x1 + o22 * x2 + ou2 * u_obs + p21 * q0 + p22 * q1 + n21 * p + n22 * v
        r11, r12, r21, r22, rp1, rp2, rn1, rn2, ru1, ru2, c1, c2, dy = self.rc_c
        z1, z2, yp = self.z1, self.z2, self.yp
        z1, z2 = (r11 * z1 + r12 * z2 + rp1 * yp + rn1 * v + ru1 * a,
                  r21 * z1 + r22 * z2 + rp2 * yp + rn2 * v + ru2 * a)
        self.z1, self.z2 = z1, z2
        self.vr = c1 * z1 + c2 * z2 + dy * v
        self.m0, self.m1, self.yp, self.w_prev = p, v, v, w

    def predict(self, use_d: bool) -> None:
        a11, a12, a21, a22, b1, b2 = self.pred_c
        x1, x2 = self.x1, self.x2
        u = self.w_prev - self.vr if use_d else self.w_prev
        self.x1 = a11 * x1 + a12 * x2 + b1 * u
        self.x2 = a21 * x1 + a22 * x2 + b2 * u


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
        self._lateral = config.lateral_enabled
        if self._lateral:
            self._init_lateral()
        self.reset()

    def _init_lateral(self) -> None:
        """Lateral mode: geometry, coupled discretisations, (p, v) observers, lateral RCs, hold laws."""
        cfg = self._config
        lc = cfg.lateral
        sl = self._slope
        h_n = max(p[2] for p in self._gear.feet_frd_m)
        self.lateral_geometry = LateralGeometry.from_slope(sl.roll_rad, sl.pitch_rad, sl.yaw_rad, h_n)
        g = cfg.vehicle.g_m_s2
        if lc.rate_tau_s is None:
            taus = {"forward": cfg.vehicle.rate_tau_s[1], "right": cfg.vehicle.rate_tau_s[0]}
        else:
            taus = {"forward": lc.rate_tau_s[0], "right": lc.rate_tau_s[1]}
        self.lateral_discrete: dict[str, CoupledDiscretisation] = {}
        self.lateral_observers: dict[str, Observer] = {}
        self.lateral_compensators: dict[str, RobustCompensator] = {}
        self.lateral_hold: dict[str, HoldLaw] = {}
        c = lc.drag_1_s
        pv = LinearModel(np.array([[0.0, 1.0], [0.0, -c]]), np.array([[0.0], [1.0]]), np.array([[1.0, 0.0]]),
                         ("pos_m", "vel_m_s"), ("acc_m_s2",), ("pos_m",))
        vel = LinearModel(np.array([[-c]]), np.array([[1.0]]), np.array([[1.0]]), ("vel_m_s",), ("acc_m_s2",),
                          ("vel_m_s",))
        zero = np.zeros(1)
        for ax in AXES:
            disc = discretise_coupled(self._dt, taus[ax], c)
            self.lateral_discrete[ax] = disc
            try:
                ts = lc.obs_sample_s
                self.lateral_observers[ax] = design_observer(
                    pv, self._dt, measured=(0, 1), process_noise=np.diag([1e-10, lc.obs_accel_std_m_s2_rt_hz ** 2]),
                    meas_noise=np.diag([lc.obs_pos_std_m ** 2 * ts, lc.obs_vel_std_m_s ** 2 * ts]))
                self.lateral_compensators[ax] = design_rc(vel, lc.rc_f_rad_s, self._dt, order=lc.rc_order)
                _, da = accel_and_slope(ax, zero, zero)
                self.lateral_hold[ax] = hold_law(disc, g * float(da[0]),
                                                 (lc.hold_q_pos_1_m2_s, lc.hold_q_vel_1_m2_s3, lc.hold_q_att_1_rad2_s,
                                                  lc.hold_q_rate_s_rad2), lc.hold_r_s_rad2)
            except (ConfigError, DimensionError) as exc:
                raise type(exc)(f"lateral.{ax}: {exc}") from exc
        self._lat = [_LateralAxis(self.lateral_observers[ax], self.lateral_compensators[ax], c) for ax in AXES]
        # attitude channels: the rate loop as the coupled model sees it (lag after a dead time); their
        # observers and RCs get the input delayed by latency + that dead time
        for ax, ch, ci in (("right", "roll", 1), ("forward", "pitch", 2)):
            cc = cfg.channel(ch)
            model = rate_lag_channel(taus[ax], angle=ch)
            try:
                self.models[ch] = model
                self.discrete[ch] = discretize_zoh(model, self._dt)
                self.stationary[ch] = stationary_law(self.discrete[ch], cc.q1, cc.r)
                self.observers[ch] = design_observer(model, self._dt, measured=cc.obs_measured,
                                                     poles=cc.obs_poles_rad_s)
                f_att = cc.rc_f_rad_s[0] if lc.att_rc_f_rad_s is None else lc.att_rc_f_rad_s
                self.compensators[ch] = design_rc(model, f_att, self._dt)
            except (ConfigError, DimensionError) as exc:
                raise type(exc)(f"{ch} (lateral mode): {exc}") from exc
            self._ch[ci] = _Channel(self.observers[ch], self.compensators[ch])
        self._ticks_att, self._frac_att = delay_taps(cfg.latency_s + lc.rate_delay_s, self._dt)
        self._ticks_z, self._frac_z = delay_taps(cfg.latency_s + lc.thrust_delay_s, self._dt)
        try:
            self.lateral_height_stationary = stationary_law(self.discrete["height"], lc.height_q1, cfg.height.r)
        except (ConfigError, DimensionError) as exc:
            raise type(exc)(f"lateral.height_q1: {exc}") from exc
        n = self.lateral_geometry.n_up
        self._lat_nh = (n[0], n[1], n[2])
        self._gain_z = cfg.vehicle.thrust_gain_m_s2
        self._lat_cs = (math.cos(sl.yaw_rad), math.sin(sl.yaw_rad))
        self._lat_g = g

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
    #: Lateral mode: a hold (no plan) holds the landing point, or the point this far from the current
    #: position towards it, m.
    HOLD_REACH_M = 0.5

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
        zero = (0.0,) * 8
        depth = self._ticks + 2 if not self._lateral else max(self._ticks, self._ticks_att, self._ticks_z) + 2
        self._hist: deque[tuple[float, ...]] = deque([zero] * depth, maxlen=depth)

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
            for law, ch, lat in zip(lateral, (self._ch[2], self._ch[1]), self._lat):
                ch.k1 = law.gains[:, 2].tolist()
                ch.k2 = law.gains[:, 3].tolist()
                ch.ff = law.ff.tolist()
                ch.yr = law.angle_ref.tolist()
                lat.load(law.gains, law.g_acc, law.pos_ref)
        self._lqt = plans
        self._lateral_laws = lateral
        self._t0 = t0
        self._n = n

    def _lateral_state(self, est: StateEstimate) -> dict[str, tuple[float, float, float, float, float]]:
        """Initial ``(p, v, angle, rate, d)`` per axis: the filters once warm, else the estimate."""
        if self._init:
            (lf, lr), ch = self._lat, self._ch
            return {"forward": (lf.x1, lf.x2, ch[2].x1, ch[2].x2, -lf.vr),
                    "right": (lr.x1, lr.x2, ch[1].x1, ch[1].x2, -lr.vr)}
        cy, sy = self._lat_cs
        pn, pe = est.pos_ned_m[0], est.pos_ned_m[1]
        vn, ve = est.vel_ned_m_s[0], est.vel_ned_m_s[1]
        dr, dp, _ = euler_rates_from_body(*est.rates_frd_rad_s, est.roll_rad, est.pitch_rad)
        return {"forward": (cy * pn + sy * pe, cy * vn + sy * ve, est.pitch_rad, dp, 0.0),
                "right": (-sy * pn + cy * pe, -sy * vn + cy * ve, est.roll_rad, dr, 0.0)}

    def _lateral_hold_laws(self, p_hold: dict[str, float], angle_ref: tuple[float, float]
                           ) -> tuple[AxisLaw, AxisLaw]:
        """Two-row (pre = post) laws of the position hold at ``p_hold`` per axis."""
        out = []
        g = self._lat_g
        for ax, a_ref in zip(AXES, angle_ref):
            law = self.lateral_hold[ax]
            gains, ff = hold_rows(law, p_hold[ax], g)
            z2 = np.zeros(2)
            out.append(AxisLaw(np.stack([gains, gains]), np.array([ff, ff]), np.array([a_ref, a_ref]),
                               np.full(2, p_hold[ax]), z2, np.full(2, g), np.full(2, law.b)))
        return out[0], out[1]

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
        lateral = None
        if self._lateral:
            # hold over the landing point (the origin of pos_ned_m), at most HOLD_REACH_M from here
            x0 = self._lateral_state(estimate)
            lim = self.HOLD_REACH_M
            p_hold = {ax: min(max(0.0, x0[ax][0] - lim), x0[ax][0] + lim) for ax in AXES}
            lateral = self._lateral_hold_laws(p_hold, (p, r))
        self._plan = None
        self._install(plans, float(t_s), 0, lateral)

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
            return PlanRequest(estimate, float(t0_s), y0)
        hover_eff = self._hover + (self._ch[0].vr if self._init and self._rc_enabled else 0.0)
        return PlanRequest(estimate, float(t0_s), y0, self._lateral_state(estimate), hover_eff)

    def compute_plan(self, req: PlanRequest) -> LandingPlan:
        """Solve the landing plan of a :meth:`plan_request` (heavy: ~5 ms, ~45 ms in lateral mode).

        Reads only the request and the controller's fixed models, writes nothing: safe to run in a
        worker thread while :meth:`step` runs on the control thread.
        """
        n = self._n_steps
        dur = n * self._dt
        cfg = self._config
        t0_s, y0 = req.t0_s, req.y0
        if self._lateral:
            assert req.x0 is not None
            return self._plan_lateral(req.x0, req.hover_eff, t0_s, y0, n, dur)
        ref = plan_landing_reference(y0, self._slope, self._gear, float(t0_s), dur, self._shapes,
                                     margin_m=cfg.clearance_margin_m)
        t = t0_s + self._dt * np.arange(n + 1)
        yr, _, _ = ref.evaluate(t)
        plans = tuple(sweep(self.discrete[ch], cfg.channel(ch).q1, cfg.channel(ch).s1, cfg.channel(ch).r,
                            yr[:, i], float(t0_s), stationary=self.stationary[ch])
                      for i, ch in enumerate(CHANNELS))
        return LandingPlan(ref, plans, check_clearance(ref, self._slope, self._gear), n_steps=n)

    def install_plan(self, lp: LandingPlan) -> None:
        """Make a computed plan the one in force (control thread; O(N) list copies)."""
        self._plan = lp
        if lp.hover_eff is not None and self._config.lateral.thrust_gain_from_hover:
            self._rho = min(max(lp.hover_eff / self._hover, 0.5), 2.0)
        self._install(lp.lqt, lp.t0_s, lp.n_steps, lp.lateral)

    #: Lateral mode: rounds of (lateral plan -> height delay for leg clearance) before giving up on
    #: consistency (the last lateral plan is then used with the last height reference).
    LATERAL_PLAN_ROUNDS = 4

    def _plan_lateral(self, x0: dict[str, tuple[float, float, float, float, float]], hover_eff: float, t0: float,
                      y0: tuple[float, float, float, float], n: int, dur: float) -> LandingPlan:
        """Lateral mode of :meth:`plan`: altitude sigmoid + planned attitude histories + coupled LQTs.

        The height reference is the altitude sigmoid plus the change of the height above the slope
        that the planned horizontal motion causes (:meth:`LateralGeometry.height_offset`), so the
        altitude profile stays the smooth sigmoid whatever the swoop. Rounds: plan the lateral axes
        for the current sigmoid (its ``z''`` scales the thrust direction's acceleration, its sink
        rate sets the touchdown velocity), then let the leg-clearance search delay the sigmoid for
        those attitude histories; repeat with the delayed sigmoid until it no longer changes.
        """
        cfg = self._config
        lc = cfg.lateral
        dt = self._dt
        g = self._lat_g
        geo = self.lateral_geometry
        sh = self._shapes[0]
        h_td = self._touchdown_height
        t = t0 + dt * np.arange(n + 1)
        thrust_limit = cfg.limits.thrust_max_norm - lc.thrust_reserve_norm
        p_star, _ = geo.targets(0.0)
        off0 = float(geo.height_offset(x0["forward"][0], x0["right"][0], p_star))
        beta = self._sink_beta(float(y0[0]) - off0, t0, dur, lc.min_touchdown_sink_m_s)
        ref = None
        res = None
        for _ in range(self.LATERAL_PLAN_ROUNDS):
            hseg = SigmoidSegment(float(y0[0]) - off0, h_td, t0 + sh.start_fraction * dur,
                                  t0 + sh.end_fraction * dur, sh.alpha_1_s, beta)
            _, _, ddz = hseg.evaluate(t)
            _, dz_tf, _ = hseg.evaluate(t0 + dur - 1e-9)
            res = plan_lateral(geo, self.lateral_discrete, g + ddz[:n], float(-dz_tf[0]), x0,
                               dt_s=dt, match_window_s=lc.match_window_s, maneuver_s=lc.maneuver_s,
                               max_accel=lc.max_att_accel_rad_s2, thrust_limit=thrust_limit, hover_eff=hover_eff,
                               g=g, iterations=lc.plan_iterations, excursion_weight=lc.excursion_weight,
                               max_excursion_m=lc.max_excursion_m, jerk_weight_s2=lc.jerk_weight_s2)
            pf, pr = res.plans["forward"], res.plans["right"]
            off = SampledSegment(t0, dt, geo.height_offset(pf.x[:, 0], pr.x[:, 0], p_star))
            att = (SampledSegment(t0, dt, pr.x[:, 2]), SampledSegment(t0, dt, pf.x[:, 2]), t0 + res.k_match * dt)
            ref = plan_landing_reference(y0, self._slope, self._gear, t0, dur, self._shapes,
                                         margin_m=cfg.clearance_margin_m, attitude=att, height_beta=beta,
                                         height_offset=off)
            if ref.height_beta == beta:
                break
            beta = ref.height_beta
        assert ref is not None and res is not None
        yr, _, _ = ref.evaluate(t)
        _, _, ddz = ref.segments[0].base.evaluate(t)
        g_arr = g + ddz[:n]
        plans = []
        for i, ch in enumerate(CHANNELS):
            cc = cfg.channel(ch)
            if ch == "height":
                plans.append(self._height_sweep(ref, t, yr[:, i], t0))
            elif ch == "yaw":
                plans.append(sweep(self.discrete[ch], cc.q1, cc.s1, cc.r, yr[:, i], t0, stationary=self.stationary[ch]))
            else:   # stationary hold of the slope attitude: the law after tf
                plans.append(hold_plan(self.discrete[ch], cc.q1, cc.r, [ref.yd[i]], t0 + dur,
                                       stationary=self.stationary[ch]))
        weights = LawWeights(q=(lc.q_pos_1_m2_s, lc.q_vel_1_m2_s3, lc.q_att_1_rad2_s, lc.q_rate_s_rad2),
                             q_att_matched=lc.q_att_matched_1_rad2_s, r=lc.r_s_rad2,
                             s=(lc.s_pos_1_m2, lc.s_vel_s2_m2, lc.s_att_1_rad2, lc.s_rate_s2_rad2),
                             s_tf_fraction=lc.s_tf_fraction, deadline_steps=int(round(lc.correction_deadline_s / dt)),
                             lead_steps=(cfg.latency_s + lc.rate_delay_s) / dt)
        pre, post, post_ang = [], [], []
        for ax, chi in zip(AXES, (2, 1)):
            st = self.stationary[CHANNELS[chi]]
            a_s = ref.yd[chi]
            post.append((np.array([0.0, 0.0, st.k[0, 0], st.k[0, 1], 0.0]), float(st.ff_per_y[0, 0] * a_s)))
            pre.append(hold_rows(self.lateral_hold[ax], float(x0[ax][0]), g))
            post_ang.append(a_s)
        laws = axis_laws([res.plans[ax] for ax in AXES], [self.lateral_discrete[ax] for ax in AXES], g_arr,
                         weights, pre, post, post_ang)
        lat = (laws[0], laws[1])
        return LandingPlan(ref, tuple(plans), check_clearance(ref, self._slope, self._gear), lat, res,
                           n_steps=n, hover_eff=hover_eff)

    def _height_sweep(self, ref: LandingReference, t: np.ndarray, y_ref: np.ndarray, t0: float) -> LqtPlan:
        """Lateral mode: the height LQT; with ``lateral.height_q_rate`` > 0 it also weights the height-rate
        error against the planned rate over the last ``height_rate_window_s`` (and at ``tf``)."""
        cfg = self._config
        lc = cfg.lateral
        cc = cfg.channel("height")
        dm = self.discrete["height"]
        st = self.lateral_height_stationary
        if lc.height_q_rate == 0.0 and lc.height_s_rate == 0.0:
            return sweep(dm, lc.height_q1, cc.s1, cc.r, y_ref, t0, stationary=st)
        dt = self._dt
        n = len(y_ref) - 1
        _, dyr, _ = ref.evaluate(t)
        x_ref = np.stack([y_ref, dyr[:, 0]], axis=1)
        k_w = int(round(lc.height_rate_window_s / dt))
        q_seq = np.zeros((n, 2, 2))
        q_seq[:, 0, 0] = lc.height_q1 * dt
        if k_w > 0:
            q_seq[max(n - k_w, 0):, 1, 1] = lc.height_q_rate * dt
        s_mat = np.diag([float(np.asarray(cc.s1, dtype=float).reshape(-1)[0]), lc.height_s_rate])
        r_mat = np.asarray(cc.r, dtype=float).reshape(1, 1) * dt
        gains, ff, p0 = sweep_ltv(np.repeat(dm.ad[None], n, axis=0), np.repeat(dm.bd[None], n, axis=0), q_seq,
                                  r_mat, s_mat, x_ref, np.zeros((n, 1)))
        k_inf = st.k[None]
        all_gains = np.concatenate([k_inf, gains, k_inf], axis=0)
        all_ff = np.concatenate([(st.ff_per_y @ y_ref[:1])[None], ff, (st.ff_per_y @ y_ref[-1:])[None]], axis=0)
        yy = y_ref.reshape(-1, 1)
        all_y = np.concatenate([yy[:1], yy[:-1], yy[-1:]], axis=0)
        return LqtPlan(float(t0), dt, n, all_gains, all_ff, all_y, p0, np.zeros(2), st)

    def _sink_beta(self, z0: float, t0: float, dur: float, sink: float) -> float:
        """Smallest height ``beta >= shapes[0].beta`` whose sigmoid descends at least ``sink`` m/s at ``tf``
        (bisection; the sink rate grows with ``beta`` up to the mid-point at ``tf``)."""
        sh = self._shapes[0]
        h_td = self._touchdown_height
        ts, te = t0 + sh.start_fraction * dur, t0 + sh.end_fraction * dur
        b_max = 0.5 * sh.alpha_1_s * (te - ts)

        def rate(beta: float) -> float:
            _, d, _ = SigmoidSegment(z0, h_td, ts, te, sh.alpha_1_s, beta).evaluate(t0 + dur - 1e-9)
            return float(-d[0])

        lo = sh.beta
        if z0 <= h_td or rate(lo) >= sink:
            return lo
        hi = b_max
        if rate(hi) < sink:
            return hi
        for _ in range(40):
            mid = 0.5 * (lo + hi)
            if rate(mid) >= sink:
                hi = mid
            else:
                lo = mid
        return hi

    def predicted_touchdown_error(self) -> tuple[float, float, float, float] | None:
        """Nominal (linear-model) prediction of ``y(tf) - yd`` from the current observer state.

        None while holding (no landing plan) or before the first tick.
        """
        if self._plan is None or not self._init:
            return None
        yd = self._plan.reference.yd
        out = [c.predict_terminal(self._idx) - yd[i] for i, c in enumerate(self._ch)]
        if self._lateral_laws is not None:   # roll / pitch: the coupled axis' nominal closed loop
            for ax, law, lat, chi in zip(AXES, self._lateral_laws, self._lat, (2, 1)):
                ch = self._ch[chi]
                x = np.array([lat.x1, lat.x2, ch.x1, ch.x2, -lat.vr])
                out[chi] = float(self._predict_lateral(law, self.lateral_discrete[ax], x)[2]) - yd[chi]
        return tuple(out)  # type: ignore[return-value]

    def _predict_lateral(self, law: AxisLaw, disc: CoupledDiscretisation, x: np.ndarray) -> np.ndarray:
        """Nominal closed loop of a coupled axis from ``x`` (5,) at the current row to ``tf``."""
        plan = law.plan
        if plan is None:
            return x
        g_off = disc.ad0[:, 4].copy()
        g_off[4] = 0.0                      # the affine term acts like a known acceleration
        for j in range(max(self._idx, 1), law.n_steps + 1):
            b = float(law.b[j])
            u = float(law.ff[j] - law.gains[j] @ x)
            x = disc.ad(b) @ x + disc.bd(b) * u + g_off * float(plan.off[j - 1])
        return x

    def lateral_touchdown_prediction(self) -> dict[str, tuple[float, float]] | None:
        """Lateral mode: predicted ``(position, velocity)`` error at ``tf`` per axis (nominal model)."""
        if self._lateral_laws is None or self._plan is None or not self._init:
            return None
        out = {}
        for ax, law, lat, chi in zip(AXES, self._lateral_laws, self._lat, (2, 1)):
            ch = self._ch[chi]
            x = self._predict_lateral(law, self.lateral_discrete[ax], np.array([lat.x1, lat.x2, ch.x1, ch.x2, -lat.vr]))
            out[ax] = (float(x[0] - law.pos_ref[-1]), float(x[1] - law.vel_ref[-1]))
        return out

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
        if self._lateral:
            m = self._lateral_measure(est, self._lat_g)
            self._lat[0].warm(m[0], m[2], m[4])
            self._lat[1].warm(m[1], m[3], m[5])
        self._init = True

    def rewarm(self, estimate: StateEstimate) -> None:
        """Re-start the observers and RCs from this estimate (steady state, ``delta_hat`` = 0) and clear
        the input delay line; plans and holds are kept.

        For the moment the controller's setpoints start to be applied (PX4 entering OFFBOARD): before
        it, the filters compared the plant with inputs it never got and their disturbance estimates
        are meaningless (in wind, where PX4's hold lets the vehicle drift and the lateral hold keeps
        asking for attitude, they wind up). The RC then converges again during the settle hover
        (pitfall 7).

        Raises
        ------
        PlanError
            Invalid estimate.
        """
        self._check_estimate(estimate, "rewarm")
        zero = (0.0,) * 8
        depth = self._hist.maxlen
        self._hist = deque([zero] * depth, maxlen=depth)
        self._cz = 0.0
        yaw_u = self._outputs(estimate)[3] if self._init else estimate.yaw_rad
        self._warm_start(estimate)
        self._yaw_unw = yaw_u
        self._ch[3].warm(yaw_u, self._ch[3].m1, yaw_u)

    def _lateral_measure(self, est: StateEstimate, g_acc: float) -> tuple[float, float, float, float, float, float]:
        """Heading-frame ``(p_f, p_r, v_f, v_r, a_f, a_r)``: position, velocity and the thrust
        direction's horizontal acceleration ``G (-z_b,h / z_b,d)`` at ``G = g_acc`` for the measured
        attitude (see :mod:`.lateral`)."""
        cy, sy = self._lat_cs
        pn, pe = est.pos_ned_m[0], est.pos_ned_m[1]
        vn, ve = est.vel_ned_m_s[0], est.vel_ned_m_s[1]
        roll, pitch, yaw = est.roll_rad, est.pitch_rad, est.yaw_rad
        sr, cr = math.sin(roll), math.cos(roll)
        sp, cp = math.sin(pitch), math.cos(pitch)
        syw, cyw = math.sin(yaw), math.cos(yaw)
        zn = cr * sp * cyw + sr * syw
        ze = cr * sp * syw - sr * cyw
        zd = cr * cp
        k = -g_acc / (zd if zd > 1e-3 else 1e-3)
        return (cy * pn + sy * pe, -sy * pn + cy * pe, cy * vn + sy * ve, -sy * vn + cy * ve,
                k * (cy * zn + sy * ze), k * (-sy * zn + cy * ze))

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

        # lateral mode: position, velocity, thrust-direction acceleration; the height above the
        # slope changes by c = -(n_h . a_h) / n_d with the horizontal acceleration, a known input of
        # the height channel (its observer, RC and law work on h'' = gain u + c)
        cz_prev = cz_now = 0.0
        if self._lateral:
            lf, lr = self._lat
            use_d = self._rc_enabled
            lat_ok = ok and isf(est.pos_ned_m[0]) and isf(est.pos_ned_m[1]) and isf(est.vel_ned_m_s[0]) \
                and isf(est.vel_ned_m_s[1])
            if lat_ok:
                m = self._lateral_measure(est, lr.g[i])
                af, ar = m[4], m[5]
            else:
                af, ar = lf.w_prev, lr.w_prev
            if use_d:
                af -= lf.vr
                ar -= lr.vr
            cdrag = lf.drag
            if cdrag:
                af -= cdrag * lf.x2
                ar -= cdrag * lr.x2
            nf, nr, nd = self._lat_nh
            cz_now = -(nf * af + nr * ar) / (nd * self._gain_z)
            cz_prev = self._cz
            self._cz = cz_now
            if first:
                cz_prev = cz_now

        # observer + RC updates with the input the plant got over the last period
        if not first:
            hist = self._hist
            fr = self._frac
            if self._lateral:
                a = hist[-1 - self._ticks]
            else:
                a = hist[1]
            if fr:
                b = hist[-2 - self._ticks] if self._lateral else hist[0]
                g = 1.0 - fr
                ua = (g * a[0] + fr * b[0], g * a[1] + fr * b[1], g * a[2] + fr * b[2], g * a[3] + fr * b[3],
                      g * a[4] + fr * b[4], g * a[5] + fr * b[5], g * a[6] + fr * b[6], g * a[7] + fr * b[7])
            else:
                ua = a
            if self._lateral:
                # roll / pitch: their own (longer) delay
                fa = self._frac_att
                a2 = hist[-1 - self._ticks_att]
                if fa:
                    b2 = hist[-2 - self._ticks_att]
                    g2 = 1.0 - fa
                    ua = (ua[0], g2 * a2[1] + fa * b2[1], g2 * a2[2] + fa * b2[2], ua[3],
                          ua[4], g2 * a2[5] + fa * b2[5], g2 * a2[6] + fa * b2[6], ua[7])
                else:
                    ua = (ua[0], a2[1], a2[2], ua[3], ua[4], a2[5], a2[6], ua[7])
                # height: the thrust path's own delay (latency + the motors' lag as a dead time)
                fz = self._frac_z
                a3 = hist[-1 - self._ticks_z]
                if fz:
                    b3 = hist[-2 - self._ticks_z]
                    g3 = 1.0 - fz
                    ua = (g3 * a3[0] + fz * b3[0], ua[1], ua[2], ua[3], g3 * a3[4] + fz * b3[4], ua[5], ua[6], ua[7])
                else:
                    ua = (a3[0], ua[1], ua[2], ua[3], a3[4], ua[5], ua[6], ua[7])
                cz = 0.5 * (cz_prev + cz_now)
                if ok:
                    ch0.update(height, vz, height, ua[4] + cz, ua[0] + cz)
                else:
                    ch0.predict(ua[4] + cz)
            elif ok:
                ch0.update(height, vz, height, ua[4], ua[0])
            else:
                ch0.predict(ua[4])
            if ok:
                ch1.update(roll, droll, roll, ua[5], ua[1])
                ch2.update(pitch, dpitch, pitch, ua[6], ua[2])
                ch3.update(yaw_u, dyaw, yaw_u, ua[7], ua[3])
            else:
                ch1.predict(ua[5])
                ch2.predict(ua[6])
                ch3.predict(ua[7])

        # LQT law
        u0a = ch0.ff[i] - ch0.k1[i] * ch0.x1 - ch0.k2[i] * ch0.x2
        u0b = ch1.ff[i] - ch1.k1[i] * ch1.x1 - ch1.k2[i] * ch1.x2
        u0c = ch2.ff[i] - ch2.k1[i] * ch2.x1 - ch2.k2[i] * ch2.x2
        u0d = ch3.ff[i] - ch3.k1[i] * ch3.x1 - ch3.k2[i] * ch3.x2
        if self._lateral:
            if not first:
                if lat_ok:
                    lf.update(m[0], m[2], m[4], use_d)
                    lr.update(m[1], m[3], m[5], use_d)
                else:
                    lf.predict(use_d)
                    lr.predict(use_d)
            df = -lf.vr if use_d else 0.0
            dr = -lr.vr if use_d else 0.0
            u0c -= lf.kp[i] * lf.x1 + lf.kv[i] * lf.x2 + lf.kd[i] * df
            u0b -= lr.kp[i] * lr.x1 + lr.kv[i] * lr.x2 + lr.kd[i] * dr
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
        if ok:
            o = actuate_raw(ua_, ub_, uc_, ud_, roll, pitch, self._hover, self._limits)
        else:  # attitude from the observer's prediction
            o = actuate_raw(ua_, ub_, uc_, ud_, ch1.x1, ch2.x1, self._hover, self._limits)
        if self._lateral:
            self._hist.append((o[4] - xz, o[5], o[6], o[7], o[4] - va - xz, o[5] - vb, o[6] - vc, o[7] - vd))
        else:
            self._hist.append((o[4], o[5], o[6], o[7], o[4] - va, o[5] - vb, o[6] - vc, o[7] - vd))
        sp = RateThrustSetpoint(o[0], o[1], o[2], o[3])
        n = self._n
        lat_diag = None
        if self._lateral:
            lat_diag = (lf.x1, lf.x2, -lf.vr, lf.pr[i], lf.w_prev, lr.x1, lr.x2, -lr.vr, lr.pr[i], lr.w_prev)
        diag = Diagnostics(
            t_s, i, PHASE_BEFORE if i == 0 or n == 0 else (PHASE_AFTER if i > n else PHASE_TRACKING), ok,
            (height, roll, pitch, yaw_u),
            (ch0.yr[i], ch1.yr[i], ch2.yr[i], ch3.yr[i]),
            (ch0.x1, ch0.x2, ch1.x1, ch1.x2, ch2.x1, ch2.x2, ch3.x1, ch3.x2),
            (u0a, u0b, u0c, u0d), (va, vb, vc, vd), (-ch0.vr, -ch1.vr, -ch2.vr, -ch3.vr),
            (ua_, ub_, uc_, ud_), (o[4], o[5], o[6], o[7]), (o[8], o[9], o[10], o[11]), self._rc_enabled, lat_diag)
        return sp, diag

    def _failsafe(self, t_s: float) -> tuple[RateThrustSetpoint, Diagnostics]:
        """No valid estimate yet: hover thrust (level-assumed), zero rates; filters stay uninitialised."""
        o = actuate_raw(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, self._hover, self._limits)
        nan4 = (math.nan,) * 4
        z4 = (0.0,) * 4
        diag = Diagnostics(t_s, 0, PHASE_BEFORE, False, nan4, nan4, (math.nan,) * 8, z4, z4, z4, z4,
                           (o[4], o[5], o[6], o[7]), (o[8], o[9], o[10], o[11]), self._rc_enabled)
        return RateThrustSetpoint(o[0], o[1], o[2], o[3]), diag
