"""PymavlinkLink against a pymavlink-scripted fake autopilot, in lockstep (ManualClock) and over UDP."""

from __future__ import annotations

import asyncio
import contextlib
import math
import struct
import time
from typing import Any, AsyncIterator, Awaitable, Callable

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.clock import ManualClock, MonotonicClock
from companion.errors import CommandRejected, LinkError, LinkTimeout
from companion.link import convert
from companion.link.factory import open_link
from companion.link.pymavlink_link import DEFAULT_STREAM_RATES, PymavlinkLink
from companion.link.transport import MemoryTransport
from companion.types import (AttitudeSample, DistanceSample, ImuSample, LocalPositionSample,
                             RateThrustSetpoint, VehicleStatus)
from mavcommon.codec import MavlinkCodec
from fake_autopilot import (FakeAutopilot, LockstepDriver, UdpFakeAutopilot, sitl_cut, sitl_port,
                            sitl_udp_flight, sitl_udp_link)

S = 1_000_000_000


def run(fn: Callable[[], Awaitable[Any]], timeout_s: float = 20.0) -> Any:
    async def main() -> Any:
        async with asyncio.timeout(timeout_s):
            return await fn()
    return asyncio.run(main())


@contextlib.asynccontextmanager
async def lockstep(fake: FakeAutopilot | None = None, start: bool = True,
                   **kw: Any) -> AsyncIterator[tuple[PymavlinkLink, FakeAutopilot, ManualClock]]:
    clock = ManualClock()
    fake = fake or FakeAutopilot()
    drv = LockstepDriver(fake, clock)
    link = PymavlinkLink(drv.transport, clock=clock, **kw)
    task = asyncio.get_running_loop().create_task(drv.run())
    try:
        if start:
            await link.start()
        yield link, fake, clock
    finally:
        await link.close()
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task


async def sim_sleep(clock: ManualClock, seconds: float) -> None:
    await clock.sleep_until(clock.now_ns() + int(seconds * S))


