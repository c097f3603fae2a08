"""MavsdkLink (MAVSDK 4 native binding) against the pymavlink fake autopilot over UDP, real time."""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
from typing import Any, AsyncIterator, Awaitable, Callable

import pytest

from companion.errors import CommandRejected, LinkError, LinkTimeout
from companion.link.factory import open_link
from companion.link.mavsdk_link import FLIGHT_MODE_TO_PX4, MavsdkLink
from companion.types import (AttitudeSample, DistanceSample, ImuSample, LocalPositionSample,
                             RateThrustSetpoint, VehicleStatus)
from fake_autopilot import UdpFakeAutopilot, free_udp_port, sitl_cut, sitl_udp_flight, sitl_udp_link

pytestmark = pytest.mark.realtime


def run(fn: Callable[[], Awaitable[Any]], timeout_s: float = 30.0) -> Any:
    async def main() -> Any:
        async with asyncio.timeout(timeout_s):
            return await fn()
    return asyncio.run(main())


@contextlib.asynccontextmanager
async def session(**kw: Any) -> AsyncIterator[tuple[MavsdkLink, UdpFakeAutopilot, list[Any]]]:
    port = free_udp_port()
    async with UdpFakeAutopilot(remote=("127.0.0.1", port)) as fa:
        link = MavsdkLink(f"udpin://127.0.0.1:{port}", **kw)
        samples: list[Any] = []
        link.add_sample_listener(lambda s, t: samples.append(s))
        try:
            await link.start(timeout_s=5.0)
            yield link, fa, samples
        finally:
            await link.close()


def commands(fa: UdpFakeAutopilot, cmd: int) -> list[Any]:
    return [m for m in fa.fake.received if m.get_type() == "COMMAND_LONG" and m.command == cmd]


def test_mavsdk_link_discovery_identity_and_streams() -> None:
    async def body() -> None:
        async with session(stream_rates={30: 200.0, 105: 100.0, 32: 50.0, 132: 20.0, 245: 5.0}) as (link, fa, samples):
            assert (link.target_system, link.target_component) == (1, 1)
            # set_rate_* calls reached the autopilot as SET_MESSAGE_INTERVAL, after Action's 1 Hz request
            assert fa.fake.intervals_us == pytest.approx({30: 5000, 105: 10000, 32: 20000, 132: 50000, 245: 200000})
            assert all(r == 0 for r in link.stream_results.values())
            await link.wait_for_status(lambda s: True, timeout_s=3)   # first HEARTBEAT after discovery
            samples.clear()
            await asyncio.sleep(1.0)
            hbs = [m for m in fa.fake.received if m.get_type() == "HEARTBEAT"]
            assert hbs and (hbs[0].type, hbs[0].get_srcSystem(), hbs[0].get_srcComponent()) == (18, 1, 191)
        n = {t: sum(isinstance(s, t) for s in samples) for t in
             (AttitudeSample, ImuSample, LocalPositionSample, DistanceSample, VehicleStatus)}
        assert 120 <= n[AttitudeSample] <= 230
        assert 60 <= n[ImuSample] <= 120
        assert 30 <= n[LocalPositionSample] <= 60
        assert 10 <= n[DistanceSample] <= 25
        assert n[VehicleStatus] >= 3
        att = next(s for s in samples if isinstance(s, AttitudeSample))
        assert (att.roll_rad, att.pitch_rad, att.yaw_rad) == pytest.approx((0.1, -0.2, 0.3))
        d = next(s for s in samples if isinstance(s, DistanceSample))
        assert (d.distance_m, d.min_m, d.max_m) == pytest.approx((2.5, 0.1, 12.0))
        assert math.isfinite(d.t_boot_s)
    run(body)


