"""A pymavlink client (the generated dialect as a sans-I/O codec) against the SITL autopilot.

Most tests run in lockstep on the in-memory port (deterministic, fast); the last one goes over real
UDP sockets through ``sitl.udp.UdpServer`` running in a background thread.
"""

from __future__ import annotations

import asyncio
import math
import socket
import struct
import threading
import time

import pytest
from pymavlink.dialects.v20 import common as M

from sitl.commander import Mode, MavResult
from sitl.plant import PlantConfig
from sitl.sim import SimConfig, Simulation
from sitl.udp import LinkSpec, UdpServer

NAN = math.nan
OFFBOARD = (1, 6, 0)
HOLD = (1, 4, 3)


class Client:
    """Companion/GCS side of the in-memory link."""

    def __init__(self, sim: Simulation, sysid: int = 245, compid: int = 190) -> None:
        self.sim = sim
        self.mav = M.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.mav.robust_parsing = True
        self.msgs: list[tuple[float, object]] = []
        self.last: dict[str, object] = {}
        self.sp = None  # (roll, pitch, yaw rates rad/s, thrust) streamed at 100 Hz when set
        sim.set_receiver(self._rx)

    def _rx(self, frame: bytes) -> None:
        for m in self.mav.parse_buffer(frame) or ():
            self.msgs.append((self.sim.t_s, m))
            self.last[m.get_type()] = m

    def send(self, msg) -> None:
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) & 0xFF
        self.sim.write(buf)

    def step(self) -> None:
        if self.sp is not None and self.sim._n % 10 == 0:
            r, p, y, t = self.sp() if callable(self.sp) else self.sp
            self.send(M.MAVLink_set_attitude_target_message(
                int(self.sim.t_s * 1000), 1, 1, M.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE,
                (1.0, 0.0, 0.0, 0.0), r, p, y, t))
        self.sim.step()

    def run(self, seconds: float) -> None:
        for _ in range(int(round(seconds / self.sim.dt))):
            self.step()

    def run_until(self, pred, timeout_s: float) -> float:
        end = self.sim.t_s + timeout_s
        while not pred():
            if self.sim.t_s >= end:
                raise AssertionError(f"condition not met within {timeout_s} s")
            self.step()
        return self.sim.t_s

    def of_type(self, name: str, since: float = -1.0) -> list:
        return [m for t, m in self.msgs if m.get_type() == name and t >= since]

    def command(self, cmd: int, *params: float, target=(1, 1), timeout_s: float = 0.5) -> int | None:
        p = list(params) + [0.0] * (7 - len(params))
        n0 = len(self.msgs)
        self.send(M.MAVLink_command_long_message(target[0], target[1], cmd, 0, *p))
        end = self.sim.t_s + timeout_s
        while self.sim.t_s < end:
            self.step()
            for _t, m in self.msgs[n0:]:
                if m.get_type() == "COMMAND_ACK" and m.command == cmd:
                    return m.result
        return None

    def set_mode(self, base: float, main: float, sub: float) -> int | None:
        return self.command(M.MAV_CMD_DO_SET_MODE, base, main, sub)

    def heartbeat_mode(self) -> int:
        return self.of_type("HEARTBEAT")[-1].custom_mode

    def texts(self, since: float = -1.0) -> list[str]:
        return [m.text for m in self.of_type("STATUSTEXT", since)]


def f2i(f: float) -> int:
    return struct.unpack("<i", struct.pack("<f", f))[0]


def i2f(i: int) -> float:
    return struct.unpack("<f", struct.pack("<i", i))[0]


def make(start: str = "hover", **overrides) -> tuple[Simulation, Client]:
    pc = PlantConfig(start=start, start_height_m=2.0)
    sim = Simulation(SimConfig(plant=pc, seed=1, param_overrides=overrides))
    return sim, Client(sim)


