"""The campaign's envelope (issue 17): slope as inclination + fall-line azimuth, the old roll/pitch
names, friction reaching the SITL's contact model, the stress envelope, the one-sided Wilson bound,
first-attempt success, and the edge maps (inclination x latency / friction)."""

from __future__ import annotations

import dataclasses
import math
import zlib

import numpy as np
import pytest

from companion.errors import ConfigError
from harness.campaign.envelope import (
    default_envelope,
    drawn_names,
    inclination_from_roll_pitch,
    load_envelope,
    parse_envelope,
    roll_pitch_from_inclination,
    sample_conditions,
)
from harness.campaign.report import edge_maps, read_csv, summarize, summary_markdown, write_csv, write_plots
from harness.campaign.run import LandingSpec
from harness.campaign.stats import success_grid, wilson_interval, wilson_lower_bound
from sitl.world import SlopeWorld


# ----------------------------------------------------------------------------- envelope names
def test_slope_angles_are_the_plane_the_sitl_builds():
    # the upward normal leans towards the fall line: (sin a cos b, sin a sin b, -cos a) in NED
    for incl, az in ((0.0, 0.0), (20.0, 0.0), (20.0, 90.0), (25.0, 200.0), (35.0, 315.0), (12.0, 123.0)):
        roll, pitch = roll_pitch_from_inclination(incl, az)
        n = SlopeWorld(roll, pitch).plane_normal_ned
        a, b = math.radians(incl), math.radians(az)
        assert n == pytest.approx((math.sin(a) * math.cos(b), math.sin(a) * math.sin(b), -math.cos(a)), abs=1e-12)
        back = inclination_from_roll_pitch(roll, pitch)
        assert back[0] == pytest.approx(incl, abs=1e-9)
        if incl > 0:
            assert (back[1] - az + 180.0) % 360.0 - 180.0 == pytest.approx(0.0, abs=1e-9)
    # azimuth 90 (falls to east) is a pure roll slope, 180 (falls to south) a pure pitch one
    assert roll_pitch_from_inclination(20.0, 90.0) == pytest.approx((20.0, 0.0), abs=1e-12)
    assert roll_pitch_from_inclination(20.0, 180.0) == pytest.approx((0.0, 20.0), abs=1e-12)


def test_default_draws_inclination_azimuth_friction_and_derives_roll_pitch():
    env = default_envelope()
    assert env.slope == "angles" and tuple(n for n, _, _ in env.ranges) == drawn_names("angles")
    incl = []
    for i in range(40):
        c = sample_conditions(3, i, env)
        assert 0.0 <= c.slope_inclination_deg <= 25.0 and 0.0 <= c.slope_azimuth_deg <= 360.0
        assert 0.5 <= c.friction_mu <= 0.9
        assert (c.slope_roll_deg, c.slope_pitch_deg) == roll_pitch_from_inclination(c.slope_inclination_deg,
                                                                                     c.slope_azimuth_deg)
        # every default run is physically landable: below the friction angle of its feet
        assert c.slope_inclination_deg < c.friction_angle_deg
        incl.append(c.slope_inclination_deg)
    assert max(incl) > 15.0


def test_old_roll_pitch_names_still_work_and_draw_what_they_drew():
    env = parse_envelope("[conditions]\nslope_roll_deg = [0.0, 10.0]\n")
    assert env.slope == "roll_pitch" and tuple(n for n, _, _ in env.ranges) == drawn_names("roll_pitch")
    # what the file leaves out of the old slope pair and the friction: the first envelope's values
    assert env.range_of("slope_pitch_deg") == (0.0, 30.0) and env.range_of("friction_mu") == (0.6, 0.6)
    c = sample_conditions(7, 4, env)
    # the old draw: the condition's own stream, uniform on its range
    stream = np.random.default_rng(np.random.SeedSequence([7, 4, zlib.crc32(b"slope_roll_deg")]))
    assert c.slope_roll_deg == float(stream.uniform(0.0, 10.0))
    assert (c.slope_inclination_deg, c.slope_azimuth_deg) == inclination_from_roll_pitch(c.slope_roll_deg,
                                                                                         c.slope_pitch_deg)
    assert c.friction_mu == 0.6
    assert parse_envelope(env.to_toml()).ranges == env.ranges             # round trip keeps the old names
    # a sweep over an old name on the default envelope switches it to roll/pitch
    sw = default_envelope().with_fixed("slope_roll_deg", 12.0)
    assert sw.slope == "roll_pitch" and sample_conditions(1, 0, sw).slope_roll_deg == 12.0
    back = env.with_fixed("slope_inclination_deg", 5.0)
    assert back.slope == "angles" and back.range_of("slope_azimuth_deg") == (0.0, 360.0)
    # friction given in an old-style file is honoured
    assert parse_envelope("[conditions]\nslope_pitch_deg = 5\nfriction_mu = 0.8\n").range_of("friction_mu") == (0.8, 0.8)


