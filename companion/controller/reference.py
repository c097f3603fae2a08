"""Landing reference: the modified sigmoid (eq. 8, pitfall 2) and a joint height/attitude plan that
keeps the landing gear clear of the slope until the attitude matches it (pitfall 12).

Sigmoid
-------
The paper's form, with the parenthesis made consistent with its gamma (pitfall 2), is::

    y(t) = y0 + gamma (yd - y0) sigma(t),   sigma(t) = 1 / (1 + exp(-alpha (t - tm) + beta)),
    tm = (t0 + tf)/2,   gamma = 1 + exp(-alpha (tf - t0)/2 + beta) = 1 / sigma(tf)

It is exact at ``tf`` but *not* at ``t0``: ``y(t0) = y0 + (yd - y0) sigma(t0)/sigma(tf)``, about
``(yd - y0) exp(-alpha (tf - t0)/2 - beta)`` away from ``y0`` (0.7 % of the step for
``alpha (tf - t0) = 10``, ``beta = 0``). We normalise the sigmoid between its values at both ends::

    s(t) = (sigma(t) - sigma(t0)) / (sigma(tf) - sigma(t0)),   y(t) = y0 + (yd - y0) s(t)

so ``y(t0) = y0`` and ``y(tf) = yd`` exactly; ``beta`` shifts the mid-point to ``tm + beta/alpha``
(``beta > 0`` = later). Outside ``[t0, tf]`` the profile holds its end values (its slope jumps to
zero there; the jump is ``(yd - y0) alpha sigma(1 - sigma) / (sigma(tf) - sigma(t0))``, small for
``alpha (tf - t0) >= 8``). First and second derivatives are analytic
(``sigma' = alpha sigma (1 - sigma)``, ``sigma'' = alpha^2 sigma (1 - sigma)(1 - 2 sigma)``).

Joint plan (pitfall 12)
-----------------------
Feet ``p_i`` (body FRD, relative to the CoM) touch the slope together when the body attitude
equals the slope attitude ``(roll_s, pitch_s, yaw_t)`` (the body z axis along the slope normal) and
the CoM is at the touchdown height ``h_td = max_i p_iz / (cos roll_s cos pitch_s)`` (vertical
distance; ``h_gear / cos(slope)`` for a symmetric gear). With the surface normal
``n = R(yaw_t, pitch_s, roll_s) e_z`` (pointing down in NED), a foot's clearance (normal distance
above the surface, m) at CoM height ``h`` and attitude ``R`` is ``h n_z - n . (R p_i)``.

:func:`plan_landing_reference` makes the height go from ``y0`` to ``h_td`` over the whole horizon
(touchdown at ``tf``) and the attitude channels over their own (earlier) windows, so the attitude
matches the slope at ``t_match < tf`` while the height is still above ``h_td``: after
``t_match`` the clearance is ``(h(t) - h_td) n_z > 0`` until ``tf``. Before ``t_match`` the
clearance is checked on a fine grid against ``margin_m``; if it is violated the height descent
is delayed (``beta`` of the height channel raised in steps of 0.25) until it holds, and the
resulting touchdown sink rate is reported. The height profile is therefore usually a later /
steeper sigmoid than the attitude ones.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.special import expit

from companion.controller.config import CHANNELS, PlanError
from companion.errors import ConfigError, DimensionError

__all__ = [
    "sigmoid_profile",
    "ReferenceShape",
    "SigmoidSegment",
    "SampledSegment",
    "OffsetSegment",
    "LandingReference",
    "Slope",
    "GearGeometry",
    "ClearanceReport",
    "touchdown_height",
    "leg_clearance",
    "check_clearance",
    "plan_landing_reference",
    "hold_reference",
]


def sigmoid_profile(t: np.ndarray | float, t0: float, tf: float, y0: float, yd: float, alpha: float,
                    beta: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Normalised modified sigmoid from ``y0`` at ``t0`` to ``yd`` at ``tf`` and its derivatives.

    Parameters
    ----------
    t : float or (k,) array_like
        Times, s.
    t0, tf : float
        Start and end of the transition, s (``tf > t0``).
    y0, yd : float
        Start and target values.
    alpha : float
        Steepness, 1/s (> 0).
    beta : float
        Shift (dimensionless); mid-point at ``(t0 + tf)/2 + beta/alpha``.

    Returns
    -------
    y, dy, ddy : (k,) ndarray
        Value, first and second time derivative (units of y, /s, /s^2). Outside ``[t0, tf]`` the
        value is held and the derivatives are zero.

    Raises
    ------
    ConfigError
        ``tf <= t0``, ``alpha <= 0`` or a shape so extreme that the sigmoid is numerically flat.
    """
    if not (math.isfinite(t0) and math.isfinite(tf)) or tf <= t0:
        raise ConfigError(f"sigmoid_profile.tf: expected tf > t0, got t0={t0!r}, tf={tf!r}")
    if not math.isfinite(alpha) or alpha <= 0.0:
        raise ConfigError(f"sigmoid_profile.alpha: expected > 0, got {alpha!r}")
    t = np.atleast_1d(np.asarray(t, dtype=float))
    tm = 0.5 * (t0 + tf)
    x0 = alpha * (t0 - tm) - beta
    xf = alpha * (tf - tm) - beta
    tc = np.clip(t, t0, tf)
    x = alpha * (tc - tm) - beta
    # Choose the branch without cancellation: sigma near 0 -> use sigma, near 1 -> use 1 - sigma.
    sig = expit(x)
    one_m = expit(-x)  # 1 - sigma without cancellation
    if x0 + xf <= 0.0:
        s0 = expit(x0)
        den = expit(xf) - s0
        frac = (sig - s0) / den
    else:
        c0 = expit(-x0)
        den = c0 - expit(-xf)
        frac = (c0 - one_m) / den
    if not den > 1e-12:
        raise ConfigError(f"sigmoid_profile: alpha={alpha!r}, beta={beta!r} make the sigmoid flat on [t0, tf]")
    dy_ = yd - y0
    d1 = alpha * sig * one_m / den
    d2 = alpha * alpha * sig * one_m * (one_m - sig) / den
    inside = (t >= t0) & (t <= tf)
    y = y0 + dy_ * frac
    y = np.where(t <= t0, y0, np.where(t >= tf, yd, y))
    dy = np.where(inside, dy_ * d1, 0.0)
    ddy = np.where(inside, dy_ * d2, 0.0)
    return y, dy, ddy


