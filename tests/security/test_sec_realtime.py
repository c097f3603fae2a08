"""Real time over UDP: ``sitl`` and ``companion fly`` processes, signed, and the companion killed
(SIGKILL) in the middle of the landing. PX4's offboard-loss failsafe (COM_OBL_RC_ACT = Land) must
land the vehicle, and the companion's MCAP log must be readable up to the kill."""

from __future__ import annotations

import asyncio
import logging
import signal

import pytest

from companion.clock import MonotonicClock
from companion.errors import LinkTimeout
from companion.link.pymavlink_link import PymavlinkLink
from companion.link.transport import MemoryTransport
from mavcommon.codec import MavlinkCodec
from mavcommon.signing import SigningState
from rt_harness import run_realtime
from sec_util import KEY, write_key

SAFE = {"landed", "landing", "holding"}


@pytest.mark.realtime
@pytest.mark.slow
def test_companion_killed_mid_landing_px4_lands_and_the_log_is_readable(tmp_path):
    key = write_key(tmp_path / "key.hex")
    # every frame crosses the fault proxy, a Python relay in this test process: on a shared 2-core
    # machine it stalls now and then for 0.1-0.2 s, which the 0.1 s stale-telemetry failsafe (tested
    # in lockstep, tests/companion/test_mission_sitl.py) would take for a dead link before the kill
    r = run_realtime(tmp_path / "run", key_file=key, kill_at=3.5, seed=1,   # t0 + 1.5 s
                     extra_companion_args=["--set", "failsafe.stale_telemetry_s=0.3",
                                           "--set", "estimator.max_attitude_age_s=0.3"])
    assert r.offboard_at_s is not None, r.companion_err
    if r.fault_at_s is None:     # the mission ended before the kill (a starved machine): still safe
        assert r.outcome in SAFE, (r.outcome, r.companion_err)
        pytest.skip(f"companion finished before the kill: {r.companion_err.strip()[-200:]}")
    assert r.companion_rc == -signal.SIGKILL
    assert r.outcome in ("landed", "landing"), (r.outcome, r.truth.get("mode"), r.sitl_err)
    assert any(e["reason"] == "offboard signal lost" for e in r.truth["failsafe_events"])
    assert not r.truth["tipped"]
    assert r.log_ok, "the MCAP log of the killed companion must be readable"
    assert r.log_ticks > 100


def test_signed_link_against_an_unsigned_autopilot_says_why_it_cannot_connect(caplog):
    caplog.set_level(logging.WARNING)

    async def go():
        tr = MemoryTransport()
        link = PymavlinkLink(tr, clock=MonotonicClock(), signing=SigningState(KEY), stream_rates={})
        ap = MavlinkCodec(1, 1)

        async def autopilot():
            while True:
                tr.feed(ap.encode(ap.mav.heartbeat_encode(2, 12, 129, 0, 4, 3)))
                await asyncio.sleep(0.05)
        t = asyncio.ensure_future(autopilot())
        try:
            with pytest.raises(LinkTimeout, match="dropped by MAVLink signing.*unsigned"):
                await link.start(timeout_s=0.4)
        finally:
            t.cancel()
    asyncio.run(go())
