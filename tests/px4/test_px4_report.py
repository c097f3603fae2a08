"""``companion report LOG.mcap --ulog PX4.ulg`` on the pair of logs a real PX4 SITL flight writes.

The takeover flight with pymavlink against PX4 of test_px4_sitl.py (the same flight: :mod:`flights`
flies it once for both tests), then the report of its MCAP with PX4's ULog: the two clocks
aligned (the ULog's attitude equals the MCAP's ATTITUDE at the same boot time; PX4's thrust
setpoint follows ours by less than 50 ms and never before it), PX4's figures written, and the ground-truth
touchdown in ``px4.json`` the same as the suite's own reading of the ULog, before PX4's land
detector says landed.
"""

from __future__ import annotations

import json
import subprocess

import pytest

import flights
import px4sitl
from px4sitl import NAV_STATE_OFFBOARD

pytestmark = [pytest.mark.slow, pytest.mark.realtime]


@pytest.mark.flight.with_args(flights.takeover, autopilot="px4", backend="pymavlink")
def test_report_with_px4_ulog_of_a_takeover_flight(flight, tmp_path):
    assert flight.rc == 0, flight.err[-3000:]
    log, px4 = flight.log, flight.ap
    ulg = px4.ulogs()[-1]
    rep = tmp_path / "report"
    res = subprocess.run(px4sitl.companion_cmd("report", str(log), "--out", str(rep), "--ulog", str(ulg),
                                               "--no-replay"),
                         env=px4sitl.companion_env(), capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    for name in ("px4_height", "px4_attitude", "px4_rates", "px4_thrust", "px4_status", "px4_alignment"):
        assert (rep / f"{name}.png").stat().st_size > 10_000
    d = json.loads((rep / "px4.json").read_text())
    print(f"\nalignment: offset {d['px4_align_offset_first_s']:.4f} .. {d['px4_align_offset_last_s']:.4f} s, "
          f"±{d['px4_align_uncertainty_s'] * 1e3:.1f} ms, latency p50 {d['px4_align_latency_p50_s'] * 1e3:.1f} ms")
    assert d["px4_align_uncertainty_s"] < 0.01
    assert d["px4_attitude_match_rms_deg"] < 0.05          # same flight, same clock
    # the other direction of the link (our setpoint -> PX4) on the aligned clocks: PX4's thrust
    # setpoint follows ours, a little later, never before
    assert -d["px4_align_uncertainty_s"] <= d["px4_thrust_setpoint_lag_s"] < 0.05
    # the ground truth touchdown: as the suite reads it, and close to our touchdown detection
    ulog = px4sitl.load_ulog(ulg)
    states = px4sitl.nav_states(ulog)
    t_off = next(t for t, n, _ in states if n == NAV_STATE_OFFBOARD)
    td = px4sitl.ground_truth_touchdown(ulog, int(t_off * 1e6))
    assert d["px4_truth_touchdown_tilt_mrad"] == pytest.approx(td.tilt_mrad, abs=1.0)
    assert d["px4_truth_touchdown_v_down_m_s"] == pytest.approx(td.v_down_m_s, abs=0.05)
    # PX4's contact vs ours is a property of the flight (0.3-0.6 s apart seen), not of the alignment
    print(f"ground truth touchdown - ours: {d['px4_truth_touchdown_minus_ours_s']:+.3f} s")
    assert abs(d["px4_truth_touchdown_minus_ours_s"]) < 2.0
    assert d["px4_truth_touchdown_t_s"] < d["px4_landed_t_s"] <= d["px4_disarmed_t_s"]
    md = (rep / "summary.md").read_text()
    assert "| ground truth touchdown tilt |" in md and "![px4_rates](px4_rates.png)" in md