def hover_sp(cl: Client) -> tuple[float, float, float, float]:
    """Level attitude hold + rough height hold from the telemetry, as a companion would."""
    a = cl.last.get("ATTITUDE")
    lp = cl.last.get("LOCAL_POSITION_NED")
    hover = float(cl.sim.params["MPC_THR_HOVER"])
    thr = hover if lp is None else hover + 0.1 * lp.vz
    return (0.0, 0.0, 0.0, thr) if a is None else (-4 * a.roll, -4 * a.pitch, 0.0, thr)


# ---------------------------------------------------------------------------------- modes
def test_mode_switches_acked_and_in_heartbeat():
    sim, cl = make()
    cl.run(1.1)
    assert cl.heartbeat_mode() == 0x03040000
    assert cl.set_mode(1, 3, 0) == MavResult.ACCEPTED  # POSCTL
    cl.run(0.02)
    assert cl.heartbeat_mode() == 3 << 16 and sim.commander.mode is Mode.POSCTL
    assert cl.set_mode(29, 4, 3) == MavResult.ACCEPTED  # pymavlink set_mode("LOITER") style
    cl.run(0.02)
    assert cl.heartbeat_mode() == 50593792
    # packed 32-bit custom_mode in param2 truncates to main mode 0: ACKed, nothing changes (PX4)
    assert cl.set_mode(1, 393216, 0) == MavResult.ACCEPTED
    assert sim.commander.mode is Mode.AUTO_LOITER
    assert cl.set_mode(1, 3, 1) == MavResult.TEMPORARILY_REJECTED  # POSCTL/ORBIT not available
    assert cl.command(M.MAV_CMD_NAV_LAND, *[NAN] * 7) == MavResult.ACCEPTED
    cl.run(0.02)
    assert cl.heartbeat_mode() == 100925440
    assert cl.last["EXTENDED_SYS_STATE"].landed_state in (2, 4)
    cl.run(0.3)
    assert cl.last["EXTENDED_SYS_STATE"].landed_state == 4  # LANDING
    # manual modes need manual control: with COM_RC_IN_MODE = 4 they are not available
    sim.params.set("COM_RC_IN_MODE", 4)
    assert cl.set_mode(1, 3, 0) == MavResult.TEMPORARILY_REJECTED


def test_offboard_rejected_without_stream_then_accepted_then_stale():
    sim, cl = make()
    cl.run(0.5)
    assert cl.set_mode(*OFFBOARD) == MavResult.TEMPORARILY_REJECTED
    assert "Switching to Offboard is currently not available" in cl.texts()
    cl.sp = lambda: hover_sp(cl)
    cl.run(0.2)
    assert cl.set_mode(*OFFBOARD) == MavResult.ACCEPTED
    cl.run(0.02)
    assert cl.heartbeat_mode() == 0x00060000
    hb = cl.of_type("HEARTBEAT")[-1]
    assert hb.base_mode == 129 and hb.system_status == 4
    # back to Hold, stop the stream: after COM_OF_LOSS_T the signal is stale again
    assert cl.set_mode(*HOLD) == MavResult.ACCEPTED
    cl.sp = None
    cl.run(1.05)
    assert cl.set_mode(*OFFBOARD) == MavResult.TEMPORARILY_REJECTED


