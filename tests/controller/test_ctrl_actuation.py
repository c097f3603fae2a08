"""Actuation: kinematics, tilt compensation, limits (property tests), applied-input feedback."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.controller.actuation import actuate, body_rates_from_euler, euler_rates_from_body
from companion.controller.config import ActuationLimits

LIM = ActuationLimits(thrust_min_norm=0.05, thrust_max_norm=0.95, rate_max_frd_rad_s=(3.5, 3.0, 2.0),
                      min_tilt_cos=0.5)
HOVER = 0.5
any_float = st.floats(allow_nan=True, allow_infinity=True, width=64)
rate = st.floats(-10.0, 10.0)
angle = st.floats(-1.4, 1.4)


@given(rate, rate, rate, angle, angle)
def test_kinematics_round_trip(rd, pd, yd, roll, pitch) -> None:
    p, q, r = body_rates_from_euler(rd, pd, yd, roll, pitch)
    back = euler_rates_from_body(p, q, r, roll, pitch)
    scale = 1.0 + abs(rd) + abs(pd) + abs(yd)
    assert back == pytest.approx((rd, pd, yd), abs=1e-9 * scale / math.cos(pitch) ** 2)


def test_kinematics_level_is_identity_and_yaw_couples_when_tilted() -> None:
    assert body_rates_from_euler(0.1, 0.2, 0.3, 0.0, 0.0) == pytest.approx((0.1, 0.2, 0.3))
    p, q, r = body_rates_from_euler(0.0, 0.0, 1.0, math.radians(30), 0.0)
    assert (p, q, r) == pytest.approx((0.0, 0.5, math.cos(math.radians(30))))


def test_tilt_compensation() -> None:
    roll = math.radians(20)
    out = actuate((0.0, 0.0, 0.0, 0.0), roll, 0.0, HOVER, LIM)
    assert out.setpoint.thrust_norm == pytest.approx(HOVER / math.cos(roll))
    assert out.applied == (0.0, 0.0, 0.0, 0.0)
    assert out.saturated == (False, False, False, False)
    out = actuate((0.1, 0.2, -0.1, 0.05), roll, 0.1, HOVER, LIM)
    assert out.applied == (0.1, 0.2, -0.1, 0.05)  # unsaturated: exactly the request


def test_saturation_reports_applied_input() -> None:
    out = actuate((0.9, 5.0, 0.0, 0.0), 0.0, 0.0, HOVER, LIM)
    assert out.setpoint.thrust_norm == 0.95
    assert out.applied[0] == pytest.approx(0.45)
    assert out.setpoint.roll_rate_rad_s == 3.5
    assert out.applied[1] == pytest.approx(3.5)
    assert out.saturated == (True, True, False, False)
    out = actuate((-0.9, 0.0, 0.0, 0.0), 0.0, 0.0, HOVER, LIM)
    assert out.setpoint.thrust_norm == 0.05
    assert out.applied[0] == pytest.approx(-0.45)
    # beyond the tilt bound the compensation stops at 1/min_tilt_cos, applied uses the true tilt
    out = actuate((0.0, 0.0, 0.0, 0.0), 1.3, 0.0, 0.4, LIM)
    assert out.setpoint.thrust_norm == pytest.approx(0.4 / 0.5)
    assert out.applied[0] == pytest.approx(0.4 / 0.5 * math.cos(1.3) - 0.4)
    assert out.saturated[0]


@settings(max_examples=400, deadline=None)
@given(any_float, any_float, any_float, any_float, any_float, any_float)
def test_actuation_outputs_always_finite_and_within_limits(uz, rd, pd, yd, roll, pitch) -> None:
    out = actuate((uz, rd, pd, yd), roll, pitch, HOVER, LIM)
    sp = out.setpoint
    assert sp.is_finite()
    assert LIM.thrust_min_norm <= sp.thrust_norm <= LIM.thrust_max_norm
    assert abs(sp.roll_rate_rad_s) <= 3.5
    assert abs(sp.pitch_rate_rad_s) <= 3.0
    assert abs(sp.yaw_rate_rad_s) <= 2.0
    assert all(math.isfinite(v) for v in out.applied)


@settings(max_examples=300, deadline=None)
@given(st.floats(-2, 2), rate, rate, rate, st.floats(-0.7, 0.7), st.floats(-0.7, 0.7))
def test_applied_input_reproduces_the_setpoint(uz, rd, pd, yd, roll, pitch) -> None:
    """Actuating the reported applied input gives the same setpoint without further clipping
    (within the tilt bound; beyond it the applied thrust input is the true vertical effect)."""
    out = actuate((uz, rd, pd, yd), roll, pitch, HOVER, LIM)
    again = actuate(out.applied, roll, pitch, HOVER, LIM)
    assert again.setpoint.thrust_norm == pytest.approx(out.setpoint.thrust_norm, abs=1e-9)
    assert (again.setpoint.roll_rate_rad_s, again.setpoint.pitch_rate_rad_s, again.setpoint.yaw_rate_rad_s) == \
        pytest.approx((out.setpoint.roll_rate_rad_s, out.setpoint.pitch_rate_rad_s, out.setpoint.yaw_rate_rad_s),
                      abs=1e-9)
