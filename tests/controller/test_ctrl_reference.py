"""Sigmoid reference (eq. 8, pitfall 2) and the leg-clearance-aware landing plan (pitfall 12)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.testing import assert_allclose

from ctrl_helpers import gear, slope_deg
from companion.controller.config import PlanError
from companion.controller.reference import (
    GearGeometry,
    ReferenceShape,
    Slope,
    check_clearance,
    leg_clearance,
    plan_landing_reference,
    sigmoid_profile,
    touchdown_height,
)
from companion.errors import ConfigError, DimensionError

SHAPES = (ReferenceShape(2.5), ReferenceShape(6.25, 0.0, 0.45, 0.85), ReferenceShape(6.25, 0.0, 0.45, 0.85),
          ReferenceShape(5.0, 0.0, 0.0, 0.5))


@pytest.mark.parametrize("alpha,beta", [(2.5, 0.0), (10.0, 0.0), (2.5, 2.0), (5.0, -3.0), (1.0, 0.5), (40.0, 15.0)])
@pytest.mark.parametrize("y0,yd", [(1.0, 0.15), (0.0, 0.3), (-0.2, -0.2001)])
def test_sigmoid_both_ends_exact(alpha: float, beta: float, y0: float, yd: float) -> None:
    y, dy, ddy = sigmoid_profile([3.0, 7.0], 3.0, 7.0, y0, yd, alpha, beta)
    assert y[0] == y0
    assert y[1] == yd
    # just inside the ends, continuity
    y, _, _ = sigmoid_profile([3.0 + 1e-9, 7.0 - 1e-9], 3.0, 7.0, y0, yd, alpha, beta)
    assert_allclose(y, [y0, yd], atol=1e-6 * abs(yd - y0) + 1e-15)


def test_paper_sigmoid_misses_y0_by_sigma_ratio() -> None:
    """The printed form (with the consistent gamma) is exact at tf only; ours fixes t0 too."""
    t0, tf, alpha, beta, y0, yd = 0.0, 4.0, 2.5, 0.0, 1.0, 0.15
    gamma = 1.0 + math.exp(-alpha * (tf - t0) / 2 + beta)

    def paper(t: float) -> float:
        return y0 + gamma * (yd - y0) / (1.0 + math.exp(-alpha * (t - (t0 + tf) / 2) + beta))

    assert paper(tf) == pytest.approx(yd, abs=1e-15)
    assert abs(paper(t0) - y0) > 1e-3 * abs(yd - y0)
    assert sigmoid_profile(t0, t0, tf, y0, yd, alpha, beta)[0][0] == y0


@pytest.mark.parametrize("beta", [0.0, 1.5, -1.0])
def test_sigmoid_derivatives_match_finite_differences(beta: float) -> None:
    t = np.linspace(0.05, 3.95, 50)
    h = 1e-5
    args = (0.0, 4.0, 1.0, 0.2, 3.0, beta)
    y, dy, ddy = sigmoid_profile(t, *args)
    yp, _, _ = sigmoid_profile(t + h, *args)
    ym, _, _ = sigmoid_profile(t - h, *args)
    assert_allclose(dy, (yp - ym) / (2 * h), rtol=1e-6, atol=1e-9)
    assert_allclose(ddy, (yp - 2 * y + ym) / h**2, rtol=1e-3, atol=1e-5)
    _, dyo, ddyo = sigmoid_profile([-1.0, 5.0], *args)
    assert_allclose(dyo, 0.0)
    assert_allclose(ddyo, 0.0)


def test_sigmoid_beta_shifts_transition_later() -> None:
    y_mid0 = sigmoid_profile(2.0, 0.0, 4.0, 0.0, 1.0, 3.0, 0.0)[0][0]
    y_mid1 = sigmoid_profile(2.0, 0.0, 4.0, 0.0, 1.0, 3.0, 2.0)[0][0]
    assert y_mid0 == pytest.approx(0.5, abs=1e-12)  # symmetric for beta = 0
    assert y_mid1 < 0.2


def test_sigmoid_rejects_bad_parameters() -> None:
    with pytest.raises(ConfigError, match="tf"):
        sigmoid_profile(0.0, 1.0, 1.0, 0.0, 1.0, 1.0)
    with pytest.raises(ConfigError, match="alpha"):
        sigmoid_profile(0.0, 0.0, 1.0, 0.0, 1.0, 0.0)


@pytest.mark.parametrize("roll_deg,pitch_deg,yaw", [(0, 0, 0.0), (10, 0, 0.0), (20, 5, 1.0), (-30, 0, -2.0),
                                                    (0, 25, 3.0)])
def test_all_feet_touch_at_touchdown_height(roll_deg: float, pitch_deg: float, yaw: float) -> None:
    s = slope_deg(roll_deg, pitch_deg, yaw)
    g = gear()
    h_td = touchdown_height(s, g)
    assert h_td == pytest.approx(0.15 / (math.cos(s.roll_rad) * math.cos(s.pitch_rad)), rel=1e-12)
    c = leg_clearance(h_td, s.roll_rad, s.pitch_rad, s.yaw_rad, s, g)
    assert_allclose(c, 0.0, atol=1e-12)
    c_high = leg_clearance(h_td + 0.1, s.roll_rad, s.pitch_rad, s.yaw_rad, s, g)
    assert_allclose(c_high, 0.1 * math.cos(s.roll_rad) * math.cos(s.pitch_rad), rtol=1e-12)


def test_level_vehicle_hits_uphill_leg_first() -> None:
    """Pitfall 12's numbers: legs 0.2 m out, 10 deg slope -> the uphill leg is 3.5 cm in the surface."""
    g = GearGeometry.symmetric(0.2, 0.15, layout="+")
    s = slope_deg(10)
    c = leg_clearance(0.15, 0.0, 0.0, 0.0, s, g)[0]
    assert min(c) == pytest.approx(-0.2 * math.sin(s.roll_rad), rel=1e-12)  # 3.47 cm
    assert min(c) == pytest.approx(-0.0347, abs=1e-4)


