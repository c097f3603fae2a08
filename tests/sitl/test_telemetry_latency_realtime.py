"""Latency in both directions in real time: a TIMESYNC round trip over UDP through ``sitl.udp``.

The SITL paces its physics steps on the wall clock, so the bytes it delays by
``telemetry_latency_ms`` (PX4 -> companion) and ``latency_ms`` (companion -> PX4) arrive that much
later in wall time too. Bounds allow for scheduling on a loaded 2-core machine (above: 25 ms).
"""

from __future__ import annotations

import asyncio
import socket
import threading
import time

import pytest
from pymavlink.dialects.v20 import common as M

from sitl.plant import PlantConfig
from sitl.sim import SimConfig, Simulation
from sitl.udp import LinkSpec, UdpServer
from tests.companion.fake_autopilot import free_udp_port


def _median_round_trip_s(latency_ms: float, telemetry_latency_ms: float, n: int = 5) -> float:
    local, remote = free_udp_port(), free_udp_port()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", remote))
    sock.settimeout(0.2)
    sim = Simulation(SimConfig(plant=PlantConfig(start="ground"), latency_ms=latency_ms,
                               telemetry_latency_ms=telemetry_latency_ms))
    server = UdpServer(sim, [LinkSpec("default", local, remote, "onboard")], speed=1.0)
    loop = asyncio.new_event_loop()
    started = threading.Event()

    async def serve() -> None:
        async with server:
            started.set()
            await server.run(duration_s=20.0)

    th = threading.Thread(target=lambda: loop.run_until_complete(serve()), daemon=True)
    th.start()
    mav = M.MAVLink(None, srcSystem=245, srcComponent=190)
    mav.robust_parsing = True
    rtts: list[float] = []
    try:
        assert started.wait(5.0)
        for i in range(n):
            ts1 = 1000 + i
            t0 = time.monotonic()
            sock.sendto(M.MAVLink_timesync_message(0, ts1).pack(mav), ("127.0.0.1", local))
            mav.seq = (mav.seq + 1) & 0xFF
            while time.monotonic() < t0 + 2.0:
                try:
                    data, _ = sock.recvfrom(65535)
                except socket.timeout:
                    continue
                if any(m.get_type() == "TIMESYNC" and m.ts1 == ts1 for m in mav.parse_buffer(data) or ()):
                    rtts.append(time.monotonic() - t0)
                    break
    finally:
        loop.call_soon_threadsafe(server.stop)
        th.join(5.0)
        if not th.is_alive():
            loop.close()
        sock.close()
    assert len(rtts) == n, f"only {len(rtts)} of {n} TIMESYNC replies"
    return sorted(rtts)[n // 2]


@pytest.mark.parametrize("up_ms, down_ms", [(10.0, 30.0), (0.0, 40.0)])
def test_realtime_round_trip_holds_both_latencies(up_ms, down_ms):
    rtt = _median_round_trip_s(up_ms, down_ms)
    want = (up_ms + down_ms) / 1000.0
    assert want - 0.001 <= rtt <= want + 0.025
