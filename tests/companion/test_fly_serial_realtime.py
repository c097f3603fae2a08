"""`companion fly --takeover` over the SITL's serial link (a pty paced at 921600 / 460800 baud, PX4's
MAV_x_RATE = baud/20) in real time, compared with the same landing over UDP: the loop timing and the
landing figures must match; the link budget line must say what was planned."""

from __future__ import annotations

import json
import re
import socket
import subprocess
import sys
import time

import pytest

import firmware_params

PARAMS = firmware_params.path(firmware_params.ALL_PARAMS)
SLOPE = ["--slope-roll-deg", "10"]
# Both processes run in real time on a shared runner: a starved SITL process is the bench's
# problem, not the link's, so the staleness failsafe is widened as in test_fly_realtime.py.
EXTRA = ["--set", "failsafe.stale_telemetry_s=0.3"]
LANDING_KEYS = ("attitude_error_rad", "roll_error_rad", "pitch_error_rad", "landing_point_error_m",
                "normal_speed_mps", "slid_m")


def _land(tmp, backend: str, baud: int | None, companion_slot) -> dict:
    """:func:`_land_now` inside ``companion_slot`` (tests/conftest.py: one companion at a time),
    the SITL's start included: a SITL waiting for its companion would fill its serial line."""
    with companion_slot:
        return _land_now(tmp, backend, baud)


def _land_now(tmp, backend: str, baud: int | None) -> dict:
    """One takeover landing; ``baud`` None: over UDP. Returns the SITL's result, loop figures and
    the companion's budget line."""
    result = tmp / "result.json"
    if baud is None:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
        s.close()
        link = ["--offboard-local-port", "0", "--offboard-port", str(port)]
        url = f"udpin://0.0.0.0:{port}"
    else:
        link = ["--serial", f"pty:{baud}"]
    sitl = subprocess.Popen([sys.executable, "-m", "sitl", "--start", "hover", "--height", "1", *SLOPE,
                             *link, "--no-gcs", "--params", str(PARAMS), "--result", str(result),
                             "--duration", "60"], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                            text=True)
    try:
        if baud is not None:
            first = sitl.stdout.readline().strip()
            assert first.startswith("serial: /dev/"), first
            url = f"serial://{first.split(': ', 1)[1]}:{baud}"
        else:
            time.sleep(1.0)
        fly = subprocess.run([sys.executable, "-m", "companion", "fly", "--takeover", "--connect", url,
                              "--backend", backend, *SLOPE, "--log", str(tmp / "flight.mcap"), *EXTRA],
                             capture_output=True, text=True, timeout=60)
    finally:
        sitl.terminate()
        out, _ = sitl.communicate(timeout=10)
    assert fly.returncode == 0, fly.stderr[-2000:]
    m = re.search(r"landed and disarmed \(loop: (\d+) ticks, (\d+) missed\)", fly.stdout)
    assert m, fly.stdout
    budget = next(line for line in fly.stderr.splitlines() if line.startswith("link budget"))
    truth = json.loads(result.read_text())
    return {"truth": truth, "ticks": int(m[1]), "missed": int(m[2]), "budget": budget,
            "serial": truth.get("serial"), "sitl_out": out}


@pytest.mark.realtime
@pytest.mark.slow
@pytest.mark.flight.with_args(_land, baud=None)       # the same landing over UDP, same backend
@pytest.mark.flight.with_args(_land)                  # this test's serial landing
@pytest.mark.parametrize("baud,backend", [(921600, "pymavlink"), (460800, "pymavlink"),
                                          (921600, "mavsdk"), (460800, "mavsdk")])
def test_takeover_lands_over_serial_like_over_udp(flight, baud, backend):
    """Compared with the same landing over UDP with the same backend (so the comparison is the
    link's, not the backend's): one UDP landing per backend serves both bauds (``flight`` marks,
    tests/conftest.py)."""
    udp_landing, ser = flight
    t_ser, t_udp = ser["truth"], udp_landing["truth"]
    for t in (t_ser, t_udp):
        assert t["touchdown_time_s"] is not None and not t["tipped"] and t["on_patch"]
        assert t["attitude_error_rad"] < 0.02
    # the landing table: same figures within what run-to-run timing jitter gives over UDP
    assert abs(t_ser["attitude_error_rad"] - t_udp["attitude_error_rad"]) < 0.01
    assert abs(t_ser["landing_point_error_m"] - t_udp["landing_point_error_m"]) < 0.05
    assert abs(t_ser["normal_speed_mps"] - t_udp["normal_speed_mps"]) < 0.15
    # loop timing: the serial link adds no missed ticks beyond the bench's own jitter
    frac = ser["missed"] / ser["ticks"]
    assert frac <= max(0.1, udp_landing["missed"] / udp_landing["ticks"] + 0.05), (ser, udp_landing)
    # the budget: what was planned, and the line kept up with it (PX4 never had to slow down)
    assert f"link budget ({baud} baud)" in ser["budget"]
    assert ("as configured" if baud == 921600 else "reduced rates") in ser["budget"]
    assert ser["serial"]["rate_mult"] == 1.0
    print(f"\n{baud} {backend}: {ser['budget']}\n  serial {ser['missed']}/{ser['ticks']} missed, UDP "
          f"{udp_landing['missed']}/{udp_landing['ticks']}; " +
          ", ".join(f"{k} {t_ser[k]:.4f} vs {t_udp[k]:.4f}" for k in LANDING_KEYS if k in t_ser))