@dataclass(frozen=True, slots=True)
class ReferenceShape:
    """Shape of one channel's transition within the horizon ``[t0, t0 + T]``.

    Attributes
    ----------
    alpha_1_s : float
        Sigmoid steepness, 1/s.
    beta : float
        Sigmoid shift (> 0: later).
    start_fraction, end_fraction : float
        The transition runs over ``[t0 + start T, t0 + end T]``.
    """

    alpha_1_s: float
    beta: float = 0.0
    start_fraction: float = 0.0
    end_fraction: float = 1.0


@dataclass(frozen=True, slots=True)
class SigmoidSegment:
    """One channel's reference: ``y0`` until ``t_start_s``, sigmoid to ``yd`` at ``t_end_s``, then ``yd``."""

    y0: float
    yd: float
    t_start_s: float
    t_end_s: float
    alpha_1_s: float
    beta: float

    def evaluate(self, t: np.ndarray | float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Value and derivatives at ``t`` (see :func:`sigmoid_profile`)."""
        if self.y0 == self.yd:
            t = np.atleast_1d(np.asarray(t, dtype=float))
            return np.full(t.shape, self.y0), np.zeros(t.shape), np.zeros(t.shape)
        return sigmoid_profile(t, self.t_start_s, self.t_end_s, self.y0, self.yd, self.alpha_1_s, self.beta)


@dataclass(frozen=True, slots=True, eq=False)
class SampledSegment:
    """A channel reference given on the loop grid (a planned attitude history, see :mod:`.lateral`).

    ``values[k]`` is the reference at ``t_start_s + k dt_s``; before the grid it holds ``values[0]``,
    after it ``values[-1]``; in between it is interpolated linearly (derivatives: central
    differences of the samples, interpolated).

    Attributes
    ----------
    t_start_s, dt_s : float
    values : (K,) ndarray
    """

    t_start_s: float
    dt_s: float
    values: np.ndarray

    def __post_init__(self) -> None:
        v = np.array(self.values, dtype=float).ravel()
        if v.size < 2 or not np.all(np.isfinite(v)):
            raise ConfigError("sampled reference: expected at least 2 finite samples")
        v.setflags(write=False)
        object.__setattr__(self, "values", v)

    @property
    def y0(self) -> float:
        return float(self.values[0])

    @property
    def yd(self) -> float:
        return float(self.values[-1])

    @property
    def t_end_s(self) -> float:
        return self.t_start_s + (self.values.size - 1) * self.dt_s

    def evaluate(self, t: np.ndarray | float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Value and first/second derivatives at ``t`` (zero derivatives outside the grid)."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        grid = self.t_start_s + self.dt_s * np.arange(self.values.size)
        d1 = np.gradient(self.values, self.dt_s)
        d2 = np.gradient(d1, self.dt_s)
        inside = (t >= grid[0]) & (t <= grid[-1])
        y = np.interp(t, grid, self.values)
        return y, np.where(inside, np.interp(t, grid, d1), 0.0), np.where(inside, np.interp(t, grid, d2), 0.0)


@dataclass(frozen=True, slots=True, eq=False)
class OffsetSegment:
    """``base + offset``: the lateral mode's height reference (altitude sigmoid + the change of the
    height above the slope that the planned horizontal motion causes, see :mod:`.lateral`)."""

    base: SigmoidSegment
    offset: SampledSegment

    @property
    def y0(self) -> float:
        return self.base.y0 + self.offset.y0

    @property
    def yd(self) -> float:
        return self.base.yd + self.offset.yd

    def evaluate(self, t: np.ndarray | float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        a = self.base.evaluate(t)
        b = self.offset.evaluate(t)
        return a[0] + b[0], a[1] + b[1], a[2] + b[2]


@dataclass(frozen=True, slots=True)
class LandingReference:
    """Reference of the four channels (order :data:`~.config.CHANNELS`) over ``[t0_s, tf_s]``.

    Attributes
    ----------
    t0_s, tf_s : float
        Horizon, s (controller clock).
    segments : (4,) tuple of SigmoidSegment
    touchdown_height_m : float
        ``h_td`` (height target at ``tf``), m.
    touchdown_sink_m_s : float
        ``-dh/dt`` of the reference at ``tf``, m/s.
    attitude_match_s : float
        Time from which roll, pitch and yaw references equal the slope attitude, s.
    height_beta : float
        The height channel's ``beta`` actually used (raised by the planner if needed).
    """

    t0_s: float
    tf_s: float
    segments: tuple[SigmoidSegment, ...]
    touchdown_height_m: float = float("nan")
    touchdown_sink_m_s: float = 0.0
    attitude_match_s: float = float("nan")
    height_beta: float = 0.0

    @property
    def y0(self) -> tuple[float, ...]:
        """Start values (4,)."""
        return tuple(s.y0 for s in self.segments)

    @property
    def yd(self) -> tuple[float, ...]:
        """Targets at ``tf`` (4,)."""
        return tuple(s.yd for s in self.segments)

    def evaluate(self, t: np.ndarray | float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Reference and derivatives at times ``t``.

        Returns
        -------
        y, dy, ddy : (k, 4) ndarray
            Per channel (height m, roll rad, pitch rad, yaw rad) and their first/second derivatives.
        """
        parts = [seg.evaluate(t) for seg in self.segments]
        return tuple(np.stack([p[i] for p in parts], axis=-1) for i in range(3))  # type: ignore[return-value]


