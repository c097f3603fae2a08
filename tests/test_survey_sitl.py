"""The slope survey end to end (issue 18): ``slope.source = "auto"`` on the lockstep SITL through
real MAVLink bytes (the companion's mission, link and core against the in-process SITL).

The companion is told a level prior (the slope unknown to it, ``survey.prior_bound_deg`` wide),
flies the survey above the landing point, fits the plane from the SITL's rangefinders
(:data:`harness.survey_bench.TILTED_EXTRAS`: the downward id 0 plus three tilted 20° outwards) and
lands on its estimate; the figures are the SITL's ground truth. Measured figures per case are in
the README ("Finding the slope") and ``benchmarks/bench_survey.py``.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from harness.survey_bench import SurveyCase, fly
from sitl.sensors import RangeFaults

REPO = Path(__file__).resolve().parents[1]
FAULTS = RangeFaults(dropout_prob=0.03, out_of_range_prob=0.01, outlier_prob=0.01)


def test_survey_on_a_20deg_slope_in_wind_lands_as_with_the_slope_given():
    """20° roll slope, 2 m/s wind + 0.5 m/s gusts, SITL noise, seed 3: the estimate within 1.5 mrad;
    both landings within the 3 mrad precision target and within 1.5 mrad of each other. They start
    ~9 s apart (other gusts and noise), so per seed they differ by the landing's own scatter
    (benchmarks/bench_survey.py: per-seed differences to 2.5 mrad at 0-10°, means within 0.15).
    Measured (merged with main's go-around): normal error 1.06 mrad (1-sigma 0.65), survey 9.1 s,
    touchdown attitude error 1.31 mrad vs 2.32 mrad with the slope given."""
    case = SurveyCase(20.0, 90.0, 3, wind_m_s=2.0, gust_m_s=0.5)
    auto = fly(case, "auto")
    assert auto["mission_ok"], auto["mission_reason"]
    assert auto["slope_estimate_ok"] and auto["slope_estimate_error_rad"] <= 1.5e-3
    assert auto["slope_estimate_std_rad"] <= 1.5e-3
    assert auto["survey_s"] <= 10.0
    given = fly(case, "given")
    assert "slope_estimate_error_rad" not in given          # absent with the slope given
    assert auto["landed_ok"] and given["landed_ok"]
    assert auto["touchdown_attitude_error_rad"] <= 3e-3 and given["touchdown_attitude_error_rad"] <= 3e-3
    assert abs(auto["touchdown_attitude_error_rad"] - given["touchdown_attitude_error_rad"]) <= 1.5e-3


@pytest.mark.parametrize("incl, az, seed, faults", [
    pytest.param(25.0, 205.0, 1, RangeFaults(), marks=pytest.mark.slow), (12.0, 320.0, 2, FAULTS)],
    ids=["25deg", "12deg-faults"])
def test_survey_on_compound_slopes(incl, az, seed, faults):
    """Fall line off the axes (roll and pitch), 2 m/s wind + gusts; the second with 3 % dropouts,
    1 % out of range, 1 % outliers on every rangefinder. Measured: 0.19 mrad (1-sigma 0.57) and
    0.74 mrad (0.72); the same 25° seed with those faults read 1.72 mrad (0.58), with only the
    outliers 1.14, only dropouts + out of range 1.00: at 25° the fit's 1-sigma is optimistic by ~2x
    (the README's table has the spread over seeds)."""
    m = fly(SurveyCase(incl, az, seed, wind_m_s=2.0, gust_m_s=0.5, faults=faults), "auto")
    assert m["slope_estimate_ok"], m["slope_estimate_reason"]
    assert m["slope_estimate_error_rad"] <= 1.5e-3
    if faults.any:   # 4 x 50 Hz over the 7.6 s survey: ~1528 valid readings without faults (measured)
        assert m["slope_estimate_n_valid"] <= 1490       # ~4 % dropped (dropouts, out of range)


@pytest.mark.parametrize("relief, reason", [
    ((("relief_kind", "step"), ("relief_height_m", 0.08), ("relief_offset_m", 0.15), ("relief_azimuth_deg", 0.0)),
     "not planar under the footprint"),
], ids=["step"])
def test_non_planar_surface_is_refused_not_landed_on(relief, reason):
    """An 8 cm step 15 cm from the landing point (a 5 cm ridge is refused the same way: measured,
    and the fit-level test in tests/test_plane_fit_sitl.py covers step, ridge and bump)."""
    m = fly(SurveyCase(5.0, 90.0, 11, relief=relief, faults=FAULTS), "auto")
    assert not m["mission_ok"] and m["mission_reason"].startswith(f"slope survey refused: {reason}")
    assert not m["slope_estimate_ok"]
    assert not (m["touchdown_time_s"] == m["touchdown_time_s"]) and not m["landed_ok"]   # no touchdown: in the air


def test_rangefinder_that_mostly_drops_out_refuses_cleanly():
    """60 % dropouts on every rangefinder (~600 valid readings) against survey.min_points 1000:
    refused, no landing."""
    m = fly(SurveyCase(10.0, 90.0, 4, faults=RangeFaults(dropout_prob=0.6)), "auto", {"survey.min_points": 1000})
    assert not m["mission_ok"] and m["mission_reason"] == "slope survey refused: too few valid readings"
    assert not (m["touchdown_time_s"] == m["touchdown_time_s"])


@pytest.mark.slow
def test_demo_slope_auto_single_rangefinder_json_and_replay(tmp_path):
    """``companion demo --slope auto`` (the vehicle's one rangefinder, prior = the demo's 10°): the
    new JSON keys, the estimate in the table, and the log replays bit for bit (``set_slope``
    rebuilds the controller in the replayed core too). Measured: estimate 10.001° / -0.094°, error
    1.62 mrad (1-sigma 4.11), touchdown attitude error 1.54 mrad (2.08 with the slope given)."""
    log = tmp_path / "auto.mcap"
    r = subprocess.run([sys.executable, "-m", "companion", "demo", "--slope", "auto", "--json", "--log", str(log)],
                       capture_output=True, text=True, timeout=600, cwd=REPO)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "slope estimate error vs SITL (mrad)" in r.stdout
    d = json.loads(r.stdout.strip().splitlines()[-1])
    assert d["landed_ok"] and d["slope_estimate_ok"]
    assert d["slope_estimate_error_rad"] < 6e-3          # one rangefinder: ~2 mrad 1-sigma
    assert d["slope_estimate_roll_deg"] == pytest.approx(10.0, abs=0.5)
    assert 0 < d["survey_s"] <= 10.0
    r = subprocess.run([sys.executable, "-m", "companion", "replay", str(log), "--json", "--no-progress"],
                       capture_output=True, text=True, timeout=600, cwd=REPO)
    assert r.returncode == 0, r.stderr[-2000:]
    rep = json.loads(r.stdout.strip().splitlines()[-1])
    assert rep["max_setpoint_abs_diff"] == 0.0 and rep["identical"], rep
    assert math.isfinite(d["touchdown_attitude_error_rad"])