@pytest.mark.parametrize("action, loss_t, expect, rc_in_mode", [
    (4, 0.5, Mode.AUTO_LAND, 0),
    (5, 1.0, Mode.AUTO_LOITER, 0),
    (0, 0.5, Mode.POSCTL, 0),
    (0, 0.5, Mode.AUTO_RTL, 4),  # no manual control: the RC-loss action NAV_RCL_ACT (2 = Return)
])
def test_offboard_loss_failover_follows_com_obl_rc_act(action, loss_t, expect, rc_in_mode):
    sim, cl = make()
    cl.sp = lambda: hover_sp(cl)
    cl.run(0.3)
    # set the parameters over MAVLink (INT32 byte-wise)
    cl.send(M.MAVLink_param_set_message(1, 1, b"COM_OBL_RC_ACT", i2f(action), M.MAV_PARAM_TYPE_INT32))
    cl.send(M.MAVLink_param_set_message(1, 1, b"COM_OF_LOSS_T", loss_t, M.MAV_PARAM_TYPE_REAL32))
    cl.send(M.MAVLink_param_set_message(1, 1, b"COM_RC_IN_MODE", i2f(rc_in_mode),
                                        M.MAV_PARAM_TYPE_INT32))
    cl.run(0.05)
    assert sim.params["COM_OBL_RC_ACT"] == action and sim.params["COM_OF_LOSS_T"] == loss_t
    assert cl.set_mode(*OFFBOARD) == MavResult.ACCEPTED
    cl.run(1.0)
    assert sim.commander.mode is Mode.OFFBOARD
    # stop streaming: the last setpoint is held until COM_OF_LOSS_T, then the failsafe acts
    t_last_sp = sim.t_s - (sim._n % 10) * sim.dt  # the client sends on every 10th step
    cl.sp = None
    t_fail = cl.run_until(lambda: sim.commander.mode is not Mode.OFFBOARD, timeout_s=loss_t + 1.0)
    assert t_fail - t_last_sp == pytest.approx(loss_t, abs=0.015)
    assert sim.commander.mode is expect
    ev = sim.commander.failsafe_events[-1]
    assert ev.reason == "offboard signal lost" and ev.armed
    cl.run(0.05)
    assert any(t.startswith("Failsafe activated") for t in cl.texts())
    assert cl.of_type("HEARTBEAT")[-1].system_status == 5  # CRITICAL while the failsafe is active
    # the stream comes back: PX4 does not return to OFFBOARD by itself (intended mode rewritten)
    cl.sp = lambda: hover_sp(cl)
    cl.run(0.5)
    assert sim.commander.mode is expect and sim.commander.user_intended_mode is expect
    assert cl.set_mode(*OFFBOARD) == MavResult.ACCEPTED
    cl.run(0.05)
    assert cl.of_type("HEARTBEAT")[-1].system_status == 4


# ---------------------------------------------------------------------------------- params
def test_param_round_trips_int32_bytewise_and_real32():
    sim, cl = make(start="ground")
    cl.send(M.MAVLink_param_request_read_message(1, 1, b"COM_OBL_RC_ACT", -1))
    cl.send(M.MAVLink_param_request_read_message(1, 1, b"COM_OF_LOSS_T", -1))
    cl.run(0.01)
    pv = {m.param_id: m for m in cl.of_type("PARAM_VALUE")}
    assert pv["COM_OBL_RC_ACT"].param_type == M.MAV_PARAM_TYPE_INT32
    assert f2i(pv["COM_OBL_RC_ACT"].param_value) == 0
    assert pv["COM_OF_LOSS_T"].param_value == pytest.approx(1.0)
    count = pv["COM_OF_LOSS_T"].param_count
    # INT32 set byte-wise: 102 travels as a denormal float
    cl.send(M.MAVLink_param_set_message(1, 1, b"MAV_1_CONFIG", i2f(102), M.MAV_PARAM_TYPE_INT32))
    cl.send(M.MAVLink_param_set_message(1, 1, b"COM_OF_LOSS_T", 0.3, M.MAV_PARAM_TYPE_REAL32))
    cl.run(0.01)
    echo = {m.param_id: m for m in cl.of_type("PARAM_VALUE")}
    assert f2i(echo["MAV_1_CONFIG"].param_value) == 102 and sim.params["MAV_1_CONFIG"] == 102
    assert echo["COM_OF_LOSS_T"].param_value == pytest.approx(0.3) and sim.params["COM_OF_LOSS_T"] \
        == pytest.approx(0.3)
    # the PX4 pitfall: 3.0 sent as a float for an INT32 is stored as its bit pattern
    cl.send(M.MAVLink_param_set_message(1, 1, b"COM_OBL_RC_ACT", 3.0, M.MAV_PARAM_TYPE_INT32))
    cl.run(0.01)
    assert sim.params["COM_OBL_RC_ACT"] == 1077936128
    # type mismatch and unknown names: STATUSTEXT, no change, no PARAM_VALUE
    n = len(cl.of_type("PARAM_VALUE"))
    cl.send(M.MAVLink_param_set_message(1, 1, b"COM_OF_LOSS_T", i2f(5), M.MAV_PARAM_TYPE_INT32))
    cl.send(M.MAVLink_param_set_message(1, 1, b"NOT_A_PARAM", 1.0, M.MAV_PARAM_TYPE_REAL32))
    cl.send(M.MAVLink_param_request_read_message(1, 1, b"NOT_A_PARAM", -1))
    cl.run(0.01)
    assert len(cl.of_type("PARAM_VALUE")) == n
    assert sim.params["COM_OF_LOSS_T"] == pytest.approx(0.3)
    texts = cl.texts()
    assert "[pm] param types mismatch param: COM_OF_LOSS_T" in texts
    assert "[pm] unknown param: NOT_A_PARAM" in texts
    # by index, and the whole list
    cl.send(M.MAVLink_param_request_read_message(1, 1, b"", 0))
    cl.run(0.01)
    assert cl.of_type("PARAM_VALUE")[-1].param_index == 0
    t0 = sim.t_s
    cl.send(M.MAVLink_param_request_list_message(1, 1))
    cl.run(0.2)
    lst = cl.of_type("PARAM_VALUE", since=t0)
    assert sorted(m.param_index for m in lst) == list(range(count))
    assert {m.param_id for m in lst} == set(sim.params.names())


