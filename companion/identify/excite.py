"""Excitation schedule and the small hover hold around it; pure, no I/O.

The schedule (times from the start of the identification in OFFBOARD): hover (noise, hover
thrust), collective doublet pairs (+a, -a, -a, +a: no net height change), then per axis
``rate_doublets`` rate doublets (+a for a pulse, -a for a pulse, then a gap), each block after
``settle_s`` of plain hold.

The hold is a cascaded P/PD law on PX4's own estimate (LOCAL_POSITION_NED, ATTITUDE), not the
landing controller: position error -> tilt (small-angle), tilt error -> body rate, height error ->
collective thrust around a hover thrust found by the integral term. The excitation is added to its
output; the fits use what was *sent* (hold + excitation), so the hold's reaction does not bias them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from companion.identify.config import IdentifyConfig
from companion.types import RateThrustSetpoint, StateEstimate

G = 9.80665
#: largest tilt the position hold asks for, rad
MAX_HOLD_TILT_RAD = 0.15


@dataclass(frozen=True, slots=True)
class Segment:
    """One block of the schedule: ``kind`` is "hover", "thrust", "rate" (with ``axis`` 0/1/2) or
    "settle"; times in s from the schedule start."""

    name: str
    kind: str
    t0_s: float
    t1_s: float
    axis: int = -1


def schedule(cfg: IdentifyConfig) -> tuple[Segment, ...]:
    """The blocks in flight order; the last one ends at the identification's end."""
    out: list[Segment] = []
    t = 0.0

    def add(name: str, kind: str, dur: float, axis: int = -1) -> None:
        nonlocal t
        out.append(Segment(name, kind, t, t + dur, axis))
        t += dur

    add("settle", "settle", cfg.settle_s)
    add("hover", "hover", cfg.hover_s)
    if cfg.thrust_cycles:
        add("settle_thrust", "settle", cfg.settle_s)
        add("thrust", "thrust", 4 * cfg.thrust_step_s * cfg.thrust_cycles)
    for axis, name in enumerate(("roll", "pitch", "yaw")):
        if cfg.rate_doublets:
            add(f"settle_{name}", "settle", cfg.settle_s)
            add(name, "rate", cfg.rate_doublets * (2 * cfg.rate_pulse_s[axis] + cfg.rate_gap_s), axis)
    add("settle_end", "settle", cfg.settle_s)
    return tuple(out)


def excitation(cfg: IdentifyConfig, segs: tuple[Segment, ...], t_s: float) -> tuple[tuple[float, float, float], float, str]:
    """Excitation at ``t_s`` (s from the schedule start): (body-rate offsets rad/s, thrust offset,
    the name of the block; "done" after the last)."""
    for s in segs:
        if s.t0_s <= t_s < s.t1_s:
            dt = t_s - s.t0_s
            if s.kind == "thrust":
                k = int(dt // cfg.thrust_step_s) % 4
                return (0.0, 0.0, 0.0), cfg.thrust_step_norm * (1.0, -1.0, -1.0, 1.0)[k], s.name
            if s.kind == "rate":
                pulse = cfg.rate_pulse_s[s.axis]
                period = 2 * pulse + cfg.rate_gap_s
                ph = dt % period
                a = cfg.rate_amp_rad_s[s.axis] * (1.0 if ph < pulse else -1.0 if ph < 2 * pulse else 0.0)
                rates = [0.0, 0.0, 0.0]
                rates[s.axis] = a
                return (rates[0], rates[1], rates[2]), 0.0, s.name
            return (0.0, 0.0, 0.0), 0.0, s.name
    return (0.0, 0.0, 0.0), 0.0, "done"


@dataclass(frozen=True, slots=True)
class HoldRef:
    """Where the hold holds: PX4 local NED position, yaw, and the hover thrust it starts from."""

    pos_ned_m: tuple[float, float, float]
    yaw_rad: float
    hover_thrust_norm: float


@dataclass(frozen=True, slots=True)
class HoldState:
    """Integral of the height error (m s) and the time of the last step (s, None before the first)."""

    int_h_m_s: float = 0.0
    t_s: float | None = None


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def hold_errors(ref: HoldRef, est: StateEstimate) -> tuple[float, float, float, float]:
    """(height error m (up positive), horizontal distance m, tilt rad, yaw error rad) of ``est``."""
    p = est.pos_ned_m
    dh = -(p[2] - ref.pos_ned_m[2])
    dxy = math.hypot(p[0] - ref.pos_ned_m[0], p[1] - ref.pos_ned_m[1])
    tilt = math.acos(max(-1.0, min(1.0, math.cos(est.roll_rad) * math.cos(est.pitch_rad))))
    return dh, dxy, tilt, _wrap(est.yaw_rad - ref.yaw_rad)


def hold_step(cfg: IdentifyConfig, ref: HoldRef, state: HoldState, est: StateEstimate, t_s: float,
              d_rates: tuple[float, float, float] = (0.0, 0.0, 0.0), d_thrust: float = 0.0,
              thrust_limits: tuple[float, float] = (0.05, 0.95)) -> tuple[RateThrustSetpoint, HoldState]:
    """One hold tick at ``t_s`` (s): the setpoint (hold + excitation) and the new state."""
    dt = 0.0 if state.t_s is None else max(0.0, t_s - state.t_s)
    p, v = est.pos_ned_m, est.vel_ned_m_s
    # horizontal: acceleration wanted in NED -> tilt wanted in the heading frame (small angles)
    an = cfg.hold_pos_kp_1_s2 * (ref.pos_ned_m[0] - p[0]) - cfg.hold_pos_kd_1_s * v[0]
    ae = cfg.hold_pos_kp_1_s2 * (ref.pos_ned_m[1] - p[1]) - cfg.hold_pos_kd_1_s * v[1]
    cy, sy = math.cos(est.yaw_rad), math.sin(est.yaw_rad)
    a_fwd, a_right = cy * an + sy * ae, -sy * an + cy * ae
    pitch_ref = max(-MAX_HOLD_TILT_RAD, min(MAX_HOLD_TILT_RAD, -a_fwd / G))
    roll_ref = max(-MAX_HOLD_TILT_RAD, min(MAX_HOLD_TILT_RAD, a_right / G))
    k = cfg.hold_att_kp_1_s
    p_sp = k * (roll_ref - est.roll_rad) + d_rates[0]
    q_sp = k * (pitch_ref - est.pitch_rad) + d_rates[1]
    r_sp = -cfg.hold_yaw_kp_1_s * _wrap(est.yaw_rad - ref.yaw_rad) + d_rates[2]
    # height: PD + integral around the hover thrust, tilt-compensated (e_h > 0: below the hold height)
    e_h = p[2] - ref.pos_ned_m[2]
    int_h = state.int_h_m_s + e_h * dt
    acc = cfg.hold_height_kp_1_s2 * e_h + cfg.hold_height_kd_1_s * v[2] + cfg.hold_height_ki_1_s3 * int_h
    tilt_cos = max(0.7, math.cos(est.roll_rad) * math.cos(est.pitch_rad))
    thrust = ref.hover_thrust_norm * (1.0 + acc / G) / tilt_cos + d_thrust
    lo, hi = thrust_limits
    return (RateThrustSetpoint(p_sp, q_sp, r_sp, min(hi, max(lo, thrust))),
            HoldState(int_h_m_s=int_h, t_s=t_s))
