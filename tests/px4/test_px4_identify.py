"""`companion identify --takeover` against real PX4 (SIH): the procedure runs through PX4's own
OFFBOARD, hands back to Hold, and what it measures matches SIH's airframe (hover thrust
1 kg x g / 4 x 5 N = 0.490, thrust gain 20 m/s^2 per unit). About 45 s of real time.

On SIH the identification is refused (exit 1): its IMU leaves a residual twice its white noise on
the collective fit (r2 ~0.2), so the values are checked in the report, which is written either way."""

from __future__ import annotations

import json

import pytest

import flights
import px4sitl
from px4sitl import NAV_STATE_AUTO_LOITER, NAV_STATE_OFFBOARD

pytestmark = [pytest.mark.slow, pytest.mark.realtime]


@pytest.mark.flight.with_args(flights.identify_takeover)
def test_identify_takeover_on_px4_sih_measures_the_airframe(flight):
    assert flight.rc in (0, 1), flight.err[-3000:]
    s = json.loads((flight.notes["report"] / "summary.json").read_text())
    assert not any("stopped" in x for x in s["refused"]), s["refused"]
    assert s["values"]["controller.vehicle.hover_thrust_norm"] == pytest.approx(0.490, rel=0.02)
    assert s["measured"]["thrust_gain_m_s2"]["value"] == pytest.approx(20.0, rel=0.03)
    assert s["values"]["controller.latency_s"] < 0.005            # loopback, no link latency
    assert 0.02 < s["values"]["controller.lateral.rate_tau_s"][0] < 0.1
    ulog = px4sitl.load_ulog(flight.ap.ulogs()[-1])
    nav = [n for _, n, _ in px4sitl.nav_states(ulog)]
    assert NAV_STATE_OFFBOARD in nav
    assert nav[nav.index(NAV_STATE_OFFBOARD):][-1] == NAV_STATE_AUTO_LOITER    # handed back to Hold
