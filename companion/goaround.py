"""Go-around: before the commit point, a landing predicted to end badly climbs back and tries again.

Pure functions and small records, no I/O; the flight core (:mod:`companion.core`) calls them every
tick of a landing, the mission (:mod:`companion.mission`) flies the retries.

Commit point (:func:`commit_height_m`, :func:`commit_point`)
-------------------------------------------------------------
The last moment a climb-out is still safe. A vehicle ``a`` metres above its touchdown height (CoM
height minus the planned touchdown height: the gear touches at ``a = 0``), sinking at ``v`` (m/s,
down positive), decides to climb:

* the climb command reaches the rotors after ``t_lat`` = the thrust path's lag
  (``touchdown.thrust_lag_s``: link latency + PX4 + motor lag, plus any online latency estimate
  beyond the configured one) + one loop period; meanwhile it keeps sinking at ``v`` (the plan's
  deceleration would only help);
* then it decelerates at the climb reference's acceleration ``a_ref = climb_accel_fraction * a_up``
  with ``a_up = g (T_max cos(theta) / T_hover - 1)``: the collective headroom between
  ``limits.thrust_max_norm`` and the hover thrust (measured by the height RC, else configured), at
  the tilt ``theta`` of the slope attitude it may hold at that moment (the go-around levels it);
* levelling from the slope attitude lowers the downhill feet by up to ``r sin(theta)`` (gear radius
  ``r``), and ``clearance_margin_m`` is kept below everything (height estimate error, gust).

So the climb-out stops the sink without touching when ::

    a > v t_lat + v^2 / (2 a_ref) + r sin(theta) + clearance_margin_m      (= commit height)

The planned commit time is the first instant of the plan's height reference where this fails
(evaluated on the reference's own height and sink rate); live, the core also commits as soon as the
estimate fails it (a vehicle sinking faster than planned commits earlier and higher). With
``a_up <= 0`` (no thrust headroom) no climb is possible: committed from the start. After the commit
point the landing continues as without go-around (touchdown detector, no free fall).

Before it, every tick (:func:`assess`, a few float comparisons): the tracking error beyond the
failsafe bounds (``failsafe.max_height_error_m`` / ``max_attitude_error_deg``, the core's tracking
check), the rangefinder silent for longer than ``max_range_gap_s`` or rejecting samples, and, on
the tick that commits, the touchdown state predicted from how the plan is tracked then (speed
along the slope normal and along the slope, distance from the landing point) against the success
bounds. Not the attitude there: in a 40-run campaign batch (``companion campaign --runs 40 --seed
1``) six landings 54-120 mrad off their attitude reference at the commit tick still touched down
within the 50 mrad bound (the attitude loop removes it in the ~0.4 s left; judging it there made
go-arounds of good landings); larger attitude errors are the tracking check's (15 deg). Any of them: go around (:class:`ClimbProfile`: from the current height and
vertical speed to the start height at the landing point, levelled), hold, re-plan, try again; at
most ``retries`` times, then PX4's Land.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from companion.errors import ConfigError

GRAVITY_M_S2 = 9.80665


@dataclass(frozen=True)
class GoAroundConfig:
    """``[goaround]``: when a landing climbs back and tries again instead of touching down badly."""

    retries: int = 2                            # go-arounds per mission, then PX4 Land; 0: off (abort as before)
    clearance_margin_m: float = 0.03            # m, kept under the climb-out: the height estimate's error at
                                                # low height (rangefinder noise, plane offset: ~1 cm) + a gust's dip
    climb_accel_fraction: float = 0.5           # of the thrust headroom a_up the climb reference asks for
                                                # (the rest is for the RC, tilt and gusts; 0.5: 3.5 m/s^2 nominal)
    climb_speed_m_s: float = 0.4                # m/s, climb reference's top speed (a hold law without velocity
                                                # feed-forward lags it by ~0.1 m at this speed: within max_height_error_m)
    arrive_tolerance_m: float = 0.05            # m, back at the start height within this (and slower than
                                                # 0.1 m/s) -> hold, settle, re-plan
    max_range_gap_s: float = 0.3                # s (PX4 clock), no rangefinder sample for this long before the
                                                # commit point -> go around (15 samples at 50 Hz; stale is 1 s)
    max_range_rejects: int = 5                  # rangefinder samples rejected (invalid / out of limits) during
                                                # one approach before the commit point -> go around
    max_normal_speed_m_s: float = 0.5           # m/s, predicted touchdown speed along the slope normal (success bound)
    max_tangential_speed_m_s: float = 0.5       # m/s, along the slope (success bound)
    max_landing_point_error_m: float = 0.5      # m, horizontal distance from the landing point (success bound)
    on_rotor_limit_plan: bool = False           # also go around when the lateral plan exceeds the rotor limits:
                                                # off, as re-planning from the same hover gives the same plan and
                                                # such plans mostly land (issue 17: every 20 deg plan exceeds them)

    def __post_init__(self) -> None:
        if isinstance(self.retries, bool) or not isinstance(self.retries, int) or not 0 <= self.retries <= 10:
            raise ConfigError(f"goaround.retries = {self.retries!r}: allowed range [0, 10] (an integer)")
        for name, lo, hi in (("clearance_margin_m", 0.0, 1.0), ("climb_accel_fraction", 0.05, 1.0),
                             ("climb_speed_m_s", 0.05, 3.0), ("arrive_tolerance_m", 0.005, 0.5),
                             ("max_range_gap_s", 0.02, 5.0),
                             ("max_normal_speed_m_s", 0.01, 5.0), ("max_tangential_speed_m_s", 0.01, 5.0),
                             ("max_landing_point_error_m", 0.01, 10.0)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and lo <= v <= hi):
                raise ConfigError(f"goaround.{name} = {v!r}: allowed range [{lo}, {hi}]")
        if isinstance(self.max_range_rejects, bool) or not isinstance(self.max_range_rejects, int) \
                or not 0 <= self.max_range_rejects <= 10_000:
            raise ConfigError(f"goaround.max_range_rejects = {self.max_range_rejects!r}: allowed range [0, 10000]")

    @property
    def enabled(self) -> bool:
        return self.retries > 0


def climb_accel_m_s2(thrust_max_norm: float, hover_thrust_norm: float, tilt_rad: float) -> float:
    """Largest upward acceleration the collective headroom gives, m/s^2 (<= 0: none).

    ``g (T_max cos(tilt) / T_hover - 1)``: thrust scales with ``thrust_norm`` about the hover point
    (PX4's normalised collective; the hover thrust measured in flight carries the actual mass).
    """
    if not (hover_thrust_norm > 0.0):
        raise ValueError(f"hover_thrust_norm = {hover_thrust_norm!r}: expected > 0")
    return GRAVITY_M_S2 * (thrust_max_norm * math.cos(tilt_rad) / hover_thrust_norm - 1.0)


def commit_height_m(sink_m_s: float, lag_s: float, accel_m_s2: float, levelling_drop_m: float,
                    margin_m: float) -> float:
    """Height above touchdown below which a climb-out would touch (see the module docstring), m.

    ``sink_m_s`` down positive (a vehicle already climbing needs only the levelling and margin);
    ``accel_m_s2 <= 0``: infinite (no climb possible).
    """
    if accel_m_s2 <= 0.0:
        return math.inf
    v = max(0.0, sink_m_s)
    return v * lag_s + v * v / (2.0 * accel_m_s2) + levelling_drop_m + margin_m


@dataclass(frozen=True, slots=True)
class CommitPoint:
    """The planned commit point of a landing: time (controller clock), height above touchdown and
    the reference's sink rate there, and the climb acceleration it was computed with."""

    t_s: float
    above_td_m: float
    sink_m_s: float
    accel_m_s2: float
    lag_s: float
    levelling_drop_m: float


def commit_point(times_s: "list[float]", ref_height_m: "list[float]", ref_sink_m_s: "list[float]",
                 touchdown_height_m: float, lag_s: float, accel_m_s2: float, levelling_drop_m: float,
                 margin_m: float) -> CommitPoint:
    """First instant of the reference where the climb-out no longer clears (``tf`` if none before).

    Parameters
    ----------
    times_s, ref_height_m, ref_sink_m_s : sequences of float, same length >= 1
        The plan's height reference (m) and its sink rate (m/s, down positive) over ``[t0, tf]``.
    """
    n = len(times_s)
    if n == 0 or len(ref_height_m) != n or len(ref_sink_m_s) != n:
        raise ValueError(f"commit_point: expected equal non-empty sequences, got {n}, {len(ref_height_m)}, "
                         f"{len(ref_sink_m_s)}")
    for t, h, v in zip(times_s, ref_height_m, ref_sink_m_s):
        a = h - touchdown_height_m
        if a <= commit_height_m(v, lag_s, accel_m_s2, levelling_drop_m, margin_m):
            return CommitPoint(t, a, v, accel_m_s2, lag_s, levelling_drop_m)
    return CommitPoint(times_s[-1], ref_height_m[-1] - touchdown_height_m, ref_sink_m_s[-1], accel_m_s2,
                       lag_s, levelling_drop_m)


@dataclass(frozen=True, slots=True)
class Approach:
    """What :func:`assess` reads on one tick before the commit point (SI units, slope frame)."""

    tracking_fault: str | None       # the core's tracking check (None: within the failsafe bounds)
    range_age_s: float               # newest sample (PX4 clock) minus the newest rangefinder sample
    range_rejects: int               # rangefinder samples rejected since the approach began
    committing: bool                 # this tick reaches the commit point: check the predicted touchdown
    normal_speed_m_s: float = 0.0    # |v . n|
    tangential_speed_m_s: float = 0.0
    landing_point_error_m: float = 0.0


def assess(cfg: GoAroundConfig, x: Approach) -> str | None:
    """The reason to go around now, or None (cheap: a few comparisons per tick)."""
    if x.tracking_fault is not None:
        return x.tracking_fault
    if x.range_age_s > cfg.max_range_gap_s:
        return f"estimate degraded: no rangefinder sample for {x.range_age_s * 1e3:.0f} ms"
    if x.range_rejects > cfg.max_range_rejects:
        return f"estimate degraded: {x.range_rejects} rangefinder samples rejected"
    if not x.committing:
        return None
    if x.normal_speed_m_s > cfg.max_normal_speed_m_s:
        return f"predicted touchdown: normal speed {x.normal_speed_m_s:.2f} m/s > {cfg.max_normal_speed_m_s:.2f} m/s"
    if x.tangential_speed_m_s > cfg.max_tangential_speed_m_s:
        return (f"predicted touchdown: speed along the slope {x.tangential_speed_m_s:.2f} m/s "
                f"> {cfg.max_tangential_speed_m_s:.2f} m/s")
    if x.landing_point_error_m > cfg.max_landing_point_error_m:
        return (f"predicted touchdown: {x.landing_point_error_m:.2f} m from the landing point "
                f"> {cfg.max_landing_point_error_m:.2f} m")
    return None


@dataclass(frozen=True, slots=True)
class ClimbProfile:
    """Height reference of a go-around: from ``(h0, v0)`` to ``h1`` at rest, acceleration at most
    ``accel``, climb speed at most ``v_max`` (trapezoid in velocity; ``v0`` up positive, may be a
    sink). Times relative to ``t0_s`` (controller clock)."""

    t0_s: float
    h0_m: float
    v0_m_s: float
    h1_m: float
    accel_m_s2: float
    v_peak_m_s: float
    t_accel_s: float      # end of the first (accelerating) phase, relative
    t_cruise_s: float     # end of the cruise phase, relative
    t_end_s: float        # arrival, relative

    @classmethod
    def plan(cls, t0_s: float, h0_m: float, v0_m_s: float, h1_m: float, accel_m_s2: float,
             v_max_m_s: float) -> "ClimbProfile":
        if not (accel_m_s2 > 0.0 and v_max_m_s > 0.0):
            raise ValueError(f"ClimbProfile: expected accel > 0 and v_max > 0, got {accel_m_s2!r}, {v_max_m_s!r}")
        a = accel_m_s2
        v0 = min(v0_m_s, v_max_m_s)
        # net rise needed (a target below the start: none, the sink is stopped and climbed back)
        d = max(h1_m - h0_m, 0.0)
        # accelerate from v0 to vp, cruise, decelerate to 0: (vp^2 - v0^2)/2a + vp^2/2a (+ cruise) = d;
        # a climb already faster than that needs only the deceleration (it arrives a little higher)
        vp = min(v_max_m_s, max(math.sqrt((2.0 * a * d + v0 * v0) / 2.0), v0))
        t1 = (vp - v0) / a
        d1 = (vp * vp - v0 * v0) / (2.0 * a)
        d3 = vp * vp / (2.0 * a)
        d2 = max(0.0, d - d1 - d3)
        t2 = t1 + (d2 / vp if vp > 0 else 0.0)
        t3 = t2 + vp / a
        return cls(t0_s, h0_m, v0, h0_m + d1 + d2 + d3, a, vp, t1, t2, t3)

    def at(self, t_s: float) -> tuple[float, float]:
        """Reference height (m) and vertical speed (m/s, up) at ``t_s``."""
        t = t_s - self.t0_s
        a, v0, vp = self.accel_m_s2, self.v0_m_s, self.v_peak_m_s
        if t <= 0.0:
            return self.h0_m, v0
        if t < self.t_accel_s:
            return self.h0_m + v0 * t + 0.5 * a * t * t, v0 + a * t
        h1 = self.h0_m + (vp * vp - v0 * v0) / (2.0 * a)
        if t < self.t_cruise_s:
            return h1 + vp * (t - self.t_accel_s), vp
        h2 = h1 + vp * (self.t_cruise_s - self.t_accel_s)
        if t < self.t_end_s:
            tau = t - self.t_cruise_s
            return h2 + vp * tau - 0.5 * a * tau * tau, vp - a * tau
        return self.h1_m, 0.0

    def done(self, t_s: float) -> bool:
        return t_s - self.t0_s >= self.t_end_s - 1e-9   # (t0 + t_end) - t0 may round below t_end
