"""sitl.world relief (step, ridge, bump, roughness) and the plant's contacts / rangefinder on it."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sitl.plant import Plant, PlantConfig
from sitl.world import SlopeWorld

QUIET = dict(disturbances=False, sensor_noise=False)


def test_no_relief_is_the_plane_bit_for_bit():
    w = SlopeWorld(10.0, -5.0)
    assert not w.has_relief
    assert not SlopeWorld(10.0, relief_kind="step").has_relief  # zero height: still one plane
    for n, e in ((0.3, -0.4), (1.9, 1.9), (-1.0, 0.7)):
        assert w.patch_down(n, e) == w.plane_down(n, e)
        assert w.relief_up(n, e) == 0.0


@pytest.mark.parametrize("kind,n,e,up", [
    ("step", 0.0, 0.2, 0.1), ("step", 0.0, -0.2, 0.0),
    ("ridge", 0.5, 0.0, 0.1), ("ridge", 0.5, 0.15, 0.05), ("ridge", 0.5, -0.4, 0.0),
    ("bump", 0.0, 0.0, 0.1), ("bump", 0.15, 0.0, 0.05), ("bump", 0.0, 0.31, 0.0),
])
def test_relief_heights(kind, n, e, up):
    w = SlopeWorld(10.0, 0.0, relief_kind=kind, relief_height_m=0.1, relief_width_m=0.3)
    assert w.has_relief
    assert w.relief_up(n, e) == pytest.approx(up, abs=1e-12)
    assert w.surface_height_below(n, e) == pytest.approx(w.plane_down(n, e) - up, abs=1e-12)


def test_relief_azimuth_and_offset():
    w = SlopeWorld(relief_kind="step", relief_height_m=0.05, relief_offset_m=0.2, relief_azimuth_deg=0.0)
    assert w.relief_up(0.1, 1.0) == 0.0 and w.relief_up(0.3, -1.0) == 0.05


def test_roughness_amplitude_bounds_and_normal():
    w = SlopeWorld(0.0, 0.0, roughness_amplitude_m=0.01, roughness_wavelength_m=0.2)
    ups = np.array([w.relief_up(n, e) for n in np.linspace(-1, 1, 161) for e in np.linspace(-1, 1, 161)])
    assert ups.max() <= 0.01 + 1e-12 and ups.min() >= -0.01 - 1e-12 and ups.max() > 0.008
    nvec = w.surface_normal(0.05, 0.07)
    assert abs(np.linalg.norm(nvec) - 1.0) < 1e-12 and nvec[2] < -0.9


def test_raycast_on_relief_hits_the_height_field():
    w = SlopeWorld(8.0, 3.0, relief_kind="ridge", relief_height_m=0.1, roughness_amplitude_m=0.005)
    rng = np.random.default_rng(0)
    for _ in range(50):
        o = np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), -2.0])
        d = np.array([rng.normal(0, 0.2), rng.normal(0, 0.2), 1.0])
        d /= np.linalg.norm(d)
        t = w.raycast(o, d)
        hit = o + t * d
        assert abs(hit[2] - w.surface_height_below(hit[0], hit[1])) < 1e-5
        # nothing was hit before: the ray stays above the surface on the way
        for s in np.linspace(0, t - 1e-3, 40):
            p = o + s * d
            assert p[2] < w.surface_height_below(p[0], p[1])


def test_raycast_planar_unchanged_and_upward_ray_misses():
    w = SlopeWorld(10.0, 0.0)
    wr = SlopeWorld(10.0, 0.0, relief_kind="bump", relief_height_m=0.1, relief_offset_m=1.5)
    o, d = np.array([0.2, 0.1, -2.0]), np.array([0.0, 0.0, 1.0])
    assert wr.raycast(o, d) == pytest.approx(w.raycast(o, d), abs=1e-6)  # far from the bump
    assert wr.raycast(o, -d) == math.inf


def test_plant_rests_on_the_step_top_and_rangefinder_sees_it():
    """A vehicle over the raised side of a step senses the step's height and rests on it."""
    p = Plant(PlantConfig(**QUIET, relief_kind="step", relief_height_m=0.1, relief_offset_m=-1.0),
              np.random.default_rng(0))
    flat = Plant(PlantConfig(**QUIET), np.random.default_rng(0))
    # the hover start is 1 m above the surface under the landing point: the step's top
    assert p.state.pos_ned_m[2] == pytest.approx(flat.state.pos_ned_m[2] - 0.1, abs=1e-12)
    assert p.sense().range_m == pytest.approx(flat.sense().range_m, abs=1e-5)
    p.reset_state(pos_ned_m=(0.0, -1.2, flat.state.pos_ned_m[2]))  # over the low side, 1.1 m lower
    flat.reset_state(pos_ned_m=(0.0, -1.2, flat.state.pos_ned_m[2]))
    assert p.sense().range_m == pytest.approx(flat.sense().range_m, abs=1e-5)
    p.reset_state(pos_ned_m=(0.0, 0.0, flat.state.pos_ned_m[2]))
    assert p.sense().range_m == pytest.approx(flat.sense().range_m - 0.1, abs=1e-5)
    pos, q = p.rest_pose(0.0, 0.0)
    assert pos[2] == pytest.approx(flat.rest_pose(0.0, 0.0)[0][2] - 0.1, abs=1e-9)
    p.reset_state(pos_ned_m=pos + np.array([0, 0, -0.01]), vel_ned_m_s=(0, 0, 0.2), q_wxyz=q,
                  omega_frd_rad_s=(0, 0, 0))
    for _ in range(1500):
        p.step(0.001, [0.0] * 4)
    res = p.landing_result()
    assert res["settled"] and all(p.legs_in_contact()) and not res["tipped"]
    assert p.state.pos_ned_m[2] == pytest.approx(pos[2], abs=2e-3)


def test_plant_on_a_ridge_does_not_sit_flat():
    """Dropped level onto a ridge along north (the left / right feet on it, front / back 2/3 of the
    way down), the feet do not touch together: leg spread ~ 0.08 * 2/3 m."""
    p = Plant(PlantConfig(**QUIET, relief_kind="ridge", relief_height_m=0.08, relief_width_m=0.3,
                          relief_azimuth_deg=0.0), np.random.default_rng(0))
    pos, q = p.rest_pose(0.0, 0.0)
    p.reset_state(pos_ned_m=pos + np.array([0, 0, -0.15]), vel_ned_m_s=(0, 0, 0.3), q_wxyz=q,
                  omega_frd_rad_s=(0, 0, 0))
    for _ in range(600):
        p.step(0.001, [0.0] * 4)
    res = p.landing_result()
    assert math.isfinite(res["touchdown_time_s"])
    assert res["leg_spread_m"] == pytest.approx(0.08 * 2 / 3, abs=0.01)
    assert not res["landed_ok"]


def test_bad_relief_config():
    with pytest.raises(ValueError, match="relief_kind"):
        SlopeWorld(relief_kind="crater")
    with pytest.raises(ValueError, match="relief_width_m"):
        SlopeWorld(relief_kind="ridge", relief_height_m=0.1, relief_width_m=0.0)
    with pytest.raises(ValueError, match="roughness_amplitude_m"):
        SlopeWorld(roughness_amplitude_m=-0.01)