async def stream_setpoints(link: PymavlinkLink, clock: ManualClock, seconds: float, hz: float = 100.0) -> None:
    period = int(S / hz)
    t = clock.now_ns()
    end = t + int(seconds * S)
    while t < end:
        link.send_rates(RateThrustSetpoint(0.0, 0.0, 0.0, 0.3), t // 1_000_000)
        t += period
        await clock.sleep_until(t)


# ---------------------------------------------------------------------- discovery / heartbeat
def test_pymavlink_link_discovers_autopilot_and_sends_heartbeats() -> None:
    async def body() -> None:
        async with lockstep() as (link, fake, clock):
            assert (link.target_system, link.target_component) == (1, 1)
            assert link.autopilot_type == 12 and link.vehicle_type == 2
            assert link.connected
            await sim_sleep(clock, 5.0)
            hbs = [m for m in fake.received if m.get_type() == "HEARTBEAT"]
            assert 5 <= len(hbs) <= 6              # 1 Hz on the simulated clock
            hb = hbs[0]
            assert (hb.type, hb.autopilot) == (18, 8)
            assert (hb.get_srcSystem(), hb.get_srcComponent()) == (1, 191)
            assert link.status is not None and link.status.custom_mode == 3 << 16
    run(body)


def test_pymavlink_link_discovery_ignores_gcs_and_other_components() -> None:
    async def body() -> None:
        clock = ManualClock()
        tr = MemoryTransport()
        link = PymavlinkLink(tr, clock=clock, stream_rates={})
        start = asyncio.get_running_loop().create_task(link.start(timeout_s=1.0))
        await asyncio.sleep(0)
        gcs, cam, ap = MavlinkCodec(255, 190), MavlinkCodec(1, 100), MavlinkCodec(1, 1)
        tr.feed(gcs.encode(gcs.mav.heartbeat_encode(6, 8, 0, 0, 4)))      # GCS: autopilot INVALID
        tr.feed(cam.encode(cam.mav.heartbeat_encode(30, 12, 0, 0, 4)))    # camera component
        await asyncio.sleep(0)
        assert link.target_system is None
        tr.feed(ap.encode(ap.mav.heartbeat_encode(2, 12, 1, 0, 3)))
        await start
        assert (link.target_system, link.target_component) == (1, 1)
        await link.close()
    run(body)


def test_pymavlink_link_start_timeout_on_simulated_clock() -> None:
    async def body() -> None:
        fake = FakeAutopilot()
        fake.heartbeat = False
        async with lockstep(fake, start=False) as (link, _, clock):
            wall0 = time.monotonic()
            with pytest.raises(LinkTimeout, match="no autopilot HEARTBEAT"):
                await link.start(timeout_s=3.0)
            assert clock.now_ns() == pytest.approx(3 * S, abs=2_000_000)
            assert time.monotonic() - wall0 < 3.0   # lockstep time, not wall time
    run(body)


def test_pymavlink_link_own_echo_ignored() -> None:
    async def body() -> None:
        async with lockstep() as (link, fake, clock):
            me = MavlinkCodec(1, 191)
            link.transport.feed(me.encode(me.mav.heartbeat_encode(18, 8, 0, 0, 4)))
            assert link.counters.own_echo_frames == 1
    run(body)


# ---------------------------------------------------------------------- streams and samples
def test_pymavlink_link_requests_streams_and_they_arrive_at_rate() -> None:
    async def body() -> None:
        samples: list[tuple[Any, int]] = []
        async with lockstep() as (link, fake, clock):
            link.add_sample_listener(lambda s, t: samples.append((s, t)))
            assert fake.intervals_us == {k: 1e6 / v for k, v in DEFAULT_STREAM_RATES.items() if v > 0}
            assert all(r == 0 for r in link.stream_results.values())
            t0 = clock.now_ns()
            await sim_sleep(clock, 2.0)
        counts: dict[type, int] = {}
        for s, _ in samples:
            counts[type(s)] = counts.get(type(s), 0) + 1
        assert counts[AttitudeSample] == pytest.approx(500, abs=2)
        assert counts[ImuSample] == pytest.approx(200, abs=2)
        assert counts[LocalPositionSample] == pytest.approx(100, abs=2)
        assert counts[DistanceSample] == pytest.approx(100, abs=2)
        assert counts[VehicleStatus] >= 10        # 5 Hz EXTENDED_SYS_STATE + 1 Hz HEARTBEAT
        assert all(t >= t0 for _, t in samples)
    run(body)


def test_pymavlink_link_request_streams_reports_refusals() -> None:
    async def body() -> None:
        fake = FakeAutopilot()
        fake.reject_intervals.add(31)
        fake.drop_commands.add(999)
        async with lockstep(fake, stream_rates={30: 100.0, 31: 50.0}) as (link, _, clock):
            assert link.stream_results == {30: 0, 31: 2}
            with pytest.raises(CommandRejected) as ei:
                await link.set_message_interval(31, 10.0)
            assert (ei.value.command, ei.value.result) == (511, 2)
            await link.set_message_interval(30, 0)      # <= 0 disables
            assert 30 not in fake.intervals_us
    run(body)


def test_pymavlink_link_converts_samples_with_receive_time() -> None:
    async def body() -> None:
        got: list[tuple[Any, int]] = []
        async with lockstep(stream_rates={}) as (link, fake, clock):
            link.add_sample_listener(lambda s, t: got.append((s, t)))
            ap = fake.codec
            mav = ap.mav
            frames = [mav.attitude_encode(1500, 0.1, -0.2, 0.3, 0.01, 0.02, 0.03),
                      mav.attitude_quaternion_encode(1600, math.cos(0.25), 0.0, 0.0, math.sin(0.25), 1, 2, 3),
                      mav.highres_imu_encode(1_700_000, 0.1, 0.2, -9.8, 0.3, 0.4, 0.5, 0, 0, 0, 0, 0, 0, 0, 0),
                      mav.local_position_ned_encode(1800, 1, 2, -3, 0.1, 0.2, -0.3),
                      mav.distance_sensor_encode(1900, 10, 1200, 250, 0, 0, 25, 0),
                      mav.distance_sensor_encode(1901, 10, 1200, 5, 0, 0, 25, 0),       # below min
                      mav.distance_sensor_encode(1902, 10, 1200, 250, 0, 0, 0, 0),      # forward: dropped
                      mav.extended_sys_state_encode(0, 2)]
            t_feed = clock.now_ns()
            for m in frames:
                link.transport.feed(ap.encode(m))
        samples = [s for s, _ in got]
        assert all(t == t_feed for _, t in got)
        a = samples[0]
        assert isinstance(a, AttitudeSample) and a.t_boot_s == 1.5
        assert (a.roll_rad, a.pitch_rad, a.yaw_rad) == pytest.approx((0.1, -0.2, 0.3))
        q = samples[1]
        assert isinstance(q, AttitudeSample) and q.yaw_rad == pytest.approx(0.5)
        assert q.roll_rad == pytest.approx(0.0) and q.rollspeed_rad_s == 1.0
        imu = samples[2]
        assert isinstance(imu, ImuSample) and imu.t_boot_s == 1.7
        assert imu.acc_frd_m_s2 == pytest.approx((0.1, 0.2, -9.8)) and imu.gyro_frd_rad_s == pytest.approx((0.3, 0.4, 0.5))
        lp = samples[3]
        assert isinstance(lp, LocalPositionSample) and lp.pos_ned_m == (1, 2, -3)
        d1, d2 = samples[4], samples[5]
        assert isinstance(d1, DistanceSample) and d1.distance_m == 2.5 and (d1.min_m, d1.max_m) == (0.1, 12.0)
        assert isinstance(d2, DistanceSample) and math.isnan(d2.distance_m)
        st_ = samples[6]
        assert isinstance(st_, VehicleStatus) and st_.landed_state == 2 and len(samples) == 7
    run(body)


@settings(max_examples=200, deadline=None)
@given(roll=st.floats(-3.1, 3.1), pitch=st.floats(-1.5, 1.5), yaw=st.floats(-3.1, 3.1))
def test_pymavlink_link_quaternion_to_euler_roundtrip(roll: float, pitch: float, yaw: float) -> None:
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    w = cr * cp * cy + sr * sp * sy
    x = sr * cp * cy - cr * sp * sy
    y = cr * sp * cy + sr * cp * sy
    z = cr * cp * sy - sr * sp * cy
    assert convert.quat_to_euler_zyx(w, x, y, z) == pytest.approx((roll, pitch, yaw), abs=1e-9)


def test_pymavlink_link_statustext_logged(caplog: pytest.LogCaptureFixture) -> None:
    async def body() -> None:
        async with lockstep(stream_rates={}) as (link, fake, clock):
            link.transport.feed(fake.codec.encode(fake.mav.statustext_encode(3, b"Preflight Fail: baro")))
            assert link.statustexts[-1][1:] == (3, "Preflight Fail: baro")
    with caplog.at_level("INFO", logger="companion.link.pymavlink_link"):
        run(body)
    assert any("Preflight Fail: baro" in r.getMessage() and r.levelname == "ERROR" for r in caplog.records)


# ---------------------------------------------------------------------- commands
def test_pymavlink_link_arm_and_status() -> None:
    async def body() -> None:
        async with lockstep(stream_rates={}) as (link, fake, clock):
            await link.arm()
            s = await link.wait_for_status(lambda s: s.armed, timeout_s=2)
            assert s.armed and fake.armed
            cmd = [m for m in fake.received if m.get_type() == "COMMAND_LONG"][-1]
            assert (cmd.command, cmd.param1, cmd.param2, cmd.confirmation) == (400, 1, 0, 0)
            assert (cmd.target_system, cmd.target_component) == (1, 1)
            await link.disarm(force=True)
            cmd = [m for m in fake.received if m.get_type() == "COMMAND_LONG"][-1]
            assert (cmd.param1, cmd.param2) == (0, 21196)
            await link.arm(force=True)
            assert [m for m in fake.received if m.get_type() == "COMMAND_LONG"][-1].param2 == 21196
    run(body)


def test_pymavlink_link_offboard_rejected_without_setpoints_then_accepted() -> None:
    async def body() -> None:
        async with lockstep(stream_rates={}) as (link, fake, clock):
            with pytest.raises(CommandRejected) as ei:
                await link.set_px4_mode(6)
            assert (ei.value.command, ei.value.result) == (176, 1)
            assert "Switching to Offboard is currently not available" in str(ei.value)
            assert link.counters.command_rejections == 1
            streamer = asyncio.get_running_loop().create_task(stream_setpoints(link, clock, 3.0))
            await sim_sleep(clock, 1.0)
            await link.set_px4_mode(6)
            s = await link.wait_for_status(lambda s: s.main_mode == 6, timeout_s=2)
            assert s.custom_mode == 6 << 16
            cmd = [m for m in fake.received if m.get_type() == "COMMAND_LONG" and m.command == 176][-1]
            assert (cmd.param1, cmd.param2, cmd.param3) == (1, 6, 0)
            await link.hold()
            assert fake.custom_mode == (4 << 16) | (3 << 24)
            await link.land()
            assert fake.custom_mode == (4 << 16) | (6 << 24)
            await streamer
            assert len(fake.setpoints) == pytest.approx(300, abs=2)
            sp = fake.setpoints[-1]
            assert sp.type_mask == 128 and list(sp.q) == [1, 0, 0, 0]
            assert (sp.target_system, sp.target_component) == (1, 1) and sp.thrust == pytest.approx(0.3)
    run(body)


def test_pymavlink_link_command_timeout_retries_on_simulated_clock() -> None:
    async def body() -> None:
        fake = FakeAutopilot()
        async with lockstep(fake, stream_rates={}) as (link, _, clock):
            fake.drop_commands.add(400)
            t0 = clock.now_ns()
            with pytest.raises(LinkTimeout, match="4 attempts"):
                await link.arm()
            assert clock.now_ns() - t0 == pytest.approx(6 * S, abs=2_000_000)   # 4 x 1.5 s
            sent = [m for m in fake.received if m.get_type() == "COMMAND_LONG" and m.command == 400]
            assert [m.confirmation for m in sent] == [0, 1, 2, 3]
            assert link.counters.command_retries == 3 and link.counters.command_timeouts == 1
            with pytest.raises(LinkTimeout):
                await link.command_long(400, 1, timeout_s=0.1, retries=0)
            assert isinstance(LinkTimeout("x"), TimeoutError)
    run(body)


def test_pymavlink_link_command_in_progress_then_accepted() -> None:
    async def body() -> None:
        fake = FakeAutopilot()
        async with lockstep(fake, stream_rates={}, in_progress_timeout_s=5.0) as (link, _, clock):
            fake.in_progress_first.add(400)
            task = asyncio.get_running_loop().create_task(link.arm())
            await sim_sleep(clock, 3.0)                 # longer than timeout_s: still waiting
            assert not task.done()
            fake.finish_in_progress()
            await task
            sent = [m for m in fake.received if m.get_type() == "COMMAND_LONG" and m.command == 400]
            assert len(sent) == 1                       # no re-send after IN_PROGRESS
    run(body)


def test_pymavlink_link_command_long_validates_params() -> None:
    async def body() -> None:
        async with lockstep(stream_rates={}) as (link, _, _c):
            with pytest.raises(ValueError, match="at most 7"):
                await link.command_long(400, *range(8))
    run(body)


# ---------------------------------------------------------------------- params
def test_pymavlink_link_param_read_set_int32_and_real32() -> None:
    async def body() -> None:
        async with lockstep(stream_rates={}) as (link, fake, clock):
            assert await link.param_read("SYS_AUTOSTART") == (4001, 6)
            assert await link.param_read("MPC_THR_HOVER") == (0.5, 9)
            assert await link.param_set("SYS_AUTOSTART", -4194305, 6) == -4194305  # sNaN bit pattern
            assert fake.params["SYS_AUTOSTART"] == (-4194305, 6)
            echo = await link.param_set("MPC_THR_HOVER", 0.42, 9)
            assert echo == struct.unpack("<f", struct.pack("<f", 0.42))[0]
            ps = [m for m in fake.received if m.get_type() == "PARAM_SET"][0]
            assert ps.param_type == 6 and struct.pack("<f", ps.param_value) != struct.pack("<f", -4194305.0)
            assert await link.param_read("SYS_AUTOSTART") == (-4194305, 6)
    run(body)


def test_pymavlink_link_param_retries_and_failures() -> None:
    async def body() -> None:
        fake = FakeAutopilot()
        async with lockstep(fake, stream_rates={}) as (link, _, clock):
            fake.drop_param_reads = 2
            assert await link.param_read("COM_OF_LOSS_T") == (1.0, 9)
            assert link.counters.param_retries == 2
            t0 = clock.now_ns()
            with pytest.raises(LinkTimeout, match="NO_SUCH_PARAM"):
                await link.param_read("NO_SUCH_PARAM", timeout_s=0.5, retries=1)
            assert clock.now_ns() - t0 == pytest.approx(1 * S, abs=2_000_000)
            with pytest.raises(LinkError, match="type 6"):
                await link.param_set("SYS_AUTOSTART", 1.0, 9)       # wrong type: echo keeps INT32
            with pytest.raises(ValueError):
                await link.param_set("SYS_AUTOSTART", 1.5, 6)
            with pytest.raises(ValueError, match="1..16"):
                await link.param_read("A_VERY_LONG_PARAMETER_NAME")
    run(body)


def test_pymavlink_link_param_set_mismatch_is_error() -> None:
    async def body() -> None:
        fake = FakeAutopilot()
        orig = fake._on_param_set
        fake._on_param_set = lambda m: fake._param_value("COM_OF_LOSS_T", 2)  # type: ignore[method-assign]
        async with lockstep(fake, stream_rates={}) as (link, _, _c):
            with pytest.raises(LinkError, match="set to 3.0, autopilot reports 1.0"):
                await link.param_set("COM_OF_LOSS_T", 3.0, 9, retries=1)
        del orig
    run(body)


def test_pymavlink_link_param_fetch_all_rerequests_missing() -> None:
    async def body() -> None:
        fake = FakeAutopilot()
        fake.drop_list_indices = {1, 4}
        async with lockstep(fake, stream_rates={}) as (link, _, _c):
            params = await link.param_fetch_all(gap_s=0.2)
            assert params == {k: v for k, v in fake.params.items()}
            reads = [m for m in fake.received if m.get_type() == "PARAM_REQUEST_READ"]
            assert sorted(m.param_index for m in reads) == [1, 4]
    run(body)


# ---------------------------------------------------------------------- setpoints, listeners, lifecycle
def test_pymavlink_link_send_rates_encoding_and_validation() -> None:
    async def body() -> None:
        clock = ManualClock()
        link = PymavlinkLink(MemoryTransport(), clock=clock)
        with pytest.raises(LinkError, match="discovered"):
            link.send_rates(RateThrustSetpoint(0, 0, 0, 0.5), 0)
        async with lockstep(stream_rates={}) as (link, fake, clock):
            n0 = link.codec.stats.tx_frames
            for bad in (math.nan, math.inf, -math.inf):
                with pytest.raises(ValueError, match="non-finite"):
                    link.send_rates(RateThrustSetpoint(0.1, bad, 0.0, 0.5), 10)
                with pytest.raises(ValueError):
                    link.send_rates(RateThrustSetpoint(0.1, 0.0, 0.0, bad), 10)
            assert link.codec.stats.tx_frames == n0        # nothing was sent
            link.send_rates(RateThrustSetpoint(0.1, -0.2, 0.3, 0.55), 2**32 + 7)
            await sim_sleep(clock, 0.002)
            sp = fake.setpoints[-1]
            assert sp.time_boot_ms == 7 and sp.type_mask == 128
            assert (sp.body_roll_rate, sp.body_pitch_rate, sp.body_yaw_rate, sp.thrust) == pytest.approx(
                (0.1, -0.2, 0.3, 0.55))
            assert link.counters.setpoints_sent == 1
    run(body)


def test_pymavlink_link_message_listener_sees_both_directions() -> None:
    async def body() -> None:
        recs: list[tuple[str, str, dict[str, Any], bytes, int]] = []
        async with lockstep(stream_rates={30: 50.0}, start=False) as (link, fake, clock):
            link.add_message_listener(lambda *a: recs.append(a))
            await link.start()
            link.send_rates(RateThrustSetpoint(0.1, 0.0, 0.0, 0.5), 5)
            await sim_sleep(clock, 0.1)
        ins = {r[1] for r in recs if r[0] == "in"}
        outs = {r[1] for r in recs if r[0] == "out"}
        assert {"HEARTBEAT", "COMMAND_ACK", "ATTITUDE"} <= ins
        assert {"HEARTBEAT", "COMMAND_LONG", "SET_ATTITUDE_TARGET"} <= outs
        probe = MavlinkCodec(0, 0)
        for direction, name, fields, raw, t_ns in recs:
            m = probe.decode(raw)[0]                 # raw bytes are the exact frame
            assert m.get_type() == name == fields["mavpackettype"]
        sp = [r for r in recs if r[1] == "SET_ATTITUDE_TARGET"][0]
        assert sp[2]["type_mask"] == 128 and sp[2]["q"] == [1.0, 0.0, 0.0, 0.0]
    run(body)


def test_pymavlink_link_listener_errors_do_not_break_link() -> None:
    async def body() -> None:
        async with lockstep(stream_rates={30: 50.0}) as (link, fake, clock):
            link.add_sample_listener(lambda s, t: 1 / 0)
            await sim_sleep(clock, 0.1)
            assert link.counters.listener_errors > 0
            await link.arm()
    run(body)


def test_pymavlink_link_survives_garbage_between_frames() -> None:
    async def body() -> None:
        async with lockstep(stream_rates={}) as (link, fake, clock):
            link.transport.feed(b"\xfd\xff\x00garbage\xfe\x09" + bytes(range(256)))
            await link.arm()
            assert link.stats["garbage_bytes"] > 0
    run(body)


def test_pymavlink_link_close_is_idempotent_and_fails_pending() -> None:
    async def body() -> None:
        fake = FakeAutopilot()
        async with lockstep(fake, stream_rates={}) as (link, _, clock):
            fake.drop_commands.add(400)
            task = asyncio.get_running_loop().create_task(link.arm())
            await sim_sleep(clock, 0.1)
            await link.close()
            await link.close()
            with pytest.raises(LinkError, match="closed"):
                await task
            assert not link._tasks
            with pytest.raises(LinkError):
                await link.start()
    run(body)


def test_pymavlink_link_factory() -> None:
    link = open_link(MemoryTransport(), backend="pymavlink", clock=ManualClock(), sysid=2, compid=192)
    assert isinstance(link, PymavlinkLink) and (link.codec.sysid, link.codec.compid) == (2, 192)
    with pytest.raises(LinkError, match="unknown link backend"):
        open_link("udpin://0.0.0.0:14540", backend="dronekit")
    with pytest.raises(LinkError, match="no host"):
        open_link("udpin://:14540")


# ---------------------------------------------------------------------- real time over UDP
def test_pymavlink_link_udp_realtime_against_fake() -> None:
    async def body() -> None:
        async with UdpFakeAutopilot() as fa:
            link = PymavlinkLink(f"udpout://127.0.0.1:{fa.port}", clock=MonotonicClock(),
                                 stream_rates={30: 200.0, 32: 50.0})
            samples: list[Any] = []
            link.add_sample_listener(lambda s, t: samples.append(s))
            await link.start(timeout_s=3.0)
            try:
                await asyncio.sleep(1.0)
                n_att = sum(isinstance(s, AttitudeSample) for s in samples)
                assert 120 <= n_att <= 230                 # 200 Hz, loose on a loaded 2-core box
                await link.arm()
                assert await link.param_read("SYS_AUTOSTART") == (4001, 6)
                fa.fake.drop_commands.add(176)
                t0 = time.monotonic()
                with pytest.raises(LinkTimeout):
                    await link.command_long(176, 1, 4, 3, timeout_s=0.2, retries=1)
                assert 0.35 < time.monotonic() - t0 < 1.5
            finally:
                await link.close()
    run(body)


# ---------------------------------------------------------------------- the real SITL, in lockstep
def _sim(**kw: Any) -> Any:
    sim_mod = pytest.importorskip("sitl.sim")
    plant_mod = pytest.importorskip("sitl.plant")
    return sim_mod.Simulation(sim_mod.SimConfig(plant=plant_mod.PlantConfig(start="ground"), **kw))


@contextlib.asynccontextmanager
async def sitl_lockstep(**link_kw: Any) -> AsyncIterator[tuple[PymavlinkLink, Any, ManualClock, dict[str, bool]]]:
    """loop { sim.step() (frames go to transport.feed); clock.advance_to(sim time); settle() }."""
    from companion.clock import settle

    sim = _sim()
    clock = ManualClock()
    tr = MemoryTransport(sim.write)
    gate = {"open": True}                      # False = the autopilot's frames are lost

    def rx(frame: bytes) -> None:
        if gate["open"]:
            tr.feed(frame)

    sim.set_receiver(rx)
    link = PymavlinkLink(tr, clock=clock, **link_kw)

    async def drive() -> None:
        while True:
            sim.step()
            clock.advance_to(sim.t_us * 1000)
            await settle()

    task = asyncio.get_running_loop().create_task(drive())
    try:
        await link.start(timeout_s=3.0)
        yield link, sim, clock, gate
    finally:
        await link.close()
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task


def test_pymavlink_link_sitl_lockstep_discovery_and_stream_rates() -> None:
    async def body() -> None:
        names: dict[str, int] = {}
        rates = {30: 250.0, 31: 0.0, 105: 100.0, 32: 50.0, 132: 50.0, 245: 5.0}
        async with sitl_lockstep(stream_rates=rates) as (link, sim, clock, _):
            assert (link.target_system, link.target_component) == (1, 1)
            assert link.autopilot_type == 12
            assert all(r == 0 for r in link.stream_results.values()), link.stream_results
            link.add_message_listener(lambda d, n, f, raw, t: names.__setitem__(n, names.get(n, 0) + 1)
                                      if d == "in" else None)
            samples: list[Any] = []
            link.add_sample_listener(lambda s, t: samples.append(s))
            await sim_sleep(clock, 2.0)
            assert link.status is not None and not link.status.armed and link.status.landed_state == 1
            peer = sim.endpoint.ports["default"].peer
            assert peer == (1, 191)               # the SITL saw our HEARTBEAT
        assert names["ATTITUDE"] == pytest.approx(500, abs=3)
        assert names["HIGHRES_IMU"] == pytest.approx(200, abs=3)
        assert names["LOCAL_POSITION_NED"] == pytest.approx(100, abs=3)
        assert names["DISTANCE_SENSOR"] == pytest.approx(100, abs=3)
        assert names["EXTENDED_SYS_STATE"] == pytest.approx(10, abs=1)
        assert "ATTITUDE_QUATERNION" not in names
        att = [s for s in samples if isinstance(s, AttitudeSample)]
        assert att[-1].t_boot_s == pytest.approx(clock.now_ns() / 1e9, abs=0.01)
        d = [s for s in samples if isinstance(s, DistanceSample)]
        assert d and all(math.isnan(s.distance_m) or s.min_m <= s.distance_m <= s.max_m for s in d)
    run(body, 60)


def test_pymavlink_link_sitl_lockstep_arm_offboard_params_timeout() -> None:
    async def body() -> None:
        async with sitl_lockstep(stream_rates={30: 100.0}) as (link, sim, clock, gate):
            await link.arm()
            assert (await link.wait_for_status(lambda s: s.armed, timeout_s=2)).armed
            with pytest.raises(CommandRejected) as ei:
                await link.set_px4_mode(6)
            assert ei.value.result == 1               # TEMPORARILY_REJECTED without setpoints
            streamer = asyncio.get_running_loop().create_task(stream_setpoints(link, clock, 2.5))
            await sim_sleep(clock, 1.0)
            await link.set_px4_mode(6)
            st_ = await link.wait_for_status(lambda s: s.main_mode == 6, timeout_s=2)
            assert st_.custom_mode == 6 << 16
            await streamer
            await link.hold()
            await link.disarm(force=True)

            v, t = await link.param_read("SYS_AUTOSTART")
            assert t == 6 and isinstance(v, int)
            assert await link.param_set("COM_OBL_RC_ACT", 4, 6) == 4
            assert await link.param_read("COM_OBL_RC_ACT") == (4, 6)
            v, t = await link.param_read("COM_OF_LOSS_T")
            assert t == 9
            echo = await link.param_set("COM_OF_LOSS_T", 0.5, 9)
            assert echo == 0.5 and (await link.param_read("COM_OF_LOSS_T")) == (0.5, 9)

            gate["open"] = False                      # autopilot -> companion frames lost
            t0 = clock.now_ns()
            with pytest.raises(LinkTimeout):
                await link.command_long(400, 1, timeout_s=0.5, retries=2)
            assert clock.now_ns() - t0 == pytest.approx(1.5 * S, abs=3_000_000)
            await sim_sleep(clock, 2.0)
            assert not link.connected                 # > 3 s without an autopilot HEARTBEAT
            gate["open"] = True
            await link.arm()                          # the link recovers when frames flow again
            await link.wait_for_status(lambda s: s.armed, timeout_s=2)
            assert link.connected
    run(body, 90)


def test_pymavlink_link_sitl_lockstep_param_fetch_all() -> None:
    async def body() -> None:
        async with sitl_lockstep(stream_rates={}) as (link, sim, clock, _):
            params = await link.param_fetch_all()
            assert len(params) == len(sim.params)
            assert params["MAV_FWDEXTSP"] == (1, 6)
    run(body, 60)


@pytest.mark.realtime
def test_pymavlink_link_sitl_udp_realtime() -> None:
    """Like PX4 SITL: the SITL sends to our udpin port, we learn its address from the first datagram."""
    async def body() -> None:
        async with sitl_udp_link(PymavlinkLink) as (link, server, names):
            assert link.transport.peer[1] == sitl_port(server)
            await sitl_udp_flight(link, names, lambda: int(server.sim.t_s * 1000), status_timeout_s=2)
            sitl_cut(server, True)
            t0 = time.monotonic()
            with pytest.raises(LinkTimeout):
                await link.command_long(400, 1, timeout_s=0.3, retries=1)
            assert 0.5 < time.monotonic() - t0 < 2.0
            sitl_cut(server, False)
            await link.arm()
    run(body, 60)
