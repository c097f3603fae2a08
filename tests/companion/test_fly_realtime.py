"""`companion fly --takeover` in real time over UDP against a separately started `sitl` process,
as a user runs it (both link backends); the SITL's ground truth comes from `sitl --result`."""

from __future__ import annotations

import json
import pathlib
import socket
import subprocess
import sys
import time

import pytest

import firmware_params

PARAMS = firmware_params.path(firmware_params.ALL_PARAMS)


def _free_udp_ports(n: int) -> list[int]:
    """``n`` distinct ports the OS hands out for port 0 (free now; the processes bind them next)."""
    socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(n)]
    for s in socks:
        s.bind(("127.0.0.1", 0))
    ports = [s.getsockname()[1] for s in socks]
    for s in socks:
        s.close()
    return ports


def _fly_takeover(tmp: pathlib.Path, backend: str,
                  companion_slot) -> tuple[subprocess.CompletedProcess, dict | None, pathlib.Path]:
    """One takeover landing onto 10 degrees: ``companion fly``'s CompletedProcess, the SITL's
    ``--result`` (None when it wrote none) and the MCAP log. SITL and companion inside
    ``companion_slot`` (tests/conftest.py: one companion at a time)."""
    with companion_slot:
        return _fly_takeover_now(tmp, backend)


def _fly_takeover_now(tmp: pathlib.Path, backend: str) -> tuple[subprocess.CompletedProcess, dict | None, pathlib.Path]:
    # Both processes run in real time on a shared 2-core machine: under load (load average > 3
    # seen here) the SITL process itself was starved for ~100 ms, which the default 0.1 s
    # staleness failsafe rightly catches; widened here because the gap is the test bench's.
    extra = ["--set", "failsafe.stale_telemetry_s=0.3"]
    result = tmp / "result.json"
    log = tmp / "flight.mcap"
    sitl_port, companion_port = _free_udp_ports(2)    # PX4's offboard link, on free ports
    sitl = subprocess.Popen([sys.executable, "-m", "sitl", "--start", "hover", "--height", "1",
                             "--slope-roll-deg", "10", "--offboard-local-port", str(sitl_port),
                             "--offboard-port", str(companion_port), "--no-gcs",
                             "--params", str(PARAMS), "--result", str(result), "--duration", "60"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        time.sleep(1.0)
        fly = subprocess.run([sys.executable, "-m", "companion", "fly", "--takeover",
                              "--connect", f"udpin://0.0.0.0:{companion_port}", "--backend", backend,
                              "--slope-roll-deg", "10", "--log", str(log), *extra],
                             capture_output=True, text=True, timeout=60)
    finally:
        sitl.terminate()
        sitl.wait(timeout=10)
    return fly, (json.loads(result.read_text()) if result.exists() else None), log


@pytest.mark.realtime
@pytest.mark.slow
@pytest.mark.flight.with_args(_fly_takeover)
@pytest.mark.parametrize("backend", ["pymavlink", "mavsdk"])
def test_fly_takeover_lands_in_real_time_over_udp(flight, backend):
    fly, truth, log = flight
    assert fly.returncode == 0, fly.stderr[-2000:]
    assert "landed and disarmed" in fly.stdout
    assert truth is not None, "the SITL wrote no --result"
    assert truth["touchdown_time_s"] is not None
    assert not truth["tipped"] and truth["on_patch"]
    assert truth["attitude_error_rad"] < 0.02
    assert log.stat().st_size > 10_000