def test_mavsdk_link_plugins_telemetry() -> None:
    async def body() -> None:
        async with session(telemetry="plugins", stream_rates={30: 100.0, 105: 50.0, 32: 50.0, 132: 20.0}) as (
                link, fa, samples):
            await asyncio.sleep(0.8)
            await link.arm()
            st = await link.wait_for_status(lambda s: s.armed, timeout_s=3)
            assert st.custom_mode == 3 << 16          # POSCTL rebuilt from FlightMode
        kinds = {type(s) for s in samples}
        assert {AttitudeSample, ImuSample, LocalPositionSample, DistanceSample, VehicleStatus} <= kinds
        att = next(s for s in samples if isinstance(s, AttitudeSample))
        assert (att.roll_rad, att.pitch_rad, att.yaw_rad) == pytest.approx((0.1, -0.2, 0.3), abs=1e-6)
        assert att.rollspeed_rad_s == pytest.approx(0.01)
        lp = next(s for s in samples if isinstance(s, LocalPositionSample))
        assert lp.pos_ned_m == pytest.approx((1, 2, -3))
    run(body)


def test_mavsdk_link_arm_offboard_hold_land() -> None:
    async def body() -> None:
        async with session(stream_rates={}) as (link, fa, samples):
            await link.arm()
            assert (await link.wait_for_status(lambda s: s.armed, timeout_s=3)).armed
            with pytest.raises(CommandRejected) as ei:   # MAVSDK refuses locally: no setpoint yet
                await link.set_px4_mode(6)
            assert (ei.value.command, ei.value.result) == (176, 1)
            # a setpoint, then let it go stale: the autopilot rejects (TEMPORARILY_REJECTED)
            fa.fake.last_setpoint_ns = None
            link.send_rates(RateThrustSetpoint(0.0, 0.0, 0.0, 0.3), 0)
            fa.fake.last_setpoint_ns = -10**12
            orig = fa.fake._on_set_attitude_target
            fa.fake._on_set_attitude_target = lambda m: None   # type: ignore[method-assign]
            with pytest.raises(CommandRejected) as ei:
                await link.set_px4_mode(6)
            assert ei.value.result == 1                        # exact MAV_RESULT, not MAVSDK's DENIED
            fa.fake._on_set_attitude_target = orig             # type: ignore[method-assign]
            t_end = time.monotonic() + 1.0
            while time.monotonic() < t_end:                    # >= 1 s of streaming at 100 Hz
                link.send_rates(RateThrustSetpoint(0.0, 0.0, 0.0, 0.3), 0)
                await asyncio.sleep(0.01)
            await link.set_px4_mode(6)
            st = await link.wait_for_status(lambda s: s.main_mode == 6, timeout_s=3)
            assert st.custom_mode == 6 << 16
            sp = fa.fake.setpoints[-1]
            assert sp.type_mask == 128 and sp.thrust == pytest.approx(0.3)
            assert commands(fa, 176)[-1].param2 == 6
            await link.hold()                                  # offboard.stop() -> AUTO.LOITER
            assert fa.fake.custom_mode == (4 << 16) | (3 << 24)
            await link.set_px4_mode(3)                         # other modes: DO_SET_MODE via MavlinkDirect
            assert fa.fake.custom_mode == 3 << 16
            assert (commands(fa, 176)[-1].param1, commands(fa, 176)[-1].param2) == (1, 3)
            with pytest.raises(CommandRejected) as ei:         # fake answers NAV_LAND with UNSUPPORTED
                await link.land()
            assert (ei.value.command, ei.value.result) == (21, 3)
            await link.disarm()
            assert (await link.wait_for_status(lambda s: not s.armed, timeout_s=3)).armed is False
    run(body)