def test_envelope_bad_slope_and_friction_ranges_are_clear_errors():
    with pytest.raises(ConfigError, match=r"slope_inclination_deg.*allowed range"):
        parse_envelope("[conditions]\nslope_inclination_deg = [0, 50]\n")
    with pytest.raises(ConfigError, match=r"conditions.slope_inclination_deg.*low must be <= high"):
        parse_envelope("[conditions]\nslope_inclination_deg = [20, 10]\n")
    with pytest.raises(ConfigError, match=r"conditions.friction_mu.*allowed range"):
        parse_envelope("[conditions]\nfriction_mu = [0.0, 0.5]\n")
    with pytest.raises(ConfigError, match=r"slope_roll_deg, slope_azimuth_deg.*not both"):
        parse_envelope("[conditions]\nslope_roll_deg = 5\nslope_azimuth_deg = 90\n")
    with pytest.raises(ConfigError, match=r"friction_mu.*expected a number"):
        parse_envelope("[conditions]\nfriction_mu = 'rubber'\n")


def test_stress_envelope_by_name():
    s = load_envelope("stress")
    assert s.range_of("slope_inclination_deg") == (0.0, 35.0) and s.range_of("latency_ms") == (0.0, 60.0)
    lo, hi = s.range_of("friction_mu")
    assert math.degrees(math.atan(lo)) < 35.0 < math.degrees(math.atan(hi))   # both sides of the edge
    d = default_envelope()
    for name in ("mass_factor", "thrust_coeff_factor", "wind_speed_m_s", "noise_scale", "start_height_m"):
        assert s.range_of(name) == d.range_of(name)
    assert load_envelope("default") == d
    assert parse_envelope(s.to_toml()).ranges == s.ranges


# ----------------------------------------------------------------------------- friction -> the plant
def _rest_on_slope(mu: float, incl_deg: float, t_s: float = 1.5) -> float:
    """A campaign run's simulation (its plumbing, disarmed, resting on the slope): how far it slid."""
    env = parse_envelope(f"[conditions]\nslope_inclination_deg = {incl_deg}\nslope_azimuth_deg = 90.0\n"
                         f"friction_mu = {mu}\nnoise_scale = 0.0\ngust_std_m_s = 0.0\nwind_speed_m_s = 0.0\n")
    spec = LandingSpec(0, 0, sample_conditions(0, 0, env), env.max_sim_s)
    sim = spec.build_sim()
    assert sim.cfg.plant.friction_mu == mu
    from sitl.sim import Simulation
    cfg = dataclasses.replace(sim.cfg, plant=dataclasses.replace(sim.cfg.plant, start="slope", disturbances=False))
    sim = Simulation(cfg)
    assert sim.plant.legs_in_contact() == (True, True, True, True)
    sim.run_until(0.3)
    p0 = np.array(sim.plant.state.pos_ned_m)
    sim.run_until(0.3 + t_s)
    return float(np.linalg.norm(np.array(sim.plant.state.pos_ned_m) - p0))


def test_friction_condition_reaches_the_contact_model():
    incl = 28.0                      # tan(28 deg) = 0.53
    assert _rest_on_slope(0.8, incl) < 1e-3          # above the friction angle's mu: holds
    assert _rest_on_slope(0.4, incl) > 0.5           # below: slides, a = g (sin - mu cos) ~ 1.2 m/s^2


# ----------------------------------------------------------------------------- Wilson bound, first attempt
def test_one_sided_wilson_lower_bound_matches_the_formula():
    z = 1.6448536269514722           # Phi^-1(0.95)
    for k, n in ((995, 1000), (60, 60), (31, 100), (0, 20)):
        p = k / n
        by_hand = (p + z * z / (2 * n) - z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))) / (1 + z * z / n)
        assert wilson_lower_bound(k, n) == pytest.approx(max(0.0, by_hand), abs=1e-12)
    assert wilson_lower_bound(1000, 1000) == pytest.approx(1000 / (1000 + z * z), rel=1e-12)  # k = n closed form
    assert wilson_lower_bound(995, 1000) == pytest.approx(0.98976, abs=1e-5)   # 99.5 % of 1000: bound 98.98 %
    assert wilson_lower_bound(995, 1000) == wilson_interval(995, 1000, 0.90)[0]
    with pytest.raises(ValueError, match="confidence"):
        wilson_lower_bound(5, 10, 0.4)


