"""Configuration of the landing controller: frozen dataclasses, validated once at construction.

Everything here is plain data (floats, ints, tuples) so a config can be read from TOML, compared and
hashed. Matrices (weights) are accepted as scalars, nested sequences or arrays and normalised to
tuples of tuples of float. Checks that need the channel models (controllability, observability,
weight shapes against the model, minimum phase) are done when the :class:`~.pipeline.Controller` is
built, and also raise :class:`~companion.errors.ConfigError` / :class:`~companion.errors.DimensionError`
naming the parameter.

Channels are always ordered ``("height", "roll", "pitch", "yaw")`` (:data:`CHANNELS`).

Weights follow the paper's continuous cost (12): ``q1``, ``r`` are cost *densities* per second and
``s1`` is the terminal weight; the discrete sweep multiplies ``q1`` and ``r`` by the loop period (a
Riemann sum of (12)), so the weights keep their meaning when the loop rate changes.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Union

import numpy as np

from companion.errors import CompanionError, ConfigError, DimensionError

__all__ = [
    "CHANNELS",
    "Matrix",
    "PlanError",
    "VehicleParams",
    "ChannelConfig",
    "ActuationLimits",
    "LateralConfig",
    "ControllerConfig",
    "as_matrix",
    "paper_vehicle",
    "default_config",
]

CHANNELS: tuple[str, str, str, str] = ("height", "roll", "pitch", "yaw")

Matrix = tuple[tuple[float, ...], ...]
MatrixLike = Union[float, int, Sequence, np.ndarray]


class PlanError(CompanionError, ValueError):
    """A landing plan cannot be made from this state (non-finite estimate, leg clearance infeasible).

    Defined here because ``companion/errors.py`` is shared; the lead may move it there.
    """


def _finite(name: str, value: float) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{name}: expected a number, got {value!r}") from exc
    if not math.isfinite(v):
        raise ConfigError(f"{name}: expected a finite number, got {v!r}")
    return v


def _positive(name: str, value: float) -> float:
    v = _finite(name, value)
    if v <= 0.0:
        raise ConfigError(f"{name}: expected > 0, got {v!r}")
    return v


def _nonneg(name: str, value: float) -> float:
    v = _finite(name, value)
    if v < 0.0:
        raise ConfigError(f"{name}: expected >= 0, got {v!r}")
    return v


def _tuple_of(name: str, value: Sequence[float], n: int, check) -> tuple[float, ...]:
    try:
        seq = tuple(value)
    except TypeError as exc:
        raise DimensionError(f"{name}: expected a sequence of {n} numbers, got {value!r}") from exc
    if len(seq) != n:
        raise DimensionError(f"{name}: expected {n} values instead of {len(seq)}")
    return tuple(check(f"{name}[{i}]", v) for i, v in enumerate(seq))


def as_matrix(name: str, value: MatrixLike, *, shape: tuple[int, int] | None = None) -> Matrix:
    """Normalise a scalar / nested sequence / array to a finite 2-D matrix (tuple of tuples).

    Parameters
    ----------
    name : str
        Parameter name used in error messages.
    value : float or (r, c) array_like
        A scalar means a (1, 1) matrix.
    shape : (int, int), optional
        Expected shape.

    Raises
    ------
    DimensionError
        Not 2-D (after scalar promotion) or not of ``shape``.
    ConfigError
        Non-numeric or non-finite entries.
    """
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{name}: expected a numeric matrix, got {value!r}") from exc
    if arr.ndim == 0:
        arr = arr.reshape(1, 1)
    if arr.ndim != 2:
        raise DimensionError(f"{name}: expected a 2-D matrix, got an array of shape {arr.shape}")
    if shape is not None and arr.shape != tuple(shape):
        raise DimensionError(f"{name}: expected shape {tuple(shape)} instead of {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ConfigError(f"{name}: expected finite entries, got {arr.tolist()}")
    return tuple(tuple(float(x) for x in row) for row in arr)


def _check_symmetric_definite(name: str, m: Matrix, *, strict: bool) -> None:
    arr = np.array(m, dtype=float)
    if arr.shape[0] != arr.shape[1]:
        raise DimensionError(f"{name}: expected a square matrix instead of shape {arr.shape}")
    scale = max(1.0, float(np.max(np.abs(arr))))
    if not np.allclose(arr, arr.T, rtol=0.0, atol=1e-12 * scale):
        raise ConfigError(f"{name}: expected a symmetric matrix, got {arr.tolist()}")
    eig = np.linalg.eigvalsh(0.5 * (arr + arr.T))
    if strict and not np.all(eig > 0.0):
        raise ConfigError(f"{name}: expected a positive definite matrix, eigenvalues {eig.tolist()}")
    if not strict and not np.all(eig >= -1e-12 * scale):
        raise ConfigError(f"{name}: expected a positive semi-definite matrix, eigenvalues {eig.tolist()}")


@dataclass(frozen=True, slots=True)
class VehicleParams:
    """Airframe parameters the channel models are built from.

    Give exactly one of ``hover_thrust_norm`` and ``max_thrust_n``; the other is derived from
    ``mass_kg * g_m_s2 = hover_thrust_norm * max_thrust_n`` (thrust linear in the command,
    PX4 ``THR_MDL_FAC = 0``).

    Attributes
    ----------
    mass_kg : float
        Take-off mass, kg.
    hover_thrust_norm : float or None
        Collective ``thrust_norm`` (0..1) that hovers the level vehicle.
    max_thrust_n : float or None
        Total thrust at ``thrust_norm = 1``, N.
    rate_tau_s : (3,) tuple of float
        Time constant of PX4's body-rate loop per axis (roll, pitch, yaw), s (rate-interface model).
    arm_length_m : float
        Rotor arm ``l`` (rotor to CoM), m (torque model, eq. 3).
    inertia_kg_m2 : (3,) tuple of float
        ``(Ix, Iy, Iz)``, kg m^2 (torque model).
    g_m_s2 : float
        Gravity, m/s^2.
    """

    mass_kg: float
    hover_thrust_norm: float | None = None
    max_thrust_n: float | None = None
    rate_tau_s: tuple[float, float, float] = (0.05, 0.05, 0.05)
    arm_length_m: float = 0.25
    inertia_kg_m2: tuple[float, float, float] = (0.03, 0.03, 0.05)
    g_m_s2: float = 9.80665

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        set_(self, "mass_kg", _positive("vehicle.mass_kg", self.mass_kg))
        set_(self, "g_m_s2", _positive("vehicle.g_m_s2", self.g_m_s2))
        set_(self, "arm_length_m", _positive("vehicle.arm_length_m", self.arm_length_m))
        set_(self, "rate_tau_s", _tuple_of("vehicle.rate_tau_s", self.rate_tau_s, 3, _positive))
        set_(self, "inertia_kg_m2", _tuple_of("vehicle.inertia_kg_m2", self.inertia_kg_m2, 3, _positive))
        if (self.hover_thrust_norm is None) == (self.max_thrust_n is None):
            raise ConfigError("vehicle.hover_thrust_norm / vehicle.max_thrust_n: give exactly one of them")
        weight = self.mass_kg * self.g_m_s2
        if self.hover_thrust_norm is not None:
            h = _finite("vehicle.hover_thrust_norm", self.hover_thrust_norm)
            if not 0.0 < h < 1.0:
                raise ConfigError(f"vehicle.hover_thrust_norm: expected in (0, 1), got {h!r}")
            set_(self, "hover_thrust_norm", h)
        else:
            t = _positive("vehicle.max_thrust_n", self.max_thrust_n)
            if t <= weight:
                raise ConfigError(f"vehicle.max_thrust_n: {t!r} N cannot lift the weight {weight:.4g} N")
            set_(self, "max_thrust_n", t)

    @property
    def hover_thrust(self) -> float:
        """Hover ``thrust_norm`` (level), derived if not given."""
        if self.hover_thrust_norm is not None:
            return self.hover_thrust_norm
        return self.mass_kg * self.g_m_s2 / self.max_thrust_n

    @property
    def max_thrust(self) -> float:
        """Total thrust at ``thrust_norm = 1``, N, derived if not given."""
        if self.max_thrust_n is not None:
            return self.max_thrust_n
        return self.mass_kg * self.g_m_s2 / self.hover_thrust_norm

    @property
    def thrust_gain_m_s2(self) -> float:
        """``T_max / m``: vertical acceleration per unit ``thrust_norm`` at level attitude, m/s^2."""
        return self.max_thrust / self.mass_kg


@dataclass(frozen=True, slots=True)
class ChannelConfig:
    """Per-channel design parameters (LQT weights, RC bandwidth, reference shape, observer).

    Attributes
    ----------
    q1 : (m, m) matrix
        Output tracking-error weight of (12) (positive definite), per second; unit 1/(y unit)^2/s.
    s1 : (m, m) matrix
        Terminal weight of (12) (positive semi-definite); unit 1/(y unit)^2.
    r : (p, p) matrix
        Input weight of (12) (positive definite), per second; unit 1/(u unit)^2/s.
    rc_f_rad_s : float or (p,) tuple
        Robust filter bandwidth ``f`` of (20) per input, rad/s (> 0). Pitfall 6: about 4x the
        tracking bandwidth.
    ref_alpha_1_s : float
        Sigmoid steepness ``alpha`` of the reference, 1/s (> 0).
    ref_beta : float
        Sigmoid shift ``beta`` (dimensionless); the mid-point sits at ``t_mid + beta/alpha``, so
        ``beta > 0`` makes the transition later.
    ref_start_fraction, ref_end_fraction : float
        The transition runs over ``[t0 + start*T, t0 + end*T]`` with ``T = tf - t0``;
        ``0 <= start < end <= 1``. Before it the reference equals the start value, after it the
        target.
    obs_measured : tuple of int
        Indices of the model states the observer measures (rows of the identity), e.g. ``(0, 1)``
        for (position, rate), ``(0,)`` for the paper's position-only measurement.
    obs_poles_rad_s : tuple of float
        Continuous observer poles (real, < 0), one per state, rad/s; ``A - H C`` gets these.
    """

    q1: MatrixLike
    s1: MatrixLike
    r: MatrixLike
    rc_f_rad_s: float | tuple[float, ...]
    ref_alpha_1_s: float
    ref_beta: float = 0.0
    ref_start_fraction: float = 0.0
    ref_end_fraction: float = 1.0
    obs_measured: tuple[int, ...] = (0, 1)
    obs_poles_rad_s: tuple[float, ...] = (-30.0, -40.0)
    name: str = field(default="channel", compare=False)

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        n = self.name
        q1 = as_matrix(f"{n}.q1", self.q1)
        s1 = as_matrix(f"{n}.s1", self.s1)
        r = as_matrix(f"{n}.r", self.r)
        _check_symmetric_definite(f"{n}.q1", q1, strict=True)
        _check_symmetric_definite(f"{n}.s1", s1, strict=False)
        _check_symmetric_definite(f"{n}.r", r, strict=True)
        if len(s1) != len(q1):
            raise DimensionError(f"{n}.s1: expected shape {(len(q1), len(q1))} (as q1) instead of "
                                 f"{(len(s1), len(s1))}")
        set_(self, "q1", q1)
        set_(self, "s1", s1)
        set_(self, "r", r)
        f = self.rc_f_rad_s
        f_t = (f,) if np.ndim(f) == 0 else tuple(f)
        if len(f_t) != len(r):
            raise DimensionError(f"{n}.rc_f_rad_s: expected {len(r)} values (one per input) instead of {len(f_t)}")
        set_(self, "rc_f_rad_s", tuple(_positive(f"{n}.rc_f_rad_s", v) for v in f_t))
        set_(self, "ref_alpha_1_s", _positive(f"{n}.ref_alpha_1_s", self.ref_alpha_1_s))
        set_(self, "ref_beta", _finite(f"{n}.ref_beta", self.ref_beta))
        a = _finite(f"{n}.ref_start_fraction", self.ref_start_fraction)
        b = _finite(f"{n}.ref_end_fraction", self.ref_end_fraction)
        if not 0.0 <= a < b <= 1.0:
            raise ConfigError(f"{n}.ref_start_fraction/ref_end_fraction: expected 0 <= start < end <= 1, "
                              f"got {a!r}, {b!r}")
        set_(self, "ref_start_fraction", a)
        set_(self, "ref_end_fraction", b)
        meas = tuple(self.obs_measured)
        if not meas or any((not isinstance(i, (int, np.integer))) or i < 0 for i in meas) \
                or len(set(meas)) != len(meas):
            raise ConfigError(f"{n}.obs_measured: expected distinct non-negative state indices, got {meas!r}")
        set_(self, "obs_measured", tuple(int(i) for i in meas))
        poles = tuple(_finite(f"{n}.obs_poles_rad_s", p) for p in self.obs_poles_rad_s)
        if not poles or any(p >= 0.0 for p in poles):
            raise ConfigError(f"{n}.obs_poles_rad_s: expected real poles < 0 (Hurwitz), got {poles!r}")
        set_(self, "obs_poles_rad_s", poles)


@dataclass(frozen=True, slots=True)
class ActuationLimits:
    """Limits applied to what is sent to PX4.

    Attributes
    ----------
    thrust_min_norm, thrust_max_norm : float
        Collective ``thrust_norm`` limits, ``0 <= min < max <= 1``.
    rate_max_frd_rad_s : (3,) tuple of float
        Body-rate setpoint magnitude limits (roll, pitch, yaw), rad/s. PX4 does not clamp offboard
        rate setpoints (MC_*RATE_MAX limit only its attitude controller), so these are the limits.
    min_tilt_cos : float
        Lower bound of ``cos(roll) cos(pitch)`` used in the tilt compensation (and in the inverse
        kinematics), in (0, 1]: 0.5 means tilt compensation saturates at 60 deg of tilt.
    """

    thrust_min_norm: float = 0.05
    thrust_max_norm: float = 0.95
    rate_max_frd_rad_s: tuple[float, float, float] = (3.5, 3.5, 2.0)
    min_tilt_cos: float = 0.5

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        lo = _finite("limits.thrust_min_norm", self.thrust_min_norm)
        hi = _finite("limits.thrust_max_norm", self.thrust_max_norm)
        if not 0.0 <= lo < hi <= 1.0:
            raise ConfigError(f"limits.thrust_min_norm/thrust_max_norm: expected 0 <= min < max <= 1, "
                              f"got {lo!r}, {hi!r}")
        set_(self, "thrust_min_norm", lo)
        set_(self, "thrust_max_norm", hi)
        set_(self, "rate_max_frd_rad_s",
             _tuple_of("limits.rate_max_frd_rad_s", self.rate_max_frd_rad_s, 3, _positive))
        c = _finite("limits.min_tilt_cos", self.min_tilt_cos)
        if not 0.0 < c <= 1.0:
            raise ConfigError(f"limits.min_tilt_cos: expected in (0, 1], got {c!r}")
        set_(self, "min_tilt_cos", c)


@dataclass(frozen=True, slots=True)
class LateralConfig:
    """Horizontal position/velocity control coupled to roll and pitch (issue 7, :mod:`.lateral`).

    Weights are cost densities per second (like :class:`ChannelConfig`), terminal weights plain.
    Deviations are from the planned trajectory; one set for both horizontal axes.

    Attributes
    ----------
    q_pos_1_m2_s, q_vel_1_m2_s3 : float
        Running weights on position (1/m^2/s) and velocity (s/m^2) deviation.
    q_att_1_rad2_s : float
        Running weight on the attitude deviation before the attitude matches the slope, 1/rad^2/s.
    q_att_matched_1_rad2_s : float
        The same over the matched window (keeps the gear parallel; the plan has done the work).
    q_rate_s_rad2 : float
        Running weight on the attitude-rate deviation, s/rad^2.
    r_s_rad2 : float
        Weight on the rate-command deviation, s/rad^2.
    s_pos_1_m2, s_vel_s2_m2, s_att_1_rad2, s_rate_s2_rad2 : float
        Terminal weights at ``tf``: landing-point error, velocity (along-slope speed), attitude,
        attitude rate.
    correction_deadline_s : float
        The landing-point and velocity weights act on the state this long before the attitude
        match; from then on the attitude has ``q_att_matched`` (>= 0, s).
    max_correction_tilt_rad : float
        Tilt budget of the landing-point and velocity correction, rad (> 0; ``inf``: unbounded): the
        law acts on the part of the deviation from the plan that it corrects with at most this
        much attitude away from the planned one (:func:`~.lateral.correction_tilt`, from the
        law's own closed loop); the rest is accepted as an offset that coasts as the vehicle would
        without attitude change (a reference governor, :meth:`~.channels.LateralAxis.bounded_correction`),
        and the landing point and along-slope speed give way instead of the attitude. The terminal weights make a deviation found late cost a large
        tilt: on PX4 SIH, whose EKF velocity is 0.3-0.5 m/s off the truth and off its own position
        for seconds, the law asked 25-35 deg for the 0.2-0.3 m it found in the last second, flew
        14-20 deg and the tracking failsafe (``failsafe.max_attitude_error_deg``, 15 deg) aborted
        3 of 6 default-config landings (0 of 6 with the budget, same machine load, interleaved).
        Default 0.07 rad (4 deg): that failsafe limit less what else moves the attitude off its
        reference on such a vehicle (the EKF's own attitude error, 2-4 deg on SIH; the lateral
        RC's feed-forward as the velocity error changes; the rate loop beyond its model) with
        margin: on SIH the attitude then stayed within 4.6-6.8 deg of its reference. The lockstep
        SITL (exact estimate) asks at most 1.5 deg on 10 deg (seeds 0-9, mismatch none and paper:
        the budget never binds, results bit for bit), 1.4-6.5 deg on 20 deg in 2 m/s wind with
        0.5 m/s gusts (it binds in half the seeds: 10/10 instead of 9/10 landed ok, landing point
        33 vs 30 mm, paper mismatch). To measure it on a vehicle: fly
        ``companion fly`` and read the ``/control/diag`` attitude errors against their reference.
    match_window_s : float
        The attitude equals the slope attitude (rate command 0) over ``[tf - match_window, tf]``, s
        (> 0): the legs stay clear until then (pitfall 12); the approach arrives moving uphill at
        about ``g sin(slope) match_window`` (pitfall 13).
    maneuver_s : float
        Shortest counter-roll manoeuvre before the match, s; lengthened (up to the whole horizon)
        until the rotor limits below hold.
    min_touchdown_sink_m_s : float
        The altitude sigmoid is delayed (its ``beta`` raised) until it descends at least this fast at
        ``tf``, m/s: touchdown timing errors are height errors divided by the sink rate, and the
        along-slope speed grows by ``g sin(slope)`` per second of timing error (pitfall 13).
    excursion_weight : float
        Planner cost of the sideways swoop, ``int (p - p*)^2 dt`` against ``int u'^2 dt``,
        (rad/s^2)^2/m^2 (0: the smoothest manoeuvre, which swoops far).
    max_excursion_m : float
        Largest planned distance from the touchdown point per axis, m: keeps the swoop over the
        slope (a 20 deg patch raised 0.5 m meets the ground 1.37 m downhill) and the rangefinder on
        it. The weight is raised (x4, x16) until the plan fits.
    jerk_weight_s2 : float
        Planner cost of changes of the angular acceleration, ``int u''^2 dt`` against ``int u'^2 dt``,
        s^2 (>= 0): PX4's rate loop (tens of ms of lag) then follows the swing's end with less
        torque.
    max_att_accel_rad_s2 : float
        Largest planned angular acceleration (roll/pitch), rad/s^2: the rotor-torque budget of the
        plan, the rest is left to the feedback and the RC.
    thrust_reserve_norm : float
        Collective thrust the plan leaves below ``limits.thrust_max_norm`` (at the hover thrust the
        height RC measured), normalised.
    predict_extra_delay : bool
        When the controller runs with a latency above ``latency_s`` (the online estimate,
        :meth:`~.pipeline.Controller.set_latency`), the roll and pitch feedback acts on the
        (angle, rate) state predicted that much further ahead (the rate-lag model fed the inputs
        already in the delay line): the loop then sees the delay its gains were tuned for, the
        configured one. Off: the feedback acts on the observer's state (the design without a
        predictor; on the lockstep SITL it oscillates in hover from ~30 ms and diverges at 40 ms).
    thrust_gain_from_hover : bool
        At ``t0`` take the hover thrust the height RC has found (nominal + its correction) as a
        *gain* error of the thrust (mass, rotor coefficient) and scale the height LQT's input by
        ``hover_measured / hover`` (the RC and the observer see the unscaled input). Keeps the
        vertical accelerations of the flare right under a 20-30 % gain error, which the RC would
        otherwise chase with its filter lag.
    drag_1_s : float
        Linear horizontal drag per unit mass, 1/s; default: the paper airframe as the SITL models it
        (0.3 N s/m over 1.6 kg). 0 if unknown: the RC then sees it as a (lagging) disturbance, which
        costs centimetres at the speeds of a 20 deg approach.
    rate_tau_s : (2,) tuple of float or None
        PX4 rate loop (pitch, roll) as the coupled LQT models it: first-order lag after
        ``rate_delay_s`` of dead time, s. None: ``vehicle.rate_tau_s`` and no dead time. Default: the
        first-order + dead-time fit of the SITL's rate loop (``sitl/rate_control.py``: 0.043 s after
        0.022 s); the paper mode keeps ``vehicle.rate_tau_s``.
    rate_delay_s : float
        That dead time, s (>= 0): the planned rate command is sent ``latency_s + rate_delay_s``
        early.
    thrust_delay_s : float
        Extra dead time of the thrust path the height channel's observer and RC see (on top of
        ``latency_s``), s: the SITL's 25 ms motor lag as a dead time. Without it the RC misreads the
        lagging thrust during the flare's falling thrust command (20°: touchdown up to 73 ms late in wind).
    height_q_rate, height_s_rate : float
        Height-rate tracking weight (density, 1/(m/s)^2/s) over the last
        ``height_rate_window_s`` of the plan, and its terminal weight. With the position weight alone,
        the few mm the vehicle lags the plan at the start of the match window (un-modelled thrust
        lag, ground effect, observer bias) are caught in the last 50 ms by a dive (20°: touchdown
        at 0.25 m/s height rate for a 0.14 m/s plan); the rate weight keeps the planned sink rate
        instead, at the price of touching down a few ms later. 0: the plain height sweep.
    height_rate_window_s : float
        That window, s.
    height_q1 : float
        Height tracking weight of the landing plan in the lateral mode, 1/m^2/s (the paper mode keeps
        ``height.q1``): the swoop's vertical drag and the ground effect are disturbances the soft
        paper-mode loop follows too slowly for the touchdown timing (pitfall 13).
    rc_f_rad_s : float
        Bandwidth of the lateral RC (equivalent disturbance acceleration from the measured velocity
        and the thrust direction), rad/s.
    att_rc_f_rad_s : float or None
        Bandwidth ``f`` of the roll and pitch RCs in the lateral mode, rad/s (None: the channels'
        ``rc_f_rad_s``, 30; the paper mode always keeps those). The counter-roll swings the attitude
        at ~1.5 rad/s and stops it ~0.15 s before touchdown; during the swing PX4's rate loop runs
        ahead of the first-order + dead-time model by ~0.1 rad/s, which the RC rightly cancels, but
        that equivalent disturbance vanishes within ~0.1 s when the rate stops. At f = 30 the RC's
        estimate decays too slowly and pulls the attitude ~10 mrad short of the slope through the
        match window (20°, lockstep SITL, mismatch "paper", seeds 0-5: 3.4 -> 1.7 mrad mean at
        touchdown with f = 60; f = 90 landed late, 60 ms mean, and landed_ok 5/6, cause not studied).
    rc_order : int
        Order of its filter ``(f/(s+f))^order``: 1 or 2 (2 keeps velocity noise out).
    obs_pos_std_m, obs_vel_std_m_s : float
        White noise of the position and velocity measurements (PX4's LOCAL_POSITION_NED), m, m/s.
    obs_sample_s : float
        Their sample period, s (100 Hz stream: 0.01).
    obs_accel_std_m_s2_rt_hz : float
        Unknown horizontal acceleration (beyond the thrust direction and the RC's estimate) as white
        noise, m/s^2/sqrt(Hz): the (position, velocity) observer is the steady Kalman filter of these
        noise levels (:func:`~.observer.lqe_gain`).
    s_tf_fraction : float
        The landing-point and velocity weights are applied to the state at the attitude match
        ``tm`` (from there the attitude is held and only the along-slope acceleration acts, so the
        state at ``tf`` follows); this fraction of them also weighs the state at ``tf`` (>= 0).
    plan_iterations : int
        Gauss-Newton iterations of the planner (re-linearisations of the thrust direction).
    """

    q_pos_1_m2_s: float = 4.0
    q_vel_1_m2_s3: float = 1.0
    q_att_1_rad2_s: float = 128.0
    q_att_matched_1_rad2_s: float = 128.0
    q_rate_s_rad2: float = 5.0
    r_s_rad2: float = 1.0
    s_pos_1_m2: float = 2000.0
    s_vel_s2_m2: float = 200.0
    s_att_1_rad2: float = 100.0
    s_rate_s2_rad2: float = 1.0
    correction_deadline_s: float = 0.2
    max_correction_tilt_rad: float = 0.07
    hold_q_pos_1_m2_s: float = 4.0
    hold_q_vel_1_m2_s3: float = 2.0
    hold_q_att_1_rad2_s: float = 10.0
    hold_q_rate_s_rad2: float = 0.1
    hold_r_s_rad2: float = 1.0
    match_window_s: float = 0.15
    maneuver_s: float = 2.5
    min_touchdown_sink_m_s: float = 0.12
    excursion_weight: float = 30.0
    max_excursion_m: float = 1.0
    jerk_weight_s2: float = 0.0
    max_att_accel_rad_s2: float = 8.0
    thrust_reserve_norm: float = 0.08
    thrust_gain_from_hover: bool = True
    predict_extra_delay: bool = True
    drag_1_s: float = 0.19
    rate_tau_s: tuple[float, float] | None = (0.043, 0.043)
    rate_delay_s: float = 0.022
    thrust_delay_s: float = 0.025
    height_q1: float = 400.0
    height_q_rate: float = 3.0
    height_s_rate: float = 0.0
    height_rate_window_s: float = 0.15
    rc_f_rad_s: float = 3.0
    rc_order: int = 2
    att_rc_f_rad_s: float | None = 45.0
    obs_pos_std_m: float = 0.01
    obs_vel_std_m_s: float = 0.02
    obs_sample_s: float = 0.01
    obs_accel_std_m_s2_rt_hz: float = 0.01
    s_tf_fraction: float = 0.0
    plan_iterations: int = 6

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        for nm in ("q_pos_1_m2_s", "q_vel_1_m2_s3", "q_att_1_rad2_s", "q_att_matched_1_rad2_s", "r_s_rad2",
                   "hold_q_pos_1_m2_s", "hold_q_vel_1_m2_s3", "hold_q_att_1_rad2_s", "hold_r_s_rad2",
                   "match_window_s", "maneuver_s", "max_att_accel_rad_s2", "rc_f_rad_s", "obs_pos_std_m",
                   "max_excursion_m", "height_q1",
                   "obs_vel_std_m_s", "obs_sample_s", "obs_accel_std_m_s2_rt_hz"):
            set_(self, nm, _positive(f"lateral.{nm}", getattr(self, nm)))
        for nm in ("q_rate_s_rad2", "s_pos_1_m2", "s_vel_s2_m2", "s_att_1_rad2", "s_rate_s2_rad2",
                   "hold_q_rate_s_rad2", "thrust_reserve_norm", "drag_1_s", "s_tf_fraction",
                   "min_touchdown_sink_m_s", "correction_deadline_s", "excursion_weight", "rate_delay_s", "thrust_delay_s",
                   "height_q_rate", "height_s_rate", "height_rate_window_s",
                   "jerk_weight_s2"):
            set_(self, nm, _nonneg(f"lateral.{nm}", getattr(self, nm)))
        for nm in ("thrust_gain_from_hover", "predict_extra_delay"):
            if not isinstance(getattr(self, nm), (bool, np.bool_)):
                raise ConfigError(f"lateral.{nm}: expected bool, got {getattr(self, nm)!r}")
            set_(self, nm, bool(getattr(self, nm)))
        for nm in ("rc_order", "plan_iterations"):
            v = getattr(self, nm)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ConfigError(f"lateral.{nm}: expected an integer >= 1, got {v!r}")
            set_(self, nm, int(v))
        if self.rate_tau_s is not None:
            set_(self, "rate_tau_s", _tuple_of("lateral.rate_tau_s", self.rate_tau_s, 2, _positive))
        if self.att_rc_f_rad_s is not None:
            set_(self, "att_rc_f_rad_s", _positive("lateral.att_rc_f_rad_s", self.att_rc_f_rad_s))
        if self.rc_order > 2:
            raise ConfigError(f"lateral.rc_order: expected 1 or 2, got {self.rc_order!r}")
        tb = self.max_correction_tilt_rad
        if isinstance(tb, bool) or not isinstance(tb, (int, float, np.floating, np.integer)) or not tb > 0.0:
            raise ConfigError(f"lateral.max_correction_tilt_rad: expected a number > 0 (inf: unbounded), got {tb!r}")
        set_(self, "max_correction_tilt_rad", float(tb))


@dataclass(frozen=True, slots=True)
class ControllerConfig:
    """Everything the :class:`~.pipeline.Controller` needs besides the slope and the gear.

    Attributes
    ----------
    vehicle : VehicleParams
    height, roll, pitch, yaw : ChannelConfig
        Per-channel design; models are PX4 rate-interface models built from ``vehicle``.
    limits : ActuationLimits
    loop_rate_hz : float
        Control loop rate; the discretisation period is ``dt_s = 1 / loop_rate_hz``.
    duration_s : float
        Landing horizon ``tf - t0``, s (> 0, and at least 2 loop periods).
    latency_s : float
        Link latency companion -> PX4 applied to the input fed to the RC and observer, s (>= 0).
        Whole ticks are a delay line; the fractional part interpolates between two ticks.
    rc_enabled : bool
        Add the RC output ``v`` to ``u0`` (False: the RC still runs, for diagnostics, but ``v`` is
        not applied; the paper's comparison).
    clearance_margin_m : float
        Minimum leg clearance (normal distance to the slope) the plan keeps while the attitude is
        not yet matched, m (>= 0).
    max_slope_rad : float
        Largest accepted slope roll/pitch magnitude, rad, in (0, pi/2).
    lateral_enabled : bool
        Control the horizontal position and velocity too (issue 7, :mod:`.lateral`): roll and pitch
        become coupled (position, velocity, angle, rate) channels with the landing point and the
        along-slope speed in the terminal cost, following a planned counter-roll approach; the
        height channel gets the slope rise under the moving vehicle as a known input. False: the
        paper's height + attitude mode, bit-identical to the controller without this option
        (``pos_ned_m`` / ``vel_ned_m_s`` are then ignored).
    lateral : LateralConfig
        Design of the lateral mode.
    """

    vehicle: VehicleParams
    height: ChannelConfig
    roll: ChannelConfig
    pitch: ChannelConfig
    yaw: ChannelConfig
    limits: ActuationLimits = ActuationLimits()
    loop_rate_hz: float = 250.0
    duration_s: float = 4.0
    latency_s: float = 0.010
    rc_enabled: bool = True
    clearance_margin_m: float = 0.01
    max_slope_rad: float = math.radians(35.0)
    lateral_enabled: bool = True
    lateral: LateralConfig = LateralConfig()

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        if not isinstance(self.lateral_enabled, (bool, np.bool_)):
            raise ConfigError(f"lateral_enabled: expected bool, got {self.lateral_enabled!r}")
        set_(self, "lateral_enabled", bool(self.lateral_enabled))
        if not isinstance(self.lateral, LateralConfig):
            raise ConfigError(f"lateral: expected LateralConfig, got {type(self.lateral).__name__}")
        if not isinstance(self.vehicle, VehicleParams):
            raise ConfigError(f"vehicle: expected VehicleParams, got {type(self.vehicle).__name__}")
        for ch in CHANNELS:
            if not isinstance(getattr(self, ch), ChannelConfig):
                raise ConfigError(f"{ch}: expected ChannelConfig, got {type(getattr(self, ch)).__name__}")
        if not isinstance(self.limits, ActuationLimits):
            raise ConfigError(f"limits: expected ActuationLimits, got {type(self.limits).__name__}")
        rate = _positive("loop_rate_hz", self.loop_rate_hz)
        set_(self, "loop_rate_hz", rate)
        dur = _finite("duration_s", self.duration_s)
        if dur <= 0.0:
            raise ConfigError(f"duration_s: tf must be after t0 (duration > 0), got {dur!r}")
        if dur * rate < 2.0:
            raise ConfigError(f"duration_s: expected at least 2 loop periods, got {dur!r} s at {rate!r} Hz")
        set_(self, "duration_s", dur)
        set_(self, "latency_s", _nonneg("latency_s", self.latency_s))
        if self.latency_s * rate > 1000:
            raise ConfigError(f"latency_s: {self.latency_s!r} s is more than 1000 loop periods")
        if not isinstance(self.rc_enabled, (bool, np.bool_)):
            raise ConfigError(f"rc_enabled: expected bool, got {self.rc_enabled!r}")
        set_(self, "rc_enabled", bool(self.rc_enabled))
        set_(self, "clearance_margin_m", _nonneg("clearance_margin_m", self.clearance_margin_m))
        ms = _finite("max_slope_rad", self.max_slope_rad)
        if not 0.0 < ms < math.pi / 2:
            raise ConfigError(f"max_slope_rad: expected in (0, pi/2), got {ms!r}")
        set_(self, "max_slope_rad", ms)

    @property
    def dt_s(self) -> float:
        """Loop period, s."""
        return 1.0 / self.loop_rate_hz

    def channel(self, name: str) -> ChannelConfig:
        """The :class:`ChannelConfig` of channel ``name`` (one of :data:`CHANNELS`)."""
        if name not in CHANNELS:
            raise ConfigError(f"channel: expected one of {CHANNELS}, got {name!r}")
        return getattr(self, name)


def paper_vehicle(hover_thrust_norm: float = 0.5) -> VehicleParams:
    """The paper's simulation airframe (Sec. IV-A): m = 1.6 kg, l = 0.28 m, I = (0.0387, 0.0351, 0.0563).

    The paper gives no rotor limit, so the hover thrust (fraction of full thrust) is a parameter.
    The rate-loop lag is the default 0.05 s.
    """
    return VehicleParams(mass_kg=1.6, hover_thrust_norm=hover_thrust_norm, arm_length_m=0.28,
                         inertia_kg_m2=(0.0387, 0.0351, 0.0563))


def default_config(vehicle: VehicleParams | None = None, **overrides) -> ControllerConfig:
    """Proposed defaults (250 Hz, 4 s horizon, 10 ms latency) for the PX4 rate-interface models.

    Tracking bandwidths (stationary closed-loop poles of the nominal channel models, hover thrust
    0.5, tau 0.05 s): height -3.0 +- 3.0j rad/s (|p| = 4.2), roll/pitch -8.9 and -17.9 rad/s, yaw
    -4.1 and -19.6 rad/s; the RC bandwidths are about 4x the dominant ones (pitfall 6): f = 15
    (height), 30 (roll, pitch), 15 (yaw) rad/s. Nominal linear tracking error of the default
    references: about 1 % of the step (height), 4 % (roll/pitch), 2 % (yaw); terminal error
    below 0.02 % (the terminal weights s1).

    Reference shapes: height over the whole horizon, ``alpha = 10 / T``; roll and pitch over
    ``[0.75 T, 0.95 T]`` with ``alpha = 10 / (0.2 T)``, so the attitude matches the slope 0.2 s
    before touchdown and the height is still above the touchdown height (leg clearance, pitfall 12;
    the planner delays the height descent further if needed). Yaw turns over ``[0, 0.5 T]``.

    Parameters
    ----------
    vehicle : VehicleParams, optional
        Defaults to :func:`paper_vehicle`.
    **overrides
        Any :class:`ControllerConfig` field.
    """
    vehicle = paper_vehicle() if vehicle is None else vehicle
    dur = _finite("duration_s", overrides.get("duration_s", 4.0))
    if dur <= 0.0:
        raise ConfigError(f"duration_s: tf must be after t0 (duration > 0), got {dur!r}")
    height = ChannelConfig(q1=4.0, s1=50.0, r=5.0, rc_f_rad_s=15.0, ref_alpha_1_s=10.0 / dur,
                           obs_measured=(0, 1), obs_poles_rad_s=(-20.0, -25.0), name="height")
    # Late flare: the attitude transition runs over [0.75 T, 0.95 T]. Measured on the SITL (10°,
    # lockstep demo, seed 0): against [0.45 T, 0.85 T] the landing-point error falls from 1.43 m to
    # 0.27 m and the along-slope speed from 2.0 to 0.9 m/s (less time tilted = less drift, pitfall
    # 10), with the same touchdown attitude error (3 mrad). Lateral control is the real cure.
    att_win = 0.20 * dur

    def att(name: str) -> ChannelConfig:
        return ChannelConfig(q1=128.0, s1=400.0, r=1.0, rc_f_rad_s=30.0, ref_alpha_1_s=10.0 / att_win,
                             ref_start_fraction=0.75, ref_end_fraction=0.95,
                             obs_measured=(0, 1), obs_poles_rad_s=(-40.0, -50.0), name=name)

    # Yaw RC at f = 6 rad/s: with f = 15 the yaw loop oscillated with growing amplitude on the SITL
    # (PX4's yaw rate loop is slower, tau ~ 0.16 s, and second order with ~20 % overshoot, which
    # the first-order model misses); at 6 it is steady (lockstep demo, 10 ms latency).
    yaw = ChannelConfig(q1=16.0, s1=100.0, r=1.0, rc_f_rad_s=6.0, ref_alpha_1_s=10.0 / (0.5 * dur),
                        ref_start_fraction=0.0, ref_end_fraction=0.5,
                        obs_measured=(0, 1), obs_poles_rad_s=(-30.0, -40.0), name="yaw")
    kw = dict(vehicle=vehicle, height=height, roll=att("roll"), pitch=att("pitch"), yaw=yaw)
    kw.update(overrides)
    return ControllerConfig(**kw)
