"""Issue 7 on the SITL: the lateral mode lands on the spot, still and aligned (lockstep, real MAVLink).

The real companion (estimator, controller, mission) against the in-process SITL: mismatch "paper"
(mass +20 %, inertia -15 %, thrust coefficient -10 %, 5 mm CoM offset), 10 ms link latency,
sensor noise and the paper's xi on, from 1 m. Three representative landings (about 2 s wall each);
the full table (seeds 0-9, 10/20 deg, with and without wind, both modes) is
``python benchmarks/bench_lateral.py``.
"""

from __future__ import annotations

import asyncio

import pytest

from companion.config import load_config
from harness.lockstep import DemoOptions, LockstepRun

pytestmark = pytest.mark.slow


def _land(slope_deg: float, lateral: bool, *, wind: float = 0.0, known_point: bool = False, seed: int = 0) -> dict:
    ov = {"slope.roll_deg": slope_deg, "controller.lateral_enabled": lateral}
    if known_point:   # the landing point the mission intends (the patch centre) instead of the takeover sample
        ov["estimator.landing_point_ned_m"] = [0.0, 0.0]
    opts = DemoOptions(slope_roll_deg=slope_deg, seed=seed, mismatch="paper", wind_m_s=wind,
                       gust_m_s=0.5 if wind else 0.0, max_sim_s=40.0)
    res = asyncio.run(LockstepRun(load_config(None, ov), opts).run())
    assert res.mission.ok, res.mission.reason
    return res.metrics


def test_lateral_beats_the_paper_mode_on_a_10deg_slope() -> None:
    lat = _land(10.0, True)
    paper = _land(10.0, False)
    # the paper's mode: the thrust vector and then gravity carry the vehicle along the slope
    assert paper["tangential_speed_mps"] > 0.5 and paper["landing_point_error_m"] > 0.1
    assert lat["landing_point_error_m"] < 0.02          # includes the 1 cm noise of the takeover sample
    assert lat["tangential_speed_mps"] < 0.1
    assert lat["landing_point_error_m"] < 0.1 * paper["landing_point_error_m"]
    assert lat["tangential_speed_mps"] < 0.1 * paper["tangential_speed_mps"]
    assert lat["touchdown_attitude_error_rad"] < 3e-3
    assert lat["normal_speed_mps"] < 0.3
    assert lat["leg_spread_m"] < 0.005                  # no leg before the attitude matched
    assert abs(lat["touchdown_time_s"] - lat["tf_s"]) < 0.03


def test_lateral_20deg_slope_in_wind_lands_within_5cm() -> None:
    m = _land(20.0, True, wind=2.0, known_point=True)
    assert m["landing_point_error_m"] < 0.05
    assert m["tangential_speed_mps"] < 0.2
    assert m["touchdown_attitude_error_rad"] < 6e-3     # 20 deg: ~3-5 mrad, rotor-headroom limited
    assert m["normal_speed_mps"] < 0.35
    assert m["leg_spread_m"] < 0.006
