"""Virtual channel inputs -> PX4 body-rate + collective-thrust setpoint, and back.

Virtual inputs (rate-interface models, :mod:`.models`):

* height: ``u_z`` = tilt-compensated thrust deviation from hover (normalised);
* roll, pitch, yaw: Euler-angle rate commands ``(roll', pitch', yaw')``, rad/s.

Mapping:

* thrust: ``thrust_norm = (hover + u_z) / (cos(roll) cos(pitch))`` (tilt compensation; the
  cosine product is bounded below by ``limits.min_tilt_cos``), clipped to
  ``[thrust_min_norm, thrust_max_norm]``. PX4 applies it along body -z without any compensation
  of its own (SET_ATTITUDE_TARGET, type_mask 128).
* rates, ZYX kinematics (FRD)::

      p = roll' - yaw' sin(pitch)
      q = pitch' cos(roll) + yaw' sin(roll) cos(pitch)
      r = -pitch' sin(roll) + yaw' cos(roll) cos(pitch)

  each clipped to ``+-rate_max_frd_rad_s``.

The *applied* virtual inputs (what the plant really receives, for the RC and the observer) are
the clipped outputs converted back: ``u_z = thrust_norm cos(roll) cos(pitch) - hover`` (true tilt)
and the inverse kinematics of the clipped rates. Without clipping they equal the request exactly.
Non-finite requests are replaced by 0 (hover / zero rate) and flagged as saturated, so the output is
always finite and within limits.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from companion.controller.config import ActuationLimits
from companion.types import RateThrustSetpoint

__all__ = ["ActuationResult", "actuate", "actuate_raw", "body_rates_from_euler", "euler_rates_from_body"]

_MIN_COS_PITCH = 1e-3


def body_rates_from_euler(roll_dot: float, pitch_dot: float, yaw_dot: float, roll: float,
                          pitch: float) -> tuple[float, float, float]:
    """ZYX Euler-angle rates -> body rates ``(p, q, r)`` FRD, rad/s."""
    sr, cr = math.sin(roll), math.cos(roll)
    sp, cp = math.sin(pitch), math.cos(pitch)
    return (roll_dot - yaw_dot * sp,
            pitch_dot * cr + yaw_dot * sr * cp,
            -pitch_dot * sr + yaw_dot * cr * cp)


def euler_rates_from_body(p: float, q: float, r: float, roll: float, pitch: float) -> tuple[float, float, float]:
    """Body rates FRD -> ZYX Euler-angle rates (``cos(pitch)`` bounded below by 1e-3), rad/s."""
    sr, cr = math.sin(roll), math.cos(roll)
    cp = math.cos(pitch)
    if abs(cp) < _MIN_COS_PITCH:
        cp = math.copysign(_MIN_COS_PITCH, cp)
    tp = math.sin(pitch) / cp
    w = q * sr + r * cr
    return p + w * tp, q * cr - r * sr, w / cp


def actuate_raw(u_z: float, roll_dot: float, pitch_dot: float, yaw_dot: float, roll: float, pitch: float,
                hover: float, limits: ActuationLimits) -> tuple[float, float, float, float,
                                                                float, float, float, float,
                                                                bool, bool, bool, bool]:
    """Plain-float core of :func:`actuate` (no allocation beyond the returned tuple).

    Returns
    -------
    tuple
        ``(p, q, r, thrust_norm, u_z_applied, roll_dot_applied, pitch_dot_applied, yaw_dot_applied,
        sat_thrust, sat_p, sat_q, sat_r)``.
    """
    bad = False
    if not (math.isfinite(roll) and math.isfinite(pitch)):
        roll = pitch = 0.0
    if not math.isfinite(u_z):
        u_z = 0.0
        bad = True
    sat_t = bad
    sr, cr = math.sin(roll), math.cos(roll)
    sp, cp = math.sin(pitch), math.cos(pitch)
    tilt = cr * cp
    tilt_c = tilt if tilt > limits.min_tilt_cos else limits.min_tilt_cos
    if tilt_c != tilt:
        sat_t = True
    thrust = (hover + u_z) / tilt_c
    lo, hi = limits.thrust_min_norm, limits.thrust_max_norm
    if thrust > hi:
        thrust = hi
        sat_t = True
    elif thrust < lo:
        thrust = lo
        sat_t = True
    u_z_app = thrust * tilt - hover if sat_t else u_z

    bad_r = False
    if not (math.isfinite(roll_dot) and math.isfinite(pitch_dot) and math.isfinite(yaw_dot)):
        roll_dot = roll_dot if math.isfinite(roll_dot) else 0.0
        pitch_dot = pitch_dot if math.isfinite(pitch_dot) else 0.0
        yaw_dot = yaw_dot if math.isfinite(yaw_dot) else 0.0
        bad_r = True
    p = roll_dot - yaw_dot * sp
    q = pitch_dot * cr + yaw_dot * sr * cp
    r = -pitch_dot * sr + yaw_dot * cr * cp
    pm, qm, rm = limits.rate_max_frd_rad_s
    sat_p = sat_q = sat_r = bad_r
    if p > pm:
        p, sat_p = pm, True
    elif p < -pm:
        p, sat_p = -pm, True
    if q > qm:
        q, sat_q = qm, True
    elif q < -qm:
        q, sat_q = -qm, True
    if r > rm:
        r, sat_r = rm, True
    elif r < -rm:
        r, sat_r = -rm, True
    if sat_p or sat_q or sat_r:
        cpc = cp if abs(cp) >= _MIN_COS_PITCH else math.copysign(_MIN_COS_PITCH, cp)
        w = q * sr + r * cr
        roll_dot = p + w * sp / cpc
        pitch_dot = q * cr - r * sr
        yaw_dot = w / cpc
    return (p, q, r, thrust, u_z_app, roll_dot, pitch_dot, yaw_dot, sat_t, sat_p, sat_q, sat_r)


@dataclass(frozen=True, slots=True)
class ActuationResult:
    """Output of :func:`actuate`.

    Attributes
    ----------
    setpoint : RateThrustSetpoint
        What is sent to PX4.
    applied : (4,) tuple of float
        Virtual inputs actually applied ``(u_z, roll', pitch', yaw')``.
    saturated : (4,) tuple of bool
        ``(thrust, p, q, r)`` clipped (or the request was non-finite / tilt bound active).
    """

    setpoint: RateThrustSetpoint
    applied: tuple[float, float, float, float]
    saturated: tuple[bool, bool, bool, bool]


def actuate(u: tuple[float, float, float, float], roll: float, pitch: float, hover: float,
            limits: ActuationLimits) -> ActuationResult:
    """Map virtual inputs ``(u_z, roll', pitch', yaw')`` at attitude ``(roll, pitch)`` to a setpoint.

    Parameters
    ----------
    u : (4,) tuple of float
        Height input (normalised thrust deviation) and Euler-rate commands, rad/s.
    roll, pitch : float
        Current attitude (ZYX Euler), rad.
    hover : float
        Hover ``thrust_norm`` (level).
    limits : ActuationLimits
    """
    o = actuate_raw(u[0], u[1], u[2], u[3], roll, pitch, hover, limits)
    return ActuationResult(RateThrustSetpoint(o[0], o[1], o[2], o[3]), (o[4], o[5], o[6], o[7]),
                           (o[8], o[9], o[10], o[11]))