# ---------------------------------------------------------------------------------- robustness
def test_garbage_and_nan_setpoints_interleaved_with_the_stream_keep_offboard():
    sim, cl = make()
    cl.sp = lambda: hover_sp(cl)
    cl.run(0.3)
    assert cl.set_mode(*OFFBOARD) == MavResult.ACCEPTED
    z0 = sim.plant.state.pos_ned_m[2]
    bad = bytearray(M.MAVLink_set_attitude_target_message(0, 1, 1, 128, (1, 0, 0, 0), 5, 5, 5, 1.0)
                    .pack(cl.mav))
    bad[-2] ^= 0x55  # bad CRC: a violent setpoint that must not be used
    for i in range(200):  # 2 s: 100 Hz stream with junk in between
        cl.step()
        if i % 7 == 0:
            sim.write(bytes(bad))
        if i % 11 == 0:
            sim.write(b"\xfe\x09\x00garbage" + bytes(range(40)))
        if i % 13 == 0:
            cl.send(M.MAVLink_set_attitude_target_message(0, 1, 1, 128, (1, 0, 0, 0), NAN, NAN, NAN,
                                                          NAN))
        for _ in range(9):
            cl.step()
    assert sim.commander.mode is Mode.OFFBOARD and sim.commander.armed
    assert not sim.commander.failsafe_events
    assert abs(sim.plant.state.pos_ned_m[2] - z0) < 0.5
    assert max(abs(w) for w in sim.plant.state.omega_frd_rad_s) < 0.5
    assert sim.endpoint.ports["default"].stats["rx_bad"] > 0
    assert sim.commander.messages_rejected > 0


def test_commands_for_another_system_or_component_are_ignored():
    sim, cl = make(start="ground")
    cl.run(0.1)
    assert cl.command(400, 1, target=(2, 1)) is None  # no ACK at all
    assert cl.command(400, 1, target=(1, 100)) is None
    assert not sim.commander.armed
    cl.send(M.MAVLink_param_set_message(2, 1, b"COM_OF_LOSS_T", 0.2, M.MAV_PARAM_TYPE_REAL32))
    cl.run(0.02)
    assert sim.params["COM_OF_LOSS_T"] == 1.0
    assert cl.command(400, 1, target=(0, 0)) == MavResult.ACCEPTED  # broadcast is for us too
    assert sim.commander.armed
    # a client that uses our own system id (MAVSDK as companion: sysid 1, compid 195)
    sim2 = Simulation(SimConfig(plant=PlantConfig(start="ground")))
    cl2 = Client(sim2, sysid=1, compid=195)
    assert cl2.command(400, 1) == MavResult.ACCEPTED


