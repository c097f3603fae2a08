"""A landing with 40 ms companion -> PX4 and 20 ms PX4 -> companion latency (the default campaign
envelope's corner, issue 17) meets the campaign's success bounds: the online delay fit sees the
round trip in a quick fit (``latency.quick_window_s`` after OFFBOARD) of the hover that oscillates
under the configured 10 ms, hands it to the delay lines and the predictor, and the landing flies
with it. Lockstep SITL, nominal vehicle, 10° slope (the demo's), 2.5 m/s wind with 0.7 m/s gusts.
Without the quick fits (first fit after 1 s) this landing aborts in the settle hover (pitch 15.1°,
"predicted touchdown error too large"), as 58 of the 130 runs at 30-40 ms up and 10-20 ms down of
the 1000-run default campaign on main (before the go-around) did."""

from __future__ import annotations

import asyncio

import pytest

from companion.config import load_config
from harness.campaign.success import evaluate_success
from harness.lockstep import DemoOptions, run_lockstep

pytestmark = pytest.mark.slow


def test_landing_at_40_ms_up_and_20_ms_down_meets_the_success_bounds():
    cfg = load_config(None, {})
    res = asyncio.run(asyncio.wait_for(
        run_lockstep(cfg, DemoOptions(latency_ms=40.0, telemetry_latency_ms=20.0, wind_m_s=2.5, gust_m_s=0.7,
                                 max_sim_s=30.0)), timeout=240))
    m = res.metrics
    v = evaluate_success(res.truth, m.get("tf_s"))
    print(f"\n40 + 20 ms, wind: attitude {m['touchdown_attitude_error_rad'] * 1e3:.1f} mrad, normal "
          f"{m['normal_speed_mps']:.3f} m/s, latency estimate {m['latency_estimate_ms']:.1f} ms, flown with "
          f"{m['latency_used_ms']:.1f} ms, failures {v.codes!r}")
    assert m["mission_ok"], m["mission_reason"]
    assert v.success, v.codes
    assert m["go_arounds"] == 0, m["go_around_reasons"]
    # the landing flew with the round trip (60 ms), not the configured 10 ms
    assert abs(m["latency_used_ms"] - 60.0) <= 15.0, m["latency_used_ms"]
