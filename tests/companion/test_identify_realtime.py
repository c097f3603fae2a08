"""`companion identify --takeover` in real time over UDP against a separately started `sitl`
process, as a user runs it, then the vehicle file it wrote loads as a config. Accuracy in real time
(wall-clock scheduling, a loaded 2-core machine): hover thrust within 1 % and latency within 2 ms
of the SITL's 10 ms (+ the loopback's ~2 ms round trip), as in lockstep; the rate lags only for plausibility (the lockstep tests hold
them to 10 %).

The schedule is shortened (:data:`SHORT_SCHEDULE`: 12.8 s in OFFBOARD instead of the default 21.4 s;
the default one flies in real time against PX4 in tests/px4/test_px4_identify.py and in lockstep in
test_identify_sitl.py): the same bounds hold with fewer doublets."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import pytest

import firmware_params
from companion.config import load_config
from sitl.vehicle import paper_vehicle
from tests.companion.test_fly_realtime import _free_udp_ports

PARAMS = firmware_params.path(firmware_params.ALL_PARAMS)
#: half the settle time, one thrust doublet pair, two rate doublets per axis, 2 s of hover: 12.8 s
#: of excitation (default 21.4 s). Measured with it at load 13 on 2 cores: hover thrust 0.54892
#: (± 1.1e-4), latency 12.3 ms (± 0.34), lateral rate lag 0.048 s (± 0.0005), every fit r^2 >= 0.957,
#: accepted; the analysis and report after the flight took 15.5 s instead of 22.6 s
SHORT_SCHEDULE = ["--set", "identify.settle_s=0.5", "--set", "identify.thrust_cycles=1",
                  "--set", "identify.rate_doublets=2", "--set", "identify.hover_s=2.0"]


@pytest.mark.realtime
@pytest.mark.slow
def test_identify_takeover_in_real_time_over_udp(tmp_path):
    sitl_port, companion_port = _free_udp_ports(2)
    sitl = subprocess.Popen([sys.executable, "-m", "sitl", "--start", "hover", "--height", "1.5",
                             "--slope-roll-deg", "0", "--latency-ms", "10", "--offboard-local-port", str(sitl_port),
                             "--offboard-port", str(companion_port), "--no-gcs",
                             "--params", str(PARAMS), "--duration", "90"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    out, rep = tmp_path / "vehicle.toml", tmp_path / "report"
    try:
        time.sleep(1.0)
        idf = subprocess.run([sys.executable, "-m", "companion", "identify", "--takeover",
                              "--connect", f"udpin://0.0.0.0:{companion_port}", "--out", str(out),
                              "--report", str(rep), "--slope-roll-deg", "0",
                              "--set", "failsafe.stale_telemetry_s=0.3", *SHORT_SCHEDULE],
                             capture_output=True, text=True, timeout=80)
    finally:
        sitl.terminate()
        sitl.wait(timeout=10)
    assert idf.returncode == 0, idf.stderr[-2000:]
    assert "identified in" in idf.stdout
    cfg = load_config(out)
    assert cfg.controller.vehicle.hover_thrust_norm == pytest.approx(paper_vehicle().hover_thrust_norm, rel=0.01)
    # the SITL's 10 ms plus what real time adds: UDP over loopback both ways and the SITL's 1 ms
    # physics step before it answers (2.1 ms round trip measured with --latency-ms 0)
    assert 0.010 <= cfg.controller.latency_s <= 0.0135
    assert 0.03 < cfg.controller.lateral.rate_tau_s[0] < 0.08
    summary = json.loads((rep / "summary.json").read_text())
    assert summary["accepted"] and summary["measured"]["air_time_s"] <= 30.0