def test_summary_reports_first_attempt_success_and_the_bound_separately():
    env = default_envelope()
    rows = []
    for i in range(10):
        r = dict(sample_conditions(0, i, env).as_dict(), index=i, success=i < 8, failures="" if i < 8 else "slid",
                 status="completed")
        if i in (1, 2):
            r["go_arounds"] = 1 if i == 1 else 2      # landed, but not on the first approach
        rows.append(r)
    s = summarize(rows, env)
    assert s["successes"] == 8 and s["first_attempt_successes"] == 6
    assert s["first_attempt_success_rate"] == 0.6 and s["runs_with_go_around"] == 2 and s["go_arounds_total"] == 3
    assert s["success_wilson_lower_bound"] == wilson_lower_bound(8, 10)
    assert s["first_attempt_wilson_lower_bound"] == wilson_lower_bound(6, 10)
    assert s["success_ci_low"] == wilson_interval(8, 10)[0]               # the old keys keep their meaning
    md = summary_markdown(s)
    assert "first-attempt success" in md and "one-sided 95 % Wilson lower bound" in md


# ----------------------------------------------------------------------------- edge maps
def test_edge_map_grid_from_a_synthetic_csv(tmp_path):
    # (inclination, latency, mu, success): cells chosen by hand
    runs = [(2.0, 5.0, 0.45, True), (4.9, 9.9, 0.95, True), (7.0, 5.0, 0.55, False), (34.0, 59.0, 0.41, False),
            (35.0, 60.0, 1.0, True), (31.0, 55.0, 0.9, True), (12.0, 25.0, 0.7, False), (12.5, 29.0, 0.75, True)]
    rows = [{"index": i, "slope_inclination_deg": a, "latency_ms": lat, "friction_mu": mu, "success": ok,
             "failures": "" if ok else "slid"} for i, (a, lat, mu, ok) in enumerate(runs)]
    write_csv(rows, tmp_path / "runs.csv")
    back = read_csv(tmp_path / "runs.csv")
    assert back[3]["success"] is False and back[3]["latency_ms"] == 59.0

    g = success_grid(back, "slope_inclination_deg", [0, 5, 10, 15, 20, 25, 30, 35], "latency_ms",
                     [0, 10, 20, 30, 40, 50, 60])
    n, k = np.array(g["n"]), np.array(g["successes"])
    assert n.shape == (7, 6) and n.sum() == 8 and g["runs_outside"] == 0
    assert (n[0, 0], k[0, 0]) == (2, 2)          # 2 and 4.9 deg at 5 and 9.9 ms
    assert (n[1, 0], k[1, 0]) == (1, 0)
    assert (n[2, 2], k[2, 2]) == (2, 1)          # 12 and 12.5 deg at 25 and 29 ms
    assert (n[6, 5], k[6, 5]) == (3, 2)          # the last cell includes its upper edges (35 deg, 60 ms)
    assert math.isnan(g["success_rate"][3][3]) and g["success_rate"][2][2] == 0.5

    maps = edge_maps(back, load_envelope("stress"))
    assert [(m["x"], m["y"]) for m in maps] == [("slope_inclination_deg", "latency_ms"),
                                                ("slope_inclination_deg", "friction_mu")]
    assert maps[0]["x_edges"] == [0.0, 5.0, 10.0, 15.0, 20.0, 25.0, 30.0, 35.0] and maps[0]["n"] == g["n"]
    fm = maps[1]
    assert len(fm["y_edges"]) == 7 and fm["y_edges"][0] == 0.4 and fm["y_edges"][-1] == pytest.approx(1.0)
    assert sum(map(sum, fm["n"])) == 8
    assert fm["friction_angle_deg"] == pytest.approx([math.degrees(math.atan(0.4)), 45.0])
    s = summarize(back, load_envelope("stress"))
    assert [(m["n"], m["successes"], m["x_edges"], m["y_edges"]) for m in s["edge_maps"]] == \
        [(m["n"], m["successes"], m["x_edges"], m["y_edges"]) for m in maps]
    assert "edge_maps.png" in write_plots(back, tmp_path, s) and (tmp_path / "edge_maps.png").stat().st_size > 0
    with pytest.raises(ValueError, match="latency_ms"):
        success_grid(back, "slope_inclination_deg", [0, 35], "latency_ms", [10, 10])