def test_unknown_command_is_unsupported_and_every_command_is_acked():
    sim, cl = make(start="ground")
    assert cl.command(31999, 1, 2, 3) == MavResult.UNSUPPORTED
    assert cl.command(M.MAV_CMD_DO_DIGICAM_CONTROL) == MavResult.UNSUPPORTED
    assert cl.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 3) == MavResult.DENIED
    ack = cl.of_type("COMMAND_ACK")[-1]
    assert (ack.target_system, ack.target_component) == (245, 190)


# ---------------------------------------------------------------------------------- landing
def test_offboard_landing_needs_low_thrust_then_land_auto_disarm():
    sim, cl = make(COM_DISARM_LAND=1.5)
    cl.sp = lambda: hover_sp(cl)
    cl.run(0.3)
    assert cl.set_mode(*OFFBOARD) == MavResult.ACCEPTED
    hover = float(sim.params["MPC_THR_HOVER"])

    def descend():
        r, p, y, _ = hover_sp(cl)
        vz = cl.last["LOCAL_POSITION_NED"].vz
        return r, p, y, hover - 0.15 * (0.5 - vz)  # ~0.5 m/s down

    cl.sp = descend
    cl.run_until(lambda: sim.touchdown_t_s is not None, timeout_s=10.0)
    # on the ground with thrust above MPC_MANTHR_MIN + 0.01: PX4 never says landed
    cl.sp = (0.0, 0.0, 0.0, 0.2)
    cl.run(2.0)
    assert cl.last["EXTENDED_SYS_STATE"].landed_state == 2 and sim.commander.armed
    # cut the thrust: landed after the staged hysteresis (1 s: three stages of 1/3 s), disarmed
    # COM_DISARM_LAND later
    cl.sp = (0.0, 0.0, 0.0, 0.05)
    t_cut = sim.t_s
    t_landed = cl.run_until(lambda: cl.last["EXTENDED_SYS_STATE"].landed_state == 1, timeout_s=3.0)
    assert 0.6 <= t_landed - t_cut <= 1.4
    t_disarm = cl.run_until(lambda: not cl.of_type("HEARTBEAT")[-1].base_mode & 128, timeout_s=3.0)
    assert t_disarm - t_landed == pytest.approx(1.5, abs=0.25)
    assert "Disarmed by landing" in cl.texts()
    res = sim.result()
    assert res["armed"] is False and res["landed_state"] == 1 and res["mode"] == "OFFBOARD"
    assert math.isfinite(res["touchdown_time_s"])


def test_nav_land_descends_lands_and_auto_disarms():
    sim, cl = make()
    assert cl.command(M.MAV_CMD_NAV_LAND, *[NAN] * 7) == MavResult.ACCEPTED
    cl.run_until(lambda: not sim.commander.armed, timeout_s=15.0)
    res = sim.result()
    assert res["normal_speed_mps"] == pytest.approx(0.7, abs=0.2)  # MPC_LAND_SPEED
    assert res["landed_state"] == 1 and cl.of_type("EXTENDED_SYS_STATE")[-1].landed_state == 1


# ---------------------------------------------------------------------------------- UDP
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