def test_mavsdk_link_send_rates_conversion_and_validation() -> None:
    async def body() -> None:
        link0 = MavsdkLink("udpin://127.0.0.1:14999")
        with pytest.raises(LinkError, match="before start"):
            link0.send_rates(RateThrustSetpoint(0, 0, 0, 0.5), 0)
        async with session(stream_rates={}) as (link, fa, _):
            recs: list[Any] = []
            link.add_message_listener(lambda *a: recs.append(a))
            for bad in (math.nan, math.inf):
                with pytest.raises(ValueError, match="non-finite"):
                    link.send_rates(RateThrustSetpoint(bad, 0.0, 0.0, 0.5), 0)
            assert link.counters["setpoints_sent"] == 0 and not fa.fake.setpoints
            link.send_rates(RateThrustSetpoint(0.1, -0.2, math.pi, 0.55), 0)
            await asyncio.sleep(0.1)
            sp = fa.fake.setpoints[0]
            assert (sp.body_roll_rate, sp.body_pitch_rate, sp.body_yaw_rate, sp.thrust) == pytest.approx(
                (0.1, -0.2, math.pi, 0.55), rel=1e-6)
            assert len(fa.fake.setpoints) >= 2          # MAVSDK repeats it (20 Hz) by itself
            outs = [r for r in recs if r[0] == "out"]
            assert outs[0][1] == "SET_ATTITUDE_TARGET" and outs[0][3] == b""
            async with asyncio.timeout(3):
                while not any(r[0] == "in" and r[1] == "HEARTBEAT" for r in recs):
                    await asyncio.sleep(0.01)
            hb = next(r for r in recs if r[0] == "in" and r[1] == "HEARTBEAT")
            assert hb[2]["autopilot"] == 12 and hb[2]["mavpackettype"] == "HEARTBEAT"
    run(body)


def test_mavsdk_link_params_int32_real32() -> None:
    async def body() -> None:
        async with session(stream_rates={}) as (link, fa, _):
            assert await link.param_read("SYS_AUTOSTART") == (4001, 6)
            assert await link.param_read("MPC_THR_HOVER") == (0.5, 9)
            assert await link.param_set("SYS_AUTOSTART", -4194305, 6) == -4194305
            assert fa.fake.params["SYS_AUTOSTART"] == (-4194305, 6)
            assert await link.param_set("MPC_THR_HOVER", 0.42, 9) == pytest.approx(0.42)
            allp = await link.param_fetch_all()
            assert allp["SYS_AUTOSTART"] == (-4194305, 6) and allp["COM_OF_LOSS_T"] == (1.0, 9)
            with pytest.raises(ValueError):
                await link.param_set("X", 1, 3)
            with pytest.raises(LinkError):
                await link.param_read("NO_SUCH_PARAM")
    run(body)


def test_mavsdk_link_command_timeout_and_command_long() -> None:
    async def body() -> None:
        async with session(stream_rates={}) as (link, fa, _):
            assert await link.command_long(511, 31, 20000) == 0
            assert fa.fake.intervals_us[31] == 20000
            with pytest.raises(CommandRejected) as ei:
                await link.command_long(12345)              # fake: UNSUPPORTED
            assert ei.value.result == 3
            # NaN params ("not given", as NAV_TAKEOFF's position) reach the autopilot as NaN
            with pytest.raises(CommandRejected):
                await link.command_long(12346, math.nan, 2.0, math.nan)
            sent = [m for m in commands(fa, 12346)][-1]
            assert math.isnan(sent.param1) and sent.param2 == 2.0 and math.isnan(sent.param3)
            with pytest.raises(ValueError, match="inf"):
                await link.command_long(12346, math.inf)
            fa.fake.drop_commands.add(400)
            t0 = time.monotonic()
            with pytest.raises(LinkTimeout):
                await link.arm()
            assert 1.5 < time.monotonic() - t0 < 4.0         # MAVSDK's own 2 s
            fa.fake.drop_commands.add(176)
            with pytest.raises(LinkTimeout):
                await link.command_long(176, 1, 3, 0)
    run(body)


def test_mavsdk_link_start_errors() -> None:
    async def body() -> None:
        port = free_udp_port()
        link = MavsdkLink(f"udpin://127.0.0.1:{port}", stream_rates={})
        t0 = time.monotonic()
        with pytest.raises(LinkTimeout, match="no autopilot"):
            await link.start(timeout_s=0.5)
        assert time.monotonic() - t0 < 3.0
        await link.close()
        with pytest.raises(LinkError, match="memory"):
            MavsdkLink("memory://")
        with pytest.raises(LinkError, match="no host"):
            MavsdkLink("udpin://:14540")
        with pytest.raises(ValueError):
            MavsdkLink("udpin://127.0.0.1:1", telemetry="grpc")
    run(body)