SLOPES = [(r, 0.0, 0.0) for r in (0, 5, 10, 15, 20, 25, 30)] + \
         [(-30, 0.0, 0.0), (0, 30, 0.5), (20, -20, -1.0), (30, 10, 2.5)]


@pytest.mark.parametrize("roll_deg,pitch_deg,yaw_t", SLOPES)
@pytest.mark.parametrize("h0", [0.4, 1.0, 2.0])
def test_leg_clearance_positive_along_plan(roll_deg: float, pitch_deg: float, yaw_t: float, h0: float) -> None:
    s = slope_deg(roll_deg, pitch_deg, yaw_t)
    g = gear()
    ref = plan_landing_reference((h0, 0.02, -0.01, 0.3), s, g, 5.0, 4.0, SHAPES, margin_m=0.01)
    # independent fine grid, excluding the last millisecond (clearance -> 0 at tf by design)
    t = np.linspace(5.0, 9.0 - 1e-3, 40001)
    y, _, _ = ref.evaluate(t)
    c = leg_clearance(y[:, 0], y[:, 1], y[:, 2], y[:, 3], s, g).min(axis=1)
    assert np.all(c > 0.0)
    before = t <= ref.attitude_match_s
    assert np.all(c[before] >= 0.01 - 1e-6)
    assert ref.attitude_match_s < ref.tf_s
    # at tf: target reached exactly, every foot on the surface
    yf, _, _ = ref.evaluate(9.0)
    assert tuple(yf[0]) == ref.yd
    assert_allclose(leg_clearance(yf[:, 0], yf[:, 1], yf[:, 2], yf[:, 3], s, g), 0.0, atol=1e-12)
    rep = check_clearance(ref, s, g)
    assert rep.min_clearance_m > 0.0
    assert ref.touchdown_sink_m_s < 0.5


def test_plan_delays_height_when_attitude_is_late() -> None:
    """An attitude window ending at 0.97 T needs the height descent delayed (beta raised)."""
    s = slope_deg(20)
    g = gear()
    shapes = (ReferenceShape(2.5), ReferenceShape(10.0, 0.0, 0.7, 0.97), ReferenceShape(10.0, 0.0, 0.7, 0.97),
              ReferenceShape(5.0, 0.0, 0.0, 0.5))
    ref = plan_landing_reference((1.0, 0.0, 0.0, 0.0), s, g, 0.0, 4.0, shapes, margin_m=0.01)
    assert ref.height_beta > 0.0
    rep = check_clearance(ref, s, g, n_samples=20001)
    assert rep.min_before_match_m >= 0.01 - 1e-6
    assert rep.min_clearance_m > 0.0


def test_plan_yaw_target_nearest_turn() -> None:
    s = Slope(math.radians(10), 0.0, math.pi - 0.1)
    ref = plan_landing_reference((1.0, 0.0, 0.0, -math.pi + 0.1), s, gear(), 0.0, 4.0, SHAPES)
    assert ref.yd[3] == pytest.approx(-math.pi - 0.1)


def test_plan_rejects_infeasible_or_bad_input() -> None:
    s = slope_deg(10)
    with pytest.raises(PlanError, match="clearance"):
        plan_landing_reference((0.16, 0.0, 0.0, 0.0), s, gear(), 0.0, 4.0, SHAPES)
    with pytest.raises(PlanError, match="non-finite"):
        plan_landing_reference((math.nan, 0.0, 0.0, 0.0), s, gear(), 0.0, 4.0, SHAPES)
    late = (ReferenceShape(2.5), ReferenceShape(6.0, 0.0, 0.0, 1.0), ReferenceShape(6.0), ReferenceShape(6.0))
    with pytest.raises(PlanError, match="ref_end_fraction"):
        plan_landing_reference((1.0, 0.0, 0.0, 0.0), slope_deg(30), gear(), 0.0, 4.0, late)
    with pytest.raises(ConfigError, match="height.ref_end_fraction"):
        plan_landing_reference((1.0, 0.0, 0.0, 0.0), s, gear(), 0.0, 4.0,
                               (ReferenceShape(2.5, 0.0, 0.0, 0.9),) + SHAPES[1:])


def test_gear_and_slope_validation() -> None:
    with pytest.raises(DimensionError, match="gear.feet_frd_m"):
        GearGeometry(((0.1, 0.0, 0.1), (0.0, 0.1, 0.1)))
    with pytest.raises(ConfigError, match="gear.feet_frd_m"):
        GearGeometry(((0.1, 0.0, -0.1), (0.0, 0.1, -0.1), (0.0, -0.1, -0.1)))
    with pytest.raises(ConfigError, match="slope.roll_rad"):
        Slope(math.nan)
    with pytest.raises(ConfigError, match="slope"):
        Slope(2.0)