def test_udp_server_pymavlink_client_over_sockets():
    local, remote = _free_udp_ports(2)
    client_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    client_sock.bind(("127.0.0.1", remote))
    client_sock.settimeout(0.2)
    sim = Simulation(SimConfig(plant=PlantConfig(start="ground")))
    server = UdpServer(sim, [LinkSpec("default", local, remote, "onboard")], speed=1.0)
    loop = asyncio.new_event_loop()
    started = threading.Event()

    async def serve():
        async with server:
            started.set()
            await server.run(duration_s=20.0)

    th = threading.Thread(target=lambda: loop.run_until_complete(serve()), daemon=True)
    th.start()
    try:
        assert started.wait(5.0)
        mav = M.MAVLink(None, srcSystem=245, srcComponent=190)
        mav.robust_parsing = True
        got: dict[str, object] = {}
        addr = None
        deadline = time.monotonic() + 5.0
        while "HEARTBEAT" not in got and time.monotonic() < deadline:
            try:
                data, addr = client_sock.recvfrom(65535)
            except socket.timeout:
                continue
            for m in mav.parse_buffer(data) or ():
                got[m.get_type()] = m
        assert got["HEARTBEAT"].autopilot == M.MAV_AUTOPILOT_PX4 and addr[1] == local

        def request(msg, want: str, pred=lambda m: True, timeout_s: float = 2.0):
            client_sock.sendto(msg.pack(mav), addr)
            mav.seq = (mav.seq + 1) & 0xFF
            end = time.monotonic() + timeout_s
            while time.monotonic() < end:
                try:
                    data, _ = client_sock.recvfrom(65535)
                except socket.timeout:
                    continue
                for m in mav.parse_buffer(data) or ():
                    if m.get_type() == want and pred(m):
                        return m
            raise AssertionError(f"no {want}")

        ack = request(M.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0),
                      "COMMAND_ACK", lambda m: m.command == 400)
        assert ack.result == 0
        pv = request(M.MAVLink_param_request_read_message(1, 1, b"COM_DISARM_PRFLT", -1),
                     "PARAM_VALUE", lambda m: m.param_id == "COM_DISARM_PRFLT")
        assert pv.param_value == pytest.approx(10.0)
        hb = request(M.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3), "HEARTBEAT",
                     lambda m: m.base_mode & 128)
        assert hb.system_status == 4
        assert server.links[0].rx_datagrams >= 3
    finally:
        loop.call_soon_threadsafe(server.stop)
        th.join(5.0)
        loop.close()
        client_sock.close()


def test_cli_writes_result_at_touchdown_and_on_sigterm(tmp_path):
    import json
    import os
    import signal
    import subprocess
    import sys

    local, remote = _free_udp_ports(2)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", remote))
    sock.settimeout(0.2)
    out = tmp_path / "result.json"
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    proc = subprocess.Popen(
        [sys.executable, "-m", "sitl", "--start", "hover", "--height", "1.0", "--speed", "3",
         "--result", str(out), "--offboard-port", str(remote), "--offboard-local-port", str(local),
         "--no-gcs", "--log-level", "WARNING"], cwd=root, stdout=subprocess.PIPE,
        stderr=subprocess.PIPE)
    try:
        mav = M.MAVLink(None, srcSystem=245, srcComponent=190)
        mav.robust_parsing = True
        addr = None
        deadline = time.monotonic() + 15.0
        while addr is None and time.monotonic() < deadline:
            try:
                data, a = sock.recvfrom(65535)
            except socket.timeout:
                continue
            if any(m.get_type() == "HEARTBEAT" for m in mav.parse_buffer(data) or ()):
                addr = a
        assert addr is not None, "no HEARTBEAT from the sitl process"
        sock.sendto(M.MAVLink_command_long_message(1, 1, M.MAV_CMD_NAV_LAND, 0, *[NAN] * 7)
                    .pack(mav), addr)
        deadline = time.monotonic() + 15.0
        while not out.exists() and time.monotonic() < deadline:
            try:
                sock.recvfrom(65535)
            except socket.timeout:
                pass
        first = json.loads(out.read_text())
        assert first["mode"] == "AUTO_LAND" and first["touchdown_time_s"] is not None
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(10) == 0
        last = json.loads(out.read_text())
        # Land, or (PX4's UserModeIntention::onDisarm) back to Hold once the land detector disarmed
        assert last["t_s"] > first["t_s"] and (last["mode"] == "AUTO_LAND"
                                               or (not last["armed"] and last["mode"] == "AUTO_LOITER"))
        assert last["landed_state"] in (1, 4)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
        proc.stdout.close()
        proc.stderr.close()
        sock.close()
