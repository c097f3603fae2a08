"""Touchdown contact detector: declares ground contact from physical evidence only; pure, no I/O.

The thrust is cut only once contact is *sensed*; a height estimate reaching the planned touchdown
height is not evidence (a gear height typed wrong, a rangefinder offset or a soft surface move the
real ground by centimetres). Evidence, each tick, from what PX4 sends:

(a) supported: the commanded collective thrust is below hover by at least ``thrust_margin``
    (``T cos(tilt) / T_hover <= 1 - thrust_margin``) and yet the IMU's vertical acceleration
    (HIGHRES_IMU specific force rotated by ATTITUDE, plus g) is not negative: in the air that thrust
    accelerates the vehicle down at >= ``(thrust_margin - hover_uncertainty) g`` (the hover thrust
    known to ``hover_uncertainty``, as a fraction); on the ground the normal force cancels it. The
    threshold sits half way: ``acc_up >= -a_support``, ``a_support = (thrust_margin -
    hover_uncertainty) g / 2`` (0.49 m/s^2 with 0.15 / 0.05), ~10 sigma of the 0.05 m/s^2 IMU noise.
    The hover thrust is measured in flight over the last ~0.2 s before the planned touchdown (felt
    thrust x cos(tilt) x g / (g + IMU vertical acceleration)), at touchdown height: its error is
    the ground-effect change over the last centimetres and the thrust model's residual, ~5 %.
(b) stopped: the EKF vertical velocity (LOCAL_POSITION_NED through the height filter) and the
    rangefinder's range rate are both ~0: ``|vz| <= still_speed_m_s`` (0.05 m/s: >= 3 sigma of the
    filtered velocity noise, 0.01-0.015 m/s, and half the slowest sink ``min_sink_m_s`` held before
    contact), ``|range rate| <= 3 sqrt(2) sigma_range / window`` (``range_rate_max_m_s``).
    (a) and (b) together, held for ``confirm_s``, declare contact.
(a') impact: the IMU's vertical acceleration beyond what the thrust felt explains (the mean
    command over ``thrust_lag_s``, the motors low-pass it: ``acc - max(0, ratio - 1) g``) above
    ``a_impact = 2 hover_uncertainty g``: in the air that thrust gives at most ``hover_uncertainty g``; a gear
    stopping ``v`` on stiffness ``k`` decelerates at ~``v sqrt(k / m)`` (0.1 m/s, 1e3 N/m, 1.6 kg:
    2.5 m/s^2; stiffer: more). An impact seen within ``impact_window_s`` replaces (b): (a) held
    for ``confirm_s`` after it declares contact (the KF's velocity rings for ~0.1 s after an impact).
The thrust in (a)/(a') is the largest commanded over the last ``thrust_lag_s`` (link latency + motor
lag: the vehicle still feels the earlier, higher thrust).
(c) PX4's ``landed_state`` (EXTENDED_SYS_STATE) ON_GROUND: PX4's own land detector, with its own
    hysteresis; contact at once.
(d) leg switches, where a vehicle has them (``leg_contact``): contact at once.
(e) fast path, impulse: the vertical velocity change the IMU did not see (LOCAL_POSITION velocity
    ``v(t) - v(t - impulse_window_s)`` minus the integral of the IMU's vertical acceleration between,
    :meth:`~companion.estimation.estimator.Estimator.velocity_impulse`) at least ``impulse_dv_m_s``
    on two consecutive position samples, with the height estimate within ``fast_height_m`` of the
    planned touchdown height: contact at once. Thrust, drag and gusts are forces the IMU feels, so
    in the air this residual is noise only, ``sqrt(2) sigma_v`` (0.028 m/s at 0.02 m/s velocity
    noise); a stiff gear stops the sink between the 50 Hz IMU samples (the four-feet bounce lasts
    ~20 ms at 1e4 N/m per foot), which the IMU misses but the velocity shows: the whole sink
    ``v >= min_sink_m_s``. ``impulse_dv_m_s`` = 0.08 m/s, ~3 sigma per sample and below the slowest
    held sink 0.1 m/s; two independent samples and the height gate make a false fast contact
    ~(2e-3)^2 per sample inside the +-2 cm band, which a sink crosses in <= 0.4 s (20 samples). ``fast_height_m`` (0.02 m):
    the height estimate's error at the touchdown height (rangefinder noise filtered, gear
    compression m g / 4k < 1 mm); with the geometry wrong by more the slow path (a)-(b) decides.
    Delay: the stop (~20 ms) + 2 position samples (``position_period_s``) -> ~40-60 ms.

(f) fast path, hard impact: that unexplained acceleration at least ``hard_impact_m_s2`` (2.5 m/s^2,
    ~0.25 g: 50 sigma of the IMU noise, 5x the hover thrust's error; a stiff gear stopping a
    0.1 m/s sink shows 3-20 m/s^2 in the 50 Hz sample that catches it) with the height estimate
    within ``fast_height_m`` of the touchdown height: contact at once, one IMU sample after the
    contact. In the air only a force the thrust does not make (a collision) gives it.

(g) held: the mean felt thrust at least ``deep_push`` (0.3) below hover and the IMU's vertical
    acceleration averaged over ``support_window_s`` above ``-a_deep_support = -(deep_push -
    hover_uncertainty) g / 2`` (-1.2 m/s^2), with the EKF vertical speed or the range rate at rest,
    held for ``confirm_s``, the push itself held for the whole ``support_window_s`` first (else the
    mean still holds the flare's upward acceleration: PX4 SIH, default config, cut 0.2 s in the
    air at 1.3 m/s). For an IMU far noisier than (a) assumes (vibration; PX4 SIH on the
    ground: +-1-2 m/s^2 per sample) and an EKF velocity that wanders by ~0.1 m/s: in the air that
    push accelerates down at >= 2.5 m/s^2 on average; 10 samples of 1 m/s^2 noise average to
    0.3 m/s^2, so the threshold is ~4 sigma from both sides. It is reached once the sink hold has
    pushed the thrust that far below hover and kept it there for ``support_window_s``: ``t_push``
    grows by ~0.1 s + ``support_window_s`` over (a).

Worst-case detection delay after first contact, sinking at ``v <= max_sink_m_s``:
``t_stop + t_push + confirm_s``. ``t_stop`` = the gear stopping the vehicle, ~4/omega critically
damped, worst with one foot against the whole mass: ``omega = sqrt(k / m)`` (stiffness ``k`` per
foot; 1.6 kg: 50 ms at 1e4 N/m, 160 ms at the 1e3 N/m ``contact_stiffness_n_m`` assumed); ``t_push`` = the height loop bringing the thrust
``thrust_margin`` below hover once the vehicle stopped while its reference keeps sinking (the sink
hold, a PD of bandwidth ``w``: at once ``2 w v / g`` below hover from the damping, then ``w^2 v / g``
more per second; with w = 6 rad/s and v = 0.1 m/s: 0.12 at once, 0.2 after 0.03 s; ``push_time_s``
0.15 s leaves margin for the thrust path's lag);
``confirm_s`` spans 3 IMU samples at 50 Hz (0.06 s). :func:`worst_case_delay_s` evaluates it (the
slow path bounds the fast one, which needs no push and no confirmation).

Fast-path thresholds from the vehicle's own noise (:func:`fast_thresholds`). The fast paths are
armed inside the +-``fast_height_m`` band around the *configured* touchdown height; a gear height or
range offset wrong by more puts that band in the air (PX4 SIH, default config: 12 cm up), and then
only the noise stands between the fast paths and a cut in the air. So during the settle hover
(held, engaged: the vehicle at rest, every cue is noise) the core measures (:class:`NoiseStats`)
the IMU's vertical acceleration's noise from consecutive samples' differences (``sigma^2 =
mean(d^2) / 2`` for white noise; the hover loop's own slower motion cancels in ``d``), its mean (an IMU bias adds to (f) directly), and the velocity impulse of (e):
its rms and the correlation of two consecutive position samples' impulses (``rho``). Each fast path
may fire by noise alone at most ``false_alarm_per_landing`` per landing while the band is crossed at
the slowest held sink: ``N = rate x 2 fast_height_m / min_sink_m_s`` samples (measured rate), so
per sample ``p = false_alarm_per_landing / N``. (f) fires on one sample: ``k = Q^-1(p)``, threshold
``max(hard_impact_m_s2, max(0, mean) + k sigma)``. (e) needs two consecutive samples; for
independent samples (white velocity noise: our SITL, rho ~0.04) that squares ``p``, for a smoothed
EKF velocity (SIH: rho ~0.9) it does not: ``k`` solves the bivariate normal tail
``P(r0 >= k sigma, r1 >= k sigma; rho) = p``, threshold ``max(impulse_dv_m_s, k sigma)``. A stop shows the whole sink speed at contact, which lies in
[``min_sink_m_s``, ``max_sink_m_s``] (planned or held): above ``max_sink_m_s`` no stop could show
above the noise and (e) is off; between, (e) sees the faster stops and the slow path the others.
(It was off above ``min_sink_m_s``: on our SITL's campaign, where gusts and 2x noise raise the impulse
sigma to ~0.05 m/s, that turned (e) off in landings sinking at 0.25 m/s, cut 0.1-0.2 s late and
slid 9-24 cm; campaign runs 1:30 and 1:40.)
Measured (settle hover, 2.5 s): our lockstep SITL: acceleration sigma 0.07-0.13 m/s^2, impulse
0.027-0.032 m/s with rho <= 0.15 -> 2.5 m/s^2 and 0.08-0.09 m/s (30 demo runs); PX4 SIH: 0.92-1.05
m/s^2 and 0.026-0.033 m/s with rho 0.88-0.91 -> (f) at 3.6-4.1 m/s^2, (e) at 0.10-0.12 m/s.
With fewer than ``noise_min_samples`` of a cue the configured thresholds stand. Raising or
disabling a fast path does not lengthen the worst-case delay below: that bound is the slow path's
((a)-(b)); it only gives up the fast cut (6-21 ms after contact on a stiff gear).

No contact: from the moment the planned touchdown is reached, the vehicle keeps sinking at
``v_sink >= min_sink_m_s``; the ground is at most ``height_uncertainty_m`` below the expected
touchdown (gear height, rangefinder offset, slope plane), so contact must come within
``height_uncertainty_m / v_sink + worst_case_delay_s`` (:func:`no_contact_bound_s`); past that the
mission stops and hands the vehicle to PX4 instead of cutting the thrust in the air.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from statistics import NormalDist

from companion.errors import ConfigError

GRAVITY_M_S2 = 9.80665
MAV_LANDED_STATE_ON_GROUND = 1


@dataclass(frozen=True)
class TouchdownConfig:
    """Thresholds of the contact detector and the sink hold (units in the names; see the module doc)."""

    thrust_margin: float = 0.15            # -, thrust below hover (fraction) that counts as pushing down
    hover_uncertainty: float = 0.05        # -, error of the hover thrust measured just before touchdown (fraction)
    still_speed_m_s: float = 0.05          # m/s, |EKF vertical speed| below this = stopped
    range_std_m: float = 0.005             # m, rangefinder noise (sets range_rate_max_m_s)
    range_rate_window_s: float = 0.2       # s, baseline of the rangefinder range rate
    confirm_s: float = 0.06                # s, (a)+(b) held this long = contact (3 IMU samples at 50 Hz)
    arm_height_m: float = 0.1              # m, detector armed within this of the touchdown height (or from tf)
    min_sink_m_s: float = 0.1              # m/s, slowest sink held until contact (> 2 still_speed_m_s)
    max_sink_m_s: float = 0.3              # m/s, fastest sink held until contact
    height_uncertainty_m: float = 0.2      # m, the ground may be this far below the expected touchdown
    contact_stiffness_n_m: float = 1.0e3   # N/m, softest surface per foot assumed for the delay bound
    thrust_lag_s: float = 0.06             # s, commanded -> felt thrust (link latency + PX4 + motor lag)
    impact_window_s: float = 0.2           # s, an impact this recent stands in for "stopped"
    push_time_s: float = 0.15              # s, height loop: stopped -> thrust thrust_margin below hover
    sink_hold_bandwidth_rad_s: float = 6.0  # rad/s, PD of the sink hold (critically damped; push_time_s follows)
    use_landed_state: bool = True          # PX4's EXTENDED_SYS_STATE ON_GROUND counts as contact
    fast_height_m: float = 0.02            # m, fast path (e): |height - touchdown height| within this
    impulse_dv_m_s: float = 0.08           # m/s, fast path (e): velocity change the IMU did not see (~3 sigma, < min_sink_m_s)
    impulse_window_s: float = 0.06         # s, fast path (e): baseline of that change (3 position samples at 50 Hz)
    position_period_s: float = 0.02        # s, LOCAL_POSITION_NED period (50 Hz): the fast path confirms over 2 samples
    hard_impact_m_s2: float = 2.5          # m/s^2, fast path (f): IMU acceleration beyond what the thrust explains (~0.25 g)
    deep_push: float = 0.3                 # -, (g): mean felt thrust this far below hover (fraction) ...
    support_window_s: float = 0.2          # s, (g): ... and the mean IMU vertical acceleration over this window
    false_alarm_per_landing: float = 1.0e-3  # -, chance that noise alone fires fast path (e) or (f) in one landing (sets k sigma)
    noise_min_samples: int = 50            # -, settle-hover samples of a cue (IMU / position) needed to use its measured noise

    def __post_init__(self) -> None:
        def rng(name: str, lo: float, hi: float) -> None:
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and lo < v <= hi):
                raise ConfigError(f"touchdown.{name} = {v!r}: allowed range ({lo}, {hi}]")
        rng("thrust_margin", 0.0, 0.9)
        rng("hover_uncertainty", -1e-12, 0.9)
        rng("still_speed_m_s", 0.0, 1.0)
        rng("range_std_m", 0.0, 0.5)
        rng("range_rate_window_s", 0.0, 2.0)
        rng("confirm_s", 0.0, 2.0)
        rng("arm_height_m", 0.0, 2.0)
        rng("min_sink_m_s", 0.0, 0.3)
        rng("max_sink_m_s", 0.0, 0.3)
        rng("height_uncertainty_m", 0.0, 2.0)
        rng("contact_stiffness_n_m", 0.0, 1e7)
        rng("push_time_s", 0.0, 2.0)
        rng("thrust_lag_s", -1e-12, 1.0)
        rng("impact_window_s", 0.0, 2.0)
        rng("sink_hold_bandwidth_rad_s", 0.5, 30.0)
        rng("fast_height_m", -1e-12, 0.2)
        rng("impulse_dv_m_s", 0.0, 1.0)
        rng("impulse_window_s", 0.0, 1.0)
        rng("position_period_s", 0.0, 1.0)
        rng("hard_impact_m_s2", 0.0, 100.0)
        rng("deep_push", 0.05, 0.9)
        rng("support_window_s", 0.02, 2.0)
        rng("false_alarm_per_landing", 0.0, 0.5)
        if not (isinstance(self.noise_min_samples, int) and 2 <= self.noise_min_samples <= 100000):
            raise ConfigError(f"touchdown.noise_min_samples = {self.noise_min_samples!r}: an integer in [2, 100000]")
        if self.impulse_dv_m_s > self.min_sink_m_s:
            raise ConfigError(f"touchdown.impulse_dv_m_s = {self.impulse_dv_m_s!r} must be <= "
                              f"touchdown.min_sink_m_s = {self.min_sink_m_s!r} (a stop from the slowest "
                              "held sink must show)")
        if self.hover_uncertainty >= self.thrust_margin:
            raise ConfigError(f"touchdown.hover_uncertainty = {self.hover_uncertainty!r} must be < "
                              f"touchdown.thrust_margin = {self.thrust_margin!r} (else thrust below hover "
                              "may still hold the vehicle in the air)")
        if self.min_sink_m_s < 2.0 * self.still_speed_m_s:
            raise ConfigError(f"touchdown.min_sink_m_s = {self.min_sink_m_s!r} must be >= 2 x "
                              f"touchdown.still_speed_m_s = {2.0 * self.still_speed_m_s!r} (a held sink "
                              "must not look stopped)")
        if self.max_sink_m_s < self.min_sink_m_s:
            raise ConfigError("touchdown.max_sink_m_s must be >= touchdown.min_sink_m_s")

    @property
    def a_support_m_s2(self) -> float:
        """(a): vertical acceleration above -this while pushing down = supported by the ground."""
        return 0.5 * (self.thrust_margin - self.hover_uncertainty) * GRAVITY_M_S2

    @property
    def a_deep_support_m_s2(self) -> float:
        """(g): mean vertical acceleration above -this under a deep push = held by the ground."""
        return 0.5 * (self.deep_push - self.hover_uncertainty) * GRAVITY_M_S2

    @property
    def a_impact_m_s2(self) -> float:
        """(a'): vertical acceleration above this with thrust <= hover = the ground decelerating us."""
        return 2.0 * max(self.hover_uncertainty, 0.05) * GRAVITY_M_S2

    @property
    def range_rate_max_m_s(self) -> float:
        """(b): 3 sigma of a range difference over the window."""
        return 3.0 * math.sqrt(2.0) * self.range_std_m / self.range_rate_window_s


def sink_speed(cfg: TouchdownConfig, plan_final_sink_m_s: float) -> float:
    """Sink speed held from the planned touchdown until contact: the plan's, within [min, max]."""
    v = plan_final_sink_m_s if math.isfinite(plan_final_sink_m_s) else cfg.min_sink_m_s
    return min(cfg.max_sink_m_s, max(cfg.min_sink_m_s, v))


def worst_case_delay_s(cfg: TouchdownConfig, mass_kg: float) -> float:
    """Contact -> detection, worst case: the gear stopping the vehicle (one foot against the whole
    mass, critically damped: ``4 / sqrt(k / m)``) + the push + the confirmation."""
    t_stop = 4.0 / math.sqrt(cfg.contact_stiffness_n_m / mass_kg)
    return t_stop + cfg.push_time_s + cfg.confirm_s


def no_contact_bound_s(cfg: TouchdownConfig, v_sink_m_s: float, mass_kg: float) -> float:
    """Longest wait for contact from the expected touchdown before the mission gives up."""
    return cfg.height_uncertainty_m / max(v_sink_m_s, 1e-6) + worst_case_delay_s(cfg, mass_kg)


@dataclass(frozen=True, slots=True)
class NoiseStats:
    """Running sums of the fast paths' cues in the settle hover (see the module doc)."""

    n_acc: int = 0
    acc_sum: float = 0.0          # m/s^2, raw IMU vertical acceleration
    acc_diff_sq: float = 0.0      # (m/s^2)^2, squared differences of consecutive samples
    acc_last: float = math.nan    # m/s^2, the previous sample
    acc_t0_s: float = math.nan
    acc_t1_s: float = math.nan
    n_imp: int = 0
    imp_sq: float = 0.0           # (m/s)^2, impulse r0^2
    imp_prod: float = 0.0         # (m/s)^2, r0 r1 (this and the previous position sample)
    imp_t0_s: float = math.nan
    imp_t1_s: float = math.nan


def add_acc(s: NoiseStats, t_s: float, acc_up_m_s2: float) -> NoiseStats:
    """One IMU sample of the hover's vertical acceleration."""
    if not (math.isfinite(acc_up_m_s2) and math.isfinite(t_s)):
        return s
    if not math.isfinite(s.acc_last):
        return replace(s, acc_last=acc_up_m_s2, acc_t0_s=t_s, acc_t1_s=t_s)
    d = acc_up_m_s2 - s.acc_last
    return replace(s, n_acc=s.n_acc + 1, acc_sum=s.acc_sum + acc_up_m_s2, acc_diff_sq=s.acc_diff_sq + d * d,
                   acc_last=acc_up_m_s2, acc_t1_s=t_s)


def add_impulse(s: NoiseStats, t_s: float, r0_m_s: float, r1_m_s: float) -> NoiseStats:
    """One position sample's velocity impulse ``r0`` and the previous sample's ``r1``."""
    if not (math.isfinite(r0_m_s) and math.isfinite(r1_m_s) and math.isfinite(t_s)):
        return s
    return replace(s, n_imp=s.n_imp + 1, imp_sq=s.imp_sq + r0_m_s * r0_m_s, imp_prod=s.imp_prod + r0_m_s * r1_m_s,
                   imp_t0_s=s.imp_t0_s if math.isfinite(s.imp_t0_s) else t_s, imp_t1_s=t_s)


@dataclass(frozen=True, slots=True)
class FastThresholds:
    """The fast paths' thresholds in force (inf: that path is off) and the noise they come from."""

    hard_impact_m_s2: float
    impulse_dv_m_s: float
    acc_sigma_m_s2: float = math.nan
    acc_mean_m_s2: float = math.nan
    k_acc: float = math.nan
    imp_sigma_m_s: float = math.nan
    imp_rho: float = math.nan
    k_imp: float = math.nan

    def diag(self) -> dict[str, float]:
        return {"td_hard_impact_m_s2": self.hard_impact_m_s2, "td_impulse_dv_m_s": self.impulse_dv_m_s,
                "td_noise_acc_m_s2": self.acc_sigma_m_s2, "td_noise_acc_mean_m_s2": self.acc_mean_m_s2,
                "td_noise_k_acc": self.k_acc, "td_noise_impulse_m_s": self.imp_sigma_m_s,
                "td_noise_impulse_rho": self.imp_rho, "td_noise_k_impulse": self.k_imp}


def _q(z: float) -> float:
    """Standard normal upper tail."""
    return 0.5 * math.erfc(z / math.sqrt(2.0))


def pair_tail(k: float, rho: float) -> float:
    """``P(X >= k, Y >= k)`` for standard normals of correlation ``rho`` in [0, 0.99]: Simpson over
    ``X`` in [k, k + 4] (beyond, the density is < e^-8 of its value at k for k >= 0)."""
    if rho <= 0.0:
        return _q(k) ** 2
    s = math.sqrt(1.0 - rho * rho)
    n, span = 80, 4.0
    h = span / n
    tot = 0.0
    for i in range(n + 1):
        x = k + i * h
        f = math.exp(-0.5 * x * x) * _q((k - rho * x) / s)
        tot += f * (1 if i in (0, n) else 4 if i % 2 else 2)
    return tot * h / 3.0 / math.sqrt(2.0 * math.pi)


def pair_k(p: float, rho: float) -> float:
    """``k`` with :func:`pair_tail` ``(k, rho) = p``: bisection between the independent
    (``Q(k)^2 = p``) and the identical (``Q(k) = p``) cases; ~1e-4 in k (cheap: once per landing)."""
    inv = NormalDist().inv_cdf
    lo, hi = inv(1.0 - math.sqrt(p)) - 1e-6, inv(1.0 - p) + 1e-6
    for _ in range(15):
        mid = 0.5 * (lo + hi)
        if pair_tail(mid, rho) > p:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def _rate_hz(n: int, t0: float, t1: float) -> float:
    return (n - 1) / (t1 - t0) if n > 1 and t1 > t0 else math.nan


def fast_thresholds(cfg: TouchdownConfig, s: NoiseStats) -> FastThresholds:
    """Thresholds of the fast paths (e), (f) from the settle hover's noise (module doc); the
    configured ones where a cue has fewer than ``noise_min_samples`` samples."""
    band_s = 2.0 * cfg.fast_height_m / cfg.min_sink_m_s
    hard, imp = cfg.hard_impact_m_s2, cfg.impulse_dv_m_s
    sa = mean = ka = si = rho = ki = math.nan
    rate = _rate_hz(s.n_acc, s.acc_t0_s, s.acc_t1_s)
    if s.n_acc >= cfg.noise_min_samples and math.isfinite(rate):
        sa, mean = math.sqrt(0.5 * s.acc_diff_sq / s.n_acc), s.acc_sum / s.n_acc
        p = cfg.false_alarm_per_landing / max(1.0, rate * band_s)
        ka = NormalDist().inv_cdf(1.0 - p)
        hard = max(hard, max(0.0, mean) + ka * sa)
    rate = _rate_hz(s.n_imp, s.imp_t0_s, s.imp_t1_s)
    if s.n_imp >= cfg.noise_min_samples and math.isfinite(rate) and s.imp_sq > 0.0:
        si = math.sqrt(s.imp_sq / s.n_imp)
        rho = min(0.99, max(0.0, s.imp_prod / s.imp_sq))
        ki = pair_k(cfg.false_alarm_per_landing / max(1.0, rate * band_s), rho)
        imp = max(imp, ki * si)
        if imp > cfg.max_sink_m_s:
            imp = math.inf
    return FastThresholds(hard, imp, sa, mean, ka, si, rho, ki)


@dataclass(frozen=True, slots=True)
class TouchdownInput:
    """One tick's evidence (NaN / None = not available)."""

    t_s: float
    vz_up_m_s: float              # EKF vertical speed through the height filter, up positive
    range_rate_m_s: float         # rangefinder range rate over the window
    acc_up_m_s2: float            # IMU vertical acceleration (specific force rotated + g), up positive
    thrust_ratio: float           # largest commanded thrust over thrust_lag_s * cos(tilt) / hover thrust
    landed_state: int = 0         # MAV_LANDED_STATE as PX4 reports it (0: unknown)
    leg_contact: bool | None = None
    above_td_m: float = math.nan  # height estimate minus the planned touchdown height
    impulse_m_s: float = math.nan       # velocity change the IMU did not see, newest position sample
    impulse_prev_m_s: float = math.nan  # ... the same one position sample earlier
    acc_up_mean_m_s2: float = math.nan  # IMU vertical acceleration averaged over support_window_s
    thrust_felt_ratio: float = math.nan  # mean commanded thrust over thrust_lag_s * cos(tilt) / hover (NaN: thrust_ratio)


@dataclass(frozen=True, slots=True)
class TouchdownState:
    """Detector memory: when (a)+(b) started holding, and the decision once made."""

    since_s: float = math.nan
    impact_s: float = math.nan    # last impact seen
    contact: bool = False
    reason: str = ""
    push_since_s: float = math.nan  # (g): the felt thrust deep_push below hover without a break since


@dataclass(frozen=True, slots=True)
class TouchdownDecision:
    state: TouchdownState
    stopped: bool
    pushed: bool
    supported: bool

    impact: bool = False
    impulse: bool = False

    def diag(self) -> dict[str, float]:
        """Flat numbers for the /control/diag channel."""
        s = self.state
        return {"td_stopped": float(self.stopped), "td_pushed": float(self.pushed),
                "td_impact": float(self.impact), "td_impact_s": s.impact_s,
                "td_impulse": float(self.impulse),
                "td_supported": float(self.supported), "td_contact": float(s.contact),
                "td_since_s": s.since_s, "td_push_since_s": s.push_since_s,
                "td_reason": float(_REASON_CODE.get(s.reason, 0))}


#: reason -> number for the numeric diag channel (0: none yet)
_REASON_CODE = {"": 0, "signature": 1, "landed_state": 2, "leg_switch": 3, "impulse": 4, "hard_impact": 5, "held": 6}


def step(cfg: TouchdownConfig, state: TouchdownState, x: TouchdownInput,
         fast: FastThresholds | None = None) -> TouchdownDecision:
    """Advance the detector by one tick; contact latches once declared. ``fast``: the fast paths'
    thresholds from the measured noise (:func:`fast_thresholds`; None: the configured ones)."""
    hard_thr = cfg.hard_impact_m_s2 if fast is None else fast.hard_impact_m_s2
    imp_thr = cfg.impulse_dv_m_s if fast is None else fast.impulse_dv_m_s
    vz, rr, acc = x.vz_up_m_s, x.range_rate_m_s, x.acc_up_m_s2
    stopped = (math.isfinite(vz) and abs(vz) <= cfg.still_speed_m_s
               and (not math.isfinite(rr) or abs(rr) <= cfg.range_rate_max_m_s))
    pushed = math.isfinite(x.thrust_ratio) and x.thrust_ratio <= 1.0 - cfg.thrust_margin
    supported = pushed and math.isfinite(acc) and acc >= -cfg.a_support_m_s2
    # acceleration the thrust cannot explain: in the air the thrust felt (the mean commanded over
    # the last thrust_lag_s, the motors low-pass it) gives (ratio - 1) g up, +- the hover error
    # (in a_impact); a one-tick command spike must not mask an impact
    felt = x.thrust_felt_ratio if math.isfinite(x.thrust_felt_ratio) else x.thrust_ratio
    excess = (acc - max(0.0, felt - 1.0) * GRAVITY_M_S2
              if math.isfinite(felt) and math.isfinite(acc) else math.nan)
    impact = math.isfinite(excess) and excess >= cfg.a_impact_m_s2
    near_td = math.isfinite(x.above_td_m) and abs(x.above_td_m) <= cfg.fast_height_m
    hard = near_td and impact and excess >= hard_thr
    impulse = (near_td and math.isfinite(x.impulse_m_s) and x.impulse_m_s >= imp_thr
               and math.isfinite(x.impulse_prev_m_s) and x.impulse_prev_m_s >= imp_thr)
    # (g): a deep push the vehicle does not follow on average, with one of the two speeds at rest
    at_rest = ((math.isfinite(vz) and abs(vz) <= cfg.still_speed_m_s)
               or (math.isfinite(rr) and abs(rr) <= cfg.range_rate_max_m_s))
    # ... pushed that deep for the whole acceleration window: a mean that still holds the flare's
    # upward acceleration from before the push is no evidence (PX4 SIH: cut 0.2 s in the air)
    deep = math.isfinite(felt) and felt <= 1.0 - cfg.deep_push
    push_since = (state.push_since_s if math.isfinite(state.push_since_s) else x.t_s) if deep else math.nan
    held = (deep and x.t_s - push_since >= cfg.support_window_s - 1e-9 and math.isfinite(x.acc_up_mean_m_s2)
            and x.acc_up_mean_m_s2 >= -cfg.a_deep_support_m_s2 and at_rest)
    if state.contact:
        return TouchdownDecision(state, stopped, pushed, supported, impact, impulse)
    impact_s = x.t_s if impact else state.impact_s
    recent_impact = math.isfinite(impact_s) and x.t_s - impact_s <= cfg.impact_window_s
    reason = ""
    since = state.since_s
    if x.leg_contact:
        reason = "leg_switch"
    elif cfg.use_landed_state and x.landed_state == MAV_LANDED_STATE_ON_GROUND:
        reason = "landed_state"
    elif impulse:
        reason = "impulse"
    elif hard:
        reason = "hard_impact"
    elif held:
        if not math.isfinite(since):
            since = x.t_s
        if x.t_s - since >= cfg.confirm_s - 1e-9:
            reason = "held"
    elif supported and (stopped or recent_impact):
        if not math.isfinite(since):
            since = x.t_s
        if x.t_s - since >= cfg.confirm_s - 1e-9:
            reason = "signature"
    else:
        since = math.nan
    return TouchdownDecision(TouchdownState(since, impact_s, bool(reason), reason, push_since),
                             stopped, pushed, supported, impact, impulse)