@dataclass(frozen=True, slots=True)
class Slope:
    """Landing surface as the attitude the vehicle must have at touchdown.

    Attributes
    ----------
    roll_rad, pitch_rad : float
        Body roll / pitch (ZYX Euler w.r.t. NED) at which the bottom plane is parallel to the slope.
    yaw_rad : float
        Yaw at touchdown; the slope's orientation is defined relative to it (``pitch_rad = 0``:
        the slope is a roll slope at this heading).
    """

    roll_rad: float
    pitch_rad: float = 0.0
    yaw_rad: float = 0.0

    def __post_init__(self) -> None:
        for nm in ("roll_rad", "pitch_rad", "yaw_rad"):
            v = getattr(self, nm)
            if not isinstance(v, (int, float, np.floating)) or not math.isfinite(v):
                raise ConfigError(f"slope.{nm}: expected a finite number, got {v!r}")
            object.__setattr__(self, nm, float(v))
        if abs(self.roll_rad) >= math.pi / 2 or abs(self.pitch_rad) >= math.pi / 2:
            raise ConfigError(f"slope: expected |roll|, |pitch| < pi/2, got {self.roll_rad!r}, {self.pitch_rad!r}")

    @property
    def normal_down_ned(self) -> np.ndarray:
        """Unit surface normal pointing into the surface (down), NED, (3,)."""
        return _rot_zyx(np.array([self.roll_rad]), np.array([self.pitch_rad]), np.array([self.yaw_rad]))[0, :, 2]