def test_mavsdk_link_factory_and_mode_table() -> None:
    link = open_link("udpin://127.0.0.1:14999", backend="mavsdk", sysid=1, compid=191)
    assert isinstance(link, MavsdkLink)
    with pytest.raises(LinkError, match="URL"):
        open_link(object(), backend="mavsdk")  # type: ignore[arg-type]
    assert FLIGHT_MODE_TO_PX4["OFFBOARD"] == (6, 0) and FLIGHT_MODE_TO_PX4["HOLD"] == (4, 3)
    from mavsdk.plugins.telemetry import FlightMode
    assert set(FLIGHT_MODE_TO_PX4) == {m.name for m in FlightMode}


def test_mavsdk_link_sitl_udp_realtime() -> None:
    async def body() -> None:
        async with sitl_udp_link(MavsdkLink) as (link, server, names):
            # EXTENDED_SYS_STATE: ours (5 Hz) won over Action's 1 Hz; t_boot_ms is MAVSDK's own
            await sitl_udp_flight(link, names, lambda: 0, status_timeout_s=3,
                                  extra_counts={"EXTENDED_SYS_STATE": (3, 7)})
            assert server.sim.endpoint.stats.get("setpoints_accepted", 0) > 100
            sitl_cut(server, True)
            with pytest.raises(LinkTimeout):
                await link.arm()
    run(body, 60)


def test_fix_serial_polling_sets_vmin_on_a_polling_tty() -> None:
    import os
    import termios
    from companion.link.mavsdk_link import fix_serial_polling
    import tty
    master, slave = os.openpty()
    try:
        tty.setraw(slave)
        attrs = termios.tcgetattr(slave)
        attrs[6][termios.VMIN], attrs[6][termios.VTIME] = 0, 0       # as MAVSDK 4.1 sets it
        termios.tcsetattr(slave, termios.TCSANOW, attrs)
        path = os.ttyname(slave)
        assert fix_serial_polling(path) is True
        assert termios.tcgetattr(slave)[6][termios.VMIN] == 1        # the tty's setting, any fd
        assert fix_serial_polling(path) is False                     # already waits: unchanged
    finally:
        os.close(master)
        os.close(slave)
    with pytest.raises(LinkError, match="not a terminal"):
        fix_serial_polling("/dev/null")


def test_mavsdk_link_over_a_serial_pty_does_not_spin_a_core() -> None:
    """MAVSDK 4.1 over a tty (a pty served by the fake autopilot at ~450 frames/s): without
    ``fix_serial_polling`` its receive thread took a whole core (98 % measured, 4 % with it)."""
    import os
    import threading
    from fake_autopilot import FakeAutopilot
    master, slave = os.openpty()
    os.set_blocking(master, False)
    fake = FakeAutopilot()
    fake.intervals_us = {30: 4000.0, 105: 20000.0, 32: 20000.0, 132: 50000.0}
    fake._next_due = {m: 0 for m in fake.intervals_us}     # streaming from the start
    stop = threading.Event()

    def serve() -> None:
        t0 = time.monotonic_ns()
        while not stop.is_set():
            fake.advance(time.monotonic_ns() - t0)
            for frame in fake.take_output():
                try:
                    os.write(master, frame)
                except BlockingIOError:
                    pass
            try:
                fake.receive(os.read(master, 4096))
            except BlockingIOError:
                pass
            time.sleep(0.002)

    server = threading.Thread(target=serve, daemon=True)
    server.start()

    async def body() -> float:
        link = MavsdkLink(f"serial://{os.ttyname(slave)}:921600", stream_rates={})
        n = 0
        try:
            await link.start(timeout_s=5.0)
            await asyncio.sleep(0.5)
            r0, w0 = os.times(), time.monotonic()
            await asyncio.sleep(2.0)
            r1, w1 = os.times(), time.monotonic()
            n = link.counters["rx_frames"]
        finally:
            await link.close()
        assert n > 500
        return ((r1.user - r0.user) + (r1.system - r0.system)) / (w1 - w0)

    try:
        cpu = run(body)
    finally:
        stop.set()
        server.join(2.0)
        os.close(master)
        os.close(slave)
    print(f"\nMAVSDK over a pty: {cpu:.0%} of a core")
    assert cpu < 0.4, f"{cpu:.0%} of a core"       # the spin alone was ~100 %
