"""Real MAVSDK 4 (native binding, ``mavsdk.asyncio``) against the SITL over UDP loopback, in real time.

The SITL (``sitl.udp.UdpServer`` around a ``Simulation``) runs in a background thread with its own
event loop, on free ports: it sends to the port MAVSDK listens on (``udpin://0.0.0.0:PORT``), as PX4
SITL sends to 14540.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import socket
import threading
from concurrent.futures import ThreadPoolExecutor

import pytest

mavsdk = pytest.importorskip("mavsdk")

from mavsdk import LogLevel, log_subscribe  # noqa: E402
from mavsdk.asyncio import Autopilot, ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.asyncio.plugins.action import ActionAsync  # noqa: E402
from mavsdk.asyncio.plugins.offboard import AttitudeRate, OffboardAsync  # noqa: E402
from mavsdk.asyncio.plugins.telemetry import FlightMode, LandedState, TelemetryAsync  # noqa: E402

from sitl.mavlink_endpoint import ORIGIN_LAT_DEG, ORIGIN_LON_DEG  # noqa: E402
from sitl.plant import PlantConfig  # noqa: E402
from sitl.sim import SimConfig, Simulation  # noqa: E402
from sitl.udp import LinkSpec, UdpServer  # noqa: E402

pytestmark = [pytest.mark.realtime, pytest.mark.slow]


def _free_udp_ports(n: int) -> list[int]:
    socks = []
    for _ in range(n):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        socks.append(s)
    ports = [s.getsockname()[1] for s in socks]
    for s in socks:
        s.close()
    return ports


@contextlib.contextmanager
def sitl_in_thread(start: str = "ground"):
    local, remote = _free_udp_ports(2)
    sim = Simulation(SimConfig(plant=PlantConfig(start=start, start_height_m=1.5), seed=2))
    server = UdpServer(sim, [LinkSpec("default", local, remote, "onboard")], speed=1.0)
    loop = asyncio.new_event_loop()
    started = threading.Event()
    failed: list[BaseException] = []

    async def serve():
        try:
            async with server:
                started.set()
                await server.run()
        except BaseException as exc:  # surfaced in the test thread
            failed.append(exc)
            started.set()

    th = threading.Thread(target=lambda: loop.run_until_complete(serve()), name="sitl", daemon=True)
    th.start()
    try:
        assert started.wait(5.0) and not failed, failed
        yield sim, remote
    finally:
        loop.call_soon_threadsafe(server.stop)
        th.join(5.0)
        loop.close()


async def _first(agen, pred=lambda v: True):
    try:
        async for v in agen:
            if pred(v):
                return v
    finally:
        await agen.aclose()


async def _wait(agen, pred, timeout_s: float, what: str):
    try:
        return await asyncio.wait_for(_first(agen, pred), timeout_s)
    except TimeoutError:
        raise AssertionError(f"MAVSDK: {what} not seen within {timeout_s} s") from None


@pytest.fixture(autouse=True, scope="module")
def _quiet_mavsdk():
    log_subscribe(lambda level, msg, file, line: level < LogLevel.ERROR)  # swallow info/warnings
    yield


def test_mavsdk_telemetry_arm_offboard_climb_land_disarm():
    with sitl_in_thread("ground") as (sim, port):
        asyncio.run(_flight(sim, port))


async def _flight(sim, port: int) -> None:
    async with asyncio.timeout(75):
        asyncio.get_running_loop().set_default_executor(ThreadPoolExecutor(32))
        cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
        async with Mavsdk(cfg) as sdk:
            await sdk.add_any_connection(f"udpin://0.0.0.0:{port}")
            system = await sdk.first_autopilot(timeout_s=10)
            assert system is not None
            assert await system.autopilot_type() == Autopilot.PX4
            tel, action, offboard = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)
            await tel.set_rate_landed_state(10.0)

            # --- every stream we feed delivers (first value of each, concurrently)
            streams = {
                "attitude_euler": tel.subscribe_attitude_euler(),
                "attitude_quaternion": tel.subscribe_attitude_quaternion(),
                "angular_velocity": tel.subscribe_attitude_angular_velocity_body(),
                "position_velocity_ned": tel.subscribe_position_velocity_ned(),
                "velocity_ned": tel.subscribe_velocity_ned(),
                "position": tel.subscribe_position(),
                "home": tel.subscribe_home(),
                "landed_state": tel.subscribe_landed_state(),
                "in_air": tel.subscribe_in_air(),
                "armed": tel.subscribe_armed(),
                "flight_mode": tel.subscribe_flight_mode(),
                "health": tel.subscribe_health(),
                "battery": tel.subscribe_battery(),
                "altitude": tel.subscribe_altitude(),
                "imu": tel.subscribe_imu(),
                "distance_sensor": tel.subscribe_distance_sensor(),
                "odometry": tel.subscribe_odometry(),
                "gps_info": tel.subscribe_gps_info(),
                "raw_gps": tel.subscribe_raw_gps(),
                "heading": tel.subscribe_heading(),
                "unix_epoch_time": tel.subscribe_unix_epoch_time(),
            }
            names = list(streams)
            vals = await asyncio.gather(*(_wait(streams[n], lambda v: True, 8.0, n) for n in names))
            v = dict(zip(names, vals))
            assert abs(v["attitude_euler"].roll_deg) < 3 and abs(v["attitude_euler"].pitch_deg) < 3
            q = v["attitude_quaternion"]
            assert math.isclose(q.w ** 2 + q.x ** 2 + q.y ** 2 + q.z ** 2, 1.0, rel_tol=1e-3)
            pos = v["position"]
            assert abs(pos.latitude_deg - ORIGIN_LAT_DEG) < 1e-3
            assert abs(pos.longitude_deg - ORIGIN_LON_DEG) < 1e-3
            assert abs(pos.relative_altitude_m) < 0.1
            assert abs(v["home"].latitude_deg - ORIGIN_LAT_DEG) < 1e-3
            assert v["landed_state"] == LandedState.ON_GROUND and v["in_air"] is False
            assert v["armed"] is False and v["flight_mode"] == FlightMode.HOLD
            assert v["battery"].remaining_percent > 50
            assert math.isfinite(v["position_velocity_ned"].position.north_m)
            assert 0.0 < v["distance_sensor"].current_distance_m < 0.3
            assert v["gps_info"].num_satellites > 5
            assert abs(v["imu"].acceleration_frd.down_m_s2 + 9.8) < 0.5
            health = await _wait(tel.subscribe_health(),
                                 lambda h: h.is_armable and h.is_home_position_ok, 8.0, "armable")
            assert health.is_gyrometer_calibration_ok and health.is_accelerometer_calibration_ok
            assert health.is_magnetometer_calibration_ok and health.is_global_position_ok
            assert health.is_local_position_ok

            # --- arm, offboard with attitude-rate setpoints, climb
            await action.arm()
            await _wait(tel.subscribe_armed(), lambda a: a, 3.0, "armed")
            att = {"roll": 0.0, "pitch": 0.0}
            alt = {"rel": 0.0, "vz": 0.0}

            async def follow_attitude():
                async for e in tel.subscribe_attitude_euler():
                    att["roll"], att["pitch"] = e.roll_deg, e.pitch_deg

            async def follow_altitude():
                async for pv in tel.subscribe_position_velocity_ned():
                    alt["rel"] = sim.commander.home_ned_m[2] - pv.position.down_m
                    alt["vz"] = pv.velocity.down_m_s

            async with asyncio.TaskGroup() as tg:
                t_att = tg.create_task(follow_attitude())
                t_alt = tg.create_task(follow_altitude())
                hover = float(sim.params["MPC_THR_HOVER"])

                async def fly(thrust_fn, seconds: float, until=lambda: False):
                    end = asyncio.get_running_loop().time() + seconds
                    while asyncio.get_running_loop().time() < end and not until():
                        await offboard.set_attitude_rate(AttitudeRate(
                            -4.0 * att["roll"], -4.0 * att["pitch"], 0.0, thrust_fn()))
                        await asyncio.sleep(0.02)

                await offboard.set_attitude_rate(AttitudeRate(0.0, 0.0, 0.0, 0.0))
                await offboard.start()
                await _wait(tel.subscribe_flight_mode(), lambda m: m == FlightMode.OFFBOARD, 3.0,
                            "OFFBOARD")
                await fly(lambda: hover + 0.08, 4.0, until=lambda: alt["rel"] > 1.2)
                assert alt["rel"] > 1.0
                await fly(lambda: hover + 0.15 * alt["vz"], 0.5)
                await _wait(tel.subscribe_in_air(), lambda a: a, 3.0, "in air")
                assert sim.commander.mode.name == "OFFBOARD"

                # --- stop (Hold), land, disarm
                await offboard.stop()
                await _wait(tel.subscribe_flight_mode(), lambda m: m == FlightMode.HOLD, 3.0, "HOLD")
                t_att.cancel()
                t_alt.cancel()
            await action.land()
            await _wait(tel.subscribe_flight_mode(), lambda m: m == FlightMode.LAND, 3.0, "LAND")
            await _wait(tel.subscribe_landed_state(), lambda s: s == LandedState.ON_GROUND, 15.0,
                        "landed")
            await action.disarm()
            await _wait(tel.subscribe_armed(), lambda a: not a, 3.0, "disarmed")
            assert not sim.commander.armed
            res = sim.result()
            assert math.isfinite(res["touchdown_time_s"]) and res["landed_state"] == 1