@dataclass(frozen=True, slots=True)
class GearGeometry:
    """Landing-gear contact points.

    Attributes
    ----------
    feet_frd_m : tuple of (x, y, z) tuples
        Foot positions in body FRD relative to the CoM, m (z > 0: below the CoM); at least 3.
    """

    feet_frd_m: tuple[tuple[float, float, float], ...]

    def __post_init__(self) -> None:
        try:
            arr = np.array(self.feet_frd_m, dtype=float)
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"gear.feet_frd_m: expected (k, 3) numbers, got {self.feet_frd_m!r}") from exc
        if arr.ndim != 2 or arr.shape[1] != 3 or arr.shape[0] < 3:
            raise DimensionError(f"gear.feet_frd_m: expected shape (k >= 3, 3) instead of {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise ConfigError("gear.feet_frd_m: expected finite coordinates")
        if np.max(arr[:, 2]) <= 0.0:
            raise ConfigError("gear.feet_frd_m: the lowest foot must be below the CoM (z > 0 in FRD)")
        object.__setattr__(self, "feet_frd_m", tuple(tuple(float(v) for v in row) for row in arr))

    @classmethod
    def symmetric(cls, radius_m: float, height_m: float, *, layout: str = "x", count: int = 4) -> "GearGeometry":
        """``count`` feet on a circle of ``radius_m`` at ``height_m`` below the CoM.

        ``layout="+"`` puts the first foot on the body x axis, ``"x"`` rotates the set by half a
        spacing (feet at 45 deg for four feet).
        """
        if layout not in ("x", "+"):
            raise ConfigError(f"gear.layout: expected 'x' or '+', got {layout!r}")
        if count < 3:
            raise ConfigError(f"gear.count: expected >= 3, got {count!r}")
        off = math.pi / count if layout == "x" else 0.0
        ang = [off + 2.0 * math.pi * i / count for i in range(count)]
        return cls(tuple((radius_m * math.cos(a), radius_m * math.sin(a), height_m) for a in ang))

    @property
    def feet(self) -> np.ndarray:
        """(k, 3) array of foot positions, FRD, m."""
        return np.array(self.feet_frd_m)


def _rot_zyx(roll: np.ndarray, pitch: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """(k, 3, 3) rotation body FRD -> NED for ZYX Euler angles."""
    cr, sr = np.cos(roll), np.sin(roll)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    r = np.empty(roll.shape + (3, 3))
    r[..., 0, 0] = cp * cy
    r[..., 0, 1] = sr * sp * cy - cr * sy
    r[..., 0, 2] = cr * sp * cy + sr * sy
    r[..., 1, 0] = cp * sy
    r[..., 1, 1] = sr * sp * sy + cr * cy
    r[..., 1, 2] = cr * sp * sy - sr * cy
    r[..., 2, 0] = -sp
    r[..., 2, 1] = sr * cp
    r[..., 2, 2] = cr * cp
    return r


def touchdown_height(slope: Slope, gear: GearGeometry) -> float:
    """CoM height above the slope (vertical) when the feet touch at the slope attitude, m.

    ``max_i p_iz / (cos roll_s cos pitch_s)``; for a gear whose feet share one body z this is the
    height at which all feet touch together.
    """
    nz = math.cos(slope.roll_rad) * math.cos(slope.pitch_rad)
    return max(p[2] for p in gear.feet_frd_m) / nz


def leg_clearance(height_m: np.ndarray | float, roll_rad: np.ndarray | float, pitch_rad: np.ndarray | float,
                  yaw_rad: np.ndarray | float, slope: Slope, gear: GearGeometry) -> np.ndarray:
    """Clearance of every foot above the slope plane (normal distance, m; < 0 = penetrating).

    Parameters
    ----------
    height_m : float or (k,) array_like
        CoM height above the surface, vertical, m.
    roll_rad, pitch_rad, yaw_rad : float or (k,) array_like
        Vehicle ZYX Euler attitude, rad.
    slope : Slope
    gear : GearGeometry

    Returns
    -------
    (k, n_feet) ndarray
    """
    h, r, p, y = np.broadcast_arrays(*(np.atleast_1d(np.asarray(v, dtype=float))
                                       for v in (height_m, roll_rad, pitch_rad, yaw_rad)))
    n = slope.normal_down_ned
    rot = _rot_zyx(r, p, y)
    w = np.einsum("kij,i->kj", rot, n)  # R^T n per sample, (k, 3)
    return h[:, None] * n[2] - w @ gear.feet.T


@dataclass(frozen=True, slots=True)
class ClearanceReport:
    """Leg clearance along a reference.

    Attributes
    ----------
    min_clearance_m : float
        Minimum over feet and over ``[t0, tf - eps]``, m.
    t_min_s : float
        Where that minimum occurs, s.
    min_before_match_m : float
        Minimum over ``[t0, attitude_match]``, m (the part checked against the margin).
    touchdown_clearance_m : (n_feet,) tuple of float
        Clearance of each foot at ``tf`` (all ~0 for a gear with equal foot heights).
    """

    min_clearance_m: float
    t_min_s: float
    min_before_match_m: float
    touchdown_clearance_m: tuple[float, ...]


def check_clearance(ref: LandingReference, slope: Slope, gear: GearGeometry, *, n_samples: int = 2001,
                    eps_s: float = 1e-3) -> ClearanceReport:
    """Evaluate the minimum leg clearance along a planned reference.

    Parameters
    ----------
    ref : LandingReference
    slope : Slope
    gear : GearGeometry
    n_samples : int
        Uniform samples on ``[t0, tf - eps_s]`` (plus ``attitude_match_s``).
    eps_s : float
        Excluded end of the horizon, s (clearance is 0 at ``tf`` by construction).
    """
    t_end = ref.tf_s - eps_s
    t = np.linspace(ref.t0_s, t_end, int(n_samples))
    tm = ref.attitude_match_s if math.isfinite(ref.attitude_match_s) else ref.t0_s
    tm = min(max(tm, ref.t0_s), t_end)
    t = np.sort(np.append(t, tm))
    y, _, _ = ref.evaluate(t)
    c = leg_clearance(y[:, 0], y[:, 1], y[:, 2], y[:, 3], slope, gear).min(axis=1)
    i = int(np.argmin(c))
    before = c[t <= tm]
    yf, _, _ = ref.evaluate(ref.tf_s)
    ctd = leg_clearance(yf[:, 0], yf[:, 1], yf[:, 2], yf[:, 3], slope, gear)[0]
    return ClearanceReport(float(c[i]), float(t[i]), float(before.min()) if before.size else float("inf"),
                           tuple(float(v) for v in ctd))


def _segments(y0: Sequence[float], yd: Sequence[float], t0: float, dur: float,
              shapes: Sequence[ReferenceShape], height_beta: float) -> tuple[SigmoidSegment, ...]:
    segs = []
    for i, (a, b, sh) in enumerate(zip(y0, yd, shapes)):
        beta = height_beta if i == 0 else sh.beta
        segs.append(SigmoidSegment(float(a), float(b), t0 + sh.start_fraction * dur, t0 + sh.end_fraction * dur,
                                   sh.alpha_1_s, beta))
    return tuple(segs)


def hold_reference(y_hold: Sequence[float], t0_s: float) -> LandingReference:
    """A constant reference (hover / hold) at ``y_hold`` (4,)."""
    segs = tuple(SigmoidSegment(float(v), float(v), t0_s, t0_s + 1.0, 1.0, 0.0) for v in y_hold)
    return LandingReference(t0_s, t0_s, segs)


def plan_landing_reference(y0: Sequence[float], slope: Slope, gear: GearGeometry, t0_s: float, duration_s: float,
                           shapes: Sequence[ReferenceShape], *, margin_m: float = 0.01,
                           n_check: int = 2001, beta_step: float = 0.25,
                           attitude: tuple[SampledSegment, SampledSegment, float] | None = None,
                           height_beta: float | None = None,
                           height_offset: SampledSegment | None = None) -> LandingReference:
    """Plan height and attitude together from the current outputs to touchdown at ``t0 + duration``.

    Parameters
    ----------
    y0 : (4,) sequence of float
        Current (height m, roll rad, pitch rad, yaw rad); yaw may be unwrapped.
    slope : Slope
    gear : GearGeometry
    t0_s, duration_s : float
        Start and length of the horizon, s.
    shapes : (4,) sequence of ReferenceShape
        Per channel; the height's ``end_fraction`` must be 1 (touchdown at ``tf``).
    margin_m : float
        Clearance required until the attitude matches the slope, m.
    n_check : int
        Samples of the clearance check.
    beta_step : float
        Increment of the height ``beta`` while searching for a feasible plan.
    attitude : (roll, pitch, t_match_s), optional
        Planned roll and pitch histories (lateral mode, :mod:`.lateral`) replacing the sigmoids of
        channels 1 and 2, and the time from which they equal the slope attitude.
    height_beta : float, optional
        Start the search at this height ``beta`` instead of ``shapes[0].beta``.
    height_offset : SampledSegment, optional
        Added to the height sigmoid (:class:`OffsetSegment`); the sigmoid then runs from
        ``y0[0] - offset.y0`` to ``h_td - offset.yd`` (the altitude profile).

    Returns
    -------
    LandingReference
        ``yd = (h_td, roll_s, pitch_s, yaw_t)`` with ``yaw_t`` the target yaw nearest to ``y0[3]``.

    Raises
    ------
    PlanError
        The start is already too low, or no height delay keeps the clearance (make the attitude
        window earlier or start higher).
    ConfigError
        Inconsistent shapes.
    """
    if len(y0) != 4 or len(shapes) != 4:
        raise DimensionError(f"plan_landing_reference: expected 4 channels {CHANNELS}, got {len(y0)}, {len(shapes)}")
    if not all(math.isfinite(v) for v in y0):
        raise PlanError(f"plan_landing_reference: non-finite start outputs {tuple(y0)!r}")
    if not duration_s > 0.0:
        raise ConfigError(f"duration_s: expected > 0, got {duration_s!r}")
    if shapes[0].end_fraction != 1.0:
        raise ConfigError("height.ref_end_fraction: must be 1 (the height reaches touchdown at tf)")
    h_td = touchdown_height(slope, gear)
    two_pi = 2.0 * math.pi
    yaw_t = slope.yaw_rad + two_pi * round((y0[3] - slope.yaw_rad) / two_pi)
    yd = (h_td, slope.roll_rad, slope.pitch_rad, yaw_t)
    c0 = leg_clearance(y0[0], y0[1], y0[2], y0[3], slope, gear).min()
    if c0 <= margin_m:
        raise PlanError(f"plan_landing_reference: start leg clearance {c0:.4f} m is not above the margin "
                        f"{margin_m:.4f} m (start higher)")
    if y0[0] <= h_td:
        raise PlanError(f"plan_landing_reference: start height {y0[0]:.4f} m is not above the touchdown "
                        f"height {h_td:.4f} m")
    tf = t0_s + duration_s
    t_match = t0_s
    for i in (1, 2, 3):
        if y0[i] != yd[i] and (attitude is None or i == 3):
            t_match = max(t_match, t0_s + shapes[i].end_fraction * duration_s)
    if attitude is not None:
        t_match = max(t_match, float(attitude[2]))
    sh_h = shapes[0]
    t_h = (sh_h.end_fraction - sh_h.start_fraction) * duration_s
    beta_max = 0.5 * sh_h.alpha_1_s * t_h  # mid-point of the height transition at tf
    beta = sh_h.beta if height_beta is None else min(float(height_beta), beta_max)
    y0_b, yd_b = list(y0), list(yd)
    if height_offset is not None:
        y0_b[0] -= height_offset.y0
        yd_b[0] -= height_offset.yd
    while True:
        segs = _segments(y0_b, yd_b, t0_s, duration_s, shapes, beta)
        if height_offset is not None:
            segs = (OffsetSegment(segs[0], height_offset),) + segs[1:]
        if attitude is not None:
            segs = (segs[0], attitude[0], attitude[1], segs[3])
        _, dh, _ = segs[0].evaluate(tf - 1e-9)
        ref = LandingReference(t0_s, tf, segs, h_td, float(-dh[0]), t_match, beta)
        rep = check_clearance(ref, slope, gear, n_samples=n_check)
        if rep.min_before_match_m >= margin_m and rep.min_clearance_m > 0.0:
            return ref
        if beta >= beta_max:
            raise PlanError(f"plan_landing_reference: cannot keep leg clearance >= {margin_m:.4f} m before the "
                            f"attitude matches the slope (min {rep.min_before_match_m:.4f} m at "
                            f"t = {rep.t_min_s - t0_s:.3f} s after t0, height beta up to {beta:.2f}); "
                            "move roll/pitch ref_end_fraction earlier or start higher")
        beta = min(beta + beta_step, beta_max)
