"""The landing holds with link latency anywhere in 0-40 ms (issue 16): the companion estimates the
rate path's delay in flight (:mod:`companion.estimation.latency`), hands it to the controller's
delay lines and plan lead, and predicts its roll/pitch/height feedback over the delay beyond the
configured one. Lockstep SITL, nominal vehicle, 10° slope, the issue's table bounds at touchdown."""

from __future__ import annotations

import asyncio

import pytest

from companion.config import load_config
from harness.lockstep import DemoOptions, run_lockstep

pytestmark = pytest.mark.slow

MAX_ATTITUDE_ERROR_RAD = 0.003
MAX_POINT_ERROR_M = 0.02
MAX_NORMAL_SPEED_M_S = 0.3


def _land(latency_ms: float, seed: int = 0, **over):
    cfg = load_config(None, over)
    res = asyncio.run(asyncio.wait_for(run_lockstep(cfg, DemoOptions(latency_ms=latency_ms, seed=seed)),
                                       timeout=240))
    return res.metrics


@pytest.mark.parametrize("latency_ms", [0.0, 20.0, 40.0])
def test_landing_holds_at_this_latency(latency_ms):
    m = _land(latency_ms)
    print(f"\n{latency_ms:g} ms: attitude {m['touchdown_attitude_error_rad'] * 1e3:.2f} mrad, point "
          f"{m['landing_point_error_m'] * 100:.2f} cm, normal {m['normal_speed_mps']:.3f} m/s, latency estimate "
          f"{m['latency_estimate_ms']:.1f} ms, flown with {m['latency_used_ms']:.1f} ms")
    assert m["landed_ok"], m["mission_reason"]
    assert abs(m["touchdown_attitude_error_rad"]) <= MAX_ATTITUDE_ERROR_RAD
    assert m["landing_point_error_m"] <= MAX_POINT_ERROR_M
    assert m["normal_speed_mps"] <= MAX_NORMAL_SPEED_M_S
    # the landing flew with the estimate, or with the configured 10 ms when the estimate agreed
    used = m["latency_used_ms"]
    assert used == 10.0 or abs(used - latency_ms) <= 12.0, used


def test_at_40_ms_the_configured_latency_alone_does_not_land():
    # the same landing without the online estimate (the delay lines keep controller.latency_s = 10 ms)
    m = _land(40.0, **{"latency.enabled": False})
    assert m["latency_used_ms"] == 10.0
    assert not (m["landed_ok"] and abs(m["touchdown_attitude_error_rad"]) <= MAX_ATTITUDE_ERROR_RAD)
