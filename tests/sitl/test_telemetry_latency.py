"""Latency in both link directions, measured with real bytes on the lockstep port.

``latency_ms`` delays what the companion writes (companion -> PX4), ``telemetry_latency_ms`` what
the autopilot sends on an Onboard link (PX4 -> companion). A TIMESYNC round trip through the
lockstep pipe therefore takes their sum, to within one 1 ms physics step; the autopilot's stamp
(``tc1``, its simulated time when it answered) splits it into the two directions.
"""

from __future__ import annotations

import pytest
from pymavlink.dialects.v20 import common as M

from sitl.plant import PlantConfig
from sitl.sim import SimConfig, Simulation

STEP_S = 0.001


def _timesync_round_trip(latency_ms: float, telemetry_latency_ms: float) -> tuple[float, float, list[float]]:
    """(round trip, uplink part, arrival times of the ATTITUDE frames) of one TIMESYNC, in sim seconds."""
    sim = Simulation(SimConfig(plant=PlantConfig(start="ground", disturbances=False, sensor_noise=False),
                               latency_ms=latency_ms, telemetry_latency_ms=telemetry_latency_ms))
    mav = M.MAVLink(None, srcSystem=245, srcComponent=190)
    mav.robust_parsing = True
    got: list[tuple[float, object]] = []
    sim.set_receiver(lambda frame: got.extend((sim.t_s, m) for m in mav.parse_buffer(frame) or ()))
    sim.run_until(0.5)
    t_send = sim.t_s
    sim.write(M.MAVLink_timesync_message(0, 987654321).pack(mav))
    while sim.t_s < t_send + 0.5 and not any(m.get_type() == "TIMESYNC" for _t, m in got):
        sim.step()
    t_rx, reply = next((t, m) for t, m in got if m.get_type() == "TIMESYNC")
    assert reply.ts1 == 987654321
    attitude = [t for t, m in got if m.get_type() == "ATTITUDE"]
    return t_rx - t_send, reply.tc1 * 1e-9 - t_send, attitude


@pytest.mark.parametrize("up_ms, down_ms", [(0.0, 0.0), (10.0, 0.0), (0.0, 15.0), (7.0, 13.0), (20.0, 30.0)])
def test_timesync_round_trip_is_the_sum_of_both_latencies(up_ms, down_ms):
    rtt, up, _ = _timesync_round_trip(up_ms, down_ms)
    assert rtt == pytest.approx((up_ms + down_ms) / 1000.0, abs=STEP_S + 1e-9)
    assert up == pytest.approx(up_ms / 1000.0, abs=STEP_S + 1e-9)        # the autopilot answered then
    assert rtt - up == pytest.approx(down_ms / 1000.0, abs=STEP_S + 1e-9)  # and its bytes waited this long


def test_telemetry_latency_shifts_the_streams_and_keeps_their_rate():
    _, _, a0 = _timesync_round_trip(0.0, 0.0)
    _, _, a25 = _timesync_round_trip(0.0, 25.0)
    # the same frames, each 25 ms later: by 0.5 s of sim time the last 25 ms are still in flight
    assert a25 == pytest.approx([t + 0.025 for t in a0[:len(a25)]], abs=1e-9)
    n0, n25 = sum(t <= 0.5 for t in a0), sum(t <= 0.5 for t in a25)
    assert n0 - n25 == pytest.approx(0.025 * 100, abs=1)   # ATTITUDE at 100 Hz on an Onboard link


def test_telemetry_latency_applies_to_onboard_links_only():
    sim = Simulation(SimConfig(plant=PlantConfig(start="ground"), telemetry_latency_ms=20.0))
    gcs = sim.add_port("gcs", "normal")
    t_default: list[float] = []
    t_gcs: list[float] = []
    sim.set_receiver(lambda _f: t_default.append(sim.t_s))
    gcs.set_receiver(lambda _f: t_gcs.append(sim.t_s))
    sim.run_until(0.1)
    assert t_gcs and min(t_gcs) <= 0.002              # the GCS link is not delayed
    assert t_default and min(t_default) >= 0.020      # the Onboard link is


@pytest.mark.parametrize("value", [-1.0, float("nan"), float("inf"), True])
def test_bad_telemetry_latency_is_refused(value):
    with pytest.raises(ValueError, match="telemetry_latency_ms"):
        SimConfig(telemetry_latency_ms=value)
