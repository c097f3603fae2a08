"""A minimal PX4-like autopilot scripted with pymavlink, for the link tests (not a plant).

Sans-I/O: ``receive(bytes)`` takes what the companion sent, ``advance(t_ns)`` moves its time and
queues HEARTBEAT (1 Hz) plus the streams requested with SET_MESSAGE_INTERVAL; ``take_output()``
returns the queued frames. :class:`LockstepDriver` runs it against a ``ManualClock`` through a
``MemoryTransport``; :class:`UdpFakeAutopilot` runs it in real time over UDP. :func:`sitl_udp`
runs the real ``sitl.sim.Simulation`` behind ``sitl.udp.UdpServer`` on ephemeral ports.

PX4 behaviour copied: COMMAND_ACK to the sender, DO_SET_MODE p2/p3 as small ints, OFFBOARD only
with a SET_ATTITUDE_TARGET (type_mask 128) in the last 0.5 s (else TEMPORARILY_REJECTED +
STATUSTEXT), params with byte-wise INT32 encoding, NaN params = not given.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import socket
import struct
import time
from typing import Any, AsyncIterator


from companion.clock import ManualClock, settle
from mavcommon.codec import (MavlinkCodec, param_bytes_to_value, param_id_str, param_value_raw,
                                  param_value_to_bytes)
from companion.link.transport import MemoryTransport

OFFBOARD = 6 << 16


class FakeAutopilot:
    def __init__(self, sysid: int = 1, compid: int = 1) -> None:
        self.codec = MavlinkCodec(sysid, compid)
        self.mav = self.codec.mav
        self.t_ns = 0
        self.out: list[bytes] = []
        self.received: list[Any] = []
        self.armed = False
        self.custom_mode = 3 << 16              # POSCTL
        self.landed_state = 1
        self.last_setpoint_ns: int | None = None
        self.setpoints: list[Any] = []
        self.intervals_us: dict[int, float] = {}
        self._next_due: dict[int, int] = {}
        self._next_hb = 0
        self.heartbeat = True
        self.drop_commands: set[int] = set()     # never ACK these
        self.in_progress_first: set[int] = set() # ACK IN_PROGRESS once, then ACCEPTED
        self.reject_intervals: set[int] = set()  # 511 for these msg ids -> DENIED
        self.drop_param_reads = 0                # ignore this many PARAM_REQUEST_READ
        self.out_delayed: Any = None
        self.drop_list_indices: set[int] = set() # skip these indices in PARAM_REQUEST_LIST answers
        self.params: dict[str, tuple[float | int, int]] = {
            "COM_OF_LOSS_T": (1.0, 9), "MAV_1_CONFIG": (102, 6), "MPC_THR_HOVER": (0.5, 9),
            "COM_DISARM_LAND": (2.0, 9), "SYS_AUTOSTART": (4001, 6), "COM_OBL_RC_ACT": (0, 6)}

    # -------------------------------------------------------------- I/O
    def take_output(self) -> list[bytes]:
        out, self.out = self.out, []
        return out

    def _send(self, msg: Any) -> None:
        self.out.append(self.codec.encode(msg))

    def receive(self, data: bytes) -> None:
        for m in self.codec.decode(data):
            self.received.append(m)
            h = getattr(self, "_on_" + m.get_type().lower(), None)
            if h is not None:
                h(m)

    def advance(self, t_ns: int) -> None:
        self.t_ns = t_ns
        if self.heartbeat and t_ns >= self._next_hb:
            self._next_hb = t_ns + 1_000_000_000
            self._send_heartbeat()
        for msg_id, due in list(self._next_due.items()):
            if t_ns >= due:
                self._emit_stream(msg_id)
                self._next_due[msg_id] = max(due + int(self.intervals_us[msg_id] * 1e3), t_ns)

    # -------------------------------------------------------------- behaviour
    def _send_heartbeat(self) -> None:
        base = 1 | (128 if self.armed else 0)
        self._send(self.mav.heartbeat_encode(2, 12, base, self.custom_mode, 4 if self.armed else 3))

    def _emit_stream(self, msg_id: int) -> None:
        ms = self.t_ns // 1_000_000
        mav = self.mav
        if msg_id == 30:
            self._send(mav.attitude_encode(ms, 0.1, -0.2, 0.3, 0.01, 0.02, 0.03))
        elif msg_id == 31:
            self._send(mav.attitude_quaternion_encode(ms, 1.0, 0.0, 0.0, 0.0, 0.01, 0.02, 0.03))
        elif msg_id == 32:
            self._send(mav.local_position_ned_encode(ms, 1.0, 2.0, -3.0, 0.1, 0.2, -0.3))
        elif msg_id == 105:
            self._send(mav.highres_imu_encode(self.t_ns // 1000, 0.0, 0.0, -9.81, 0.01, 0.02, 0.03,
                                              0, 0, 0, 0, 0, 0, 0, 0x3F))
        elif msg_id == 132:
            self._send(mav.distance_sensor_encode(ms, 10, 1200, 250, 0, 0, 25, 0))
        elif msg_id == 245:
            self._send(mav.extended_sys_state_encode(0, self.landed_state))

    def _ack(self, m: Any, result: int) -> None:
        self._send(self.mav.command_ack_encode(m.command, result, 0, 0, m.get_srcSystem(), m.get_srcComponent()))

    def _statustext(self, severity: int, text: str) -> None:
        self._send(self.mav.statustext_encode(severity, text.encode()))

    def _on_set_attitude_target(self, m: Any) -> None:
        if m.type_mask & 128:
            self.last_setpoint_ns = self.t_ns
            self.setpoints.append(m)

    def _on_command_long(self, m: Any) -> None:
        if m.target_system not in (0, self.codec.sysid) or m.target_component not in (0, self.codec.compid):
            return
        if m.command in self.drop_commands:
            return
        if m.command in self.in_progress_first:
            self.in_progress_first.discard(m.command)
            self._ack(m, 5)
            self.out_delayed = m
            return
        if m.command == 400:
            self.armed = (not math.isnan(m.param1)) and int(m.param1) == 1
            self._ack(m, 0)
            self._send_heartbeat()
        elif m.command == 176:
            main = int(m.param2) if not math.isnan(m.param2) else 0
            sub = int(m.param3) if not math.isnan(m.param3) else 0
            if main == 6 and (self.last_setpoint_ns is None or self.t_ns - self.last_setpoint_ns > 500_000_000):
                self._statustext(4, "Switching to Offboard is currently not available")
                self._ack(m, 1)
                return
            self.custom_mode = (main << 16) | (sub << 24)
            self._ack(m, 0)
            self._send_heartbeat()
        elif m.command == 511:
            msg_id = int(m.param1)
            if msg_id in self.reject_intervals:
                self._ack(m, 2)
                return
            if m.param2 > 0:
                self.intervals_us[msg_id] = m.param2
                self._next_due[msg_id] = self.t_ns
            else:
                self.intervals_us.pop(msg_id, None)
                self._next_due.pop(msg_id, None)
            self._ack(m, 0)
        elif m.command == 512:      # REQUEST_MESSAGE (MAVSDK asks for AUTOPILOT_VERSION, HOME_POSITION)
            self._ack(m, 3)
        else:
            self._ack(m, 3)

    def finish_in_progress(self) -> None:
        m = self.out_delayed
        if m is not None:
            self._ack(m, 0)
            self.out_delayed = None

    def _param_value(self, name: str, index: int) -> None:
        value, ptype = self.params[name]
        payload = param_value_to_bytes(value, ptype) + struct.pack("<HH16sB", len(self.params), index,
                                                                    name.encode(), ptype)
        self.out.append(self.codec.encode_payload(22, payload))

    def _on_param_request_read(self, m: Any) -> None:
        if self.drop_param_reads > 0:
            self.drop_param_reads -= 1
            return
        names = sorted(self.params)
        name = param_id_str(m.param_id)
        if m.param_index >= 0:
            if m.param_index >= len(names):
                return
            name = names[m.param_index]
        if name in self.params:
            self._param_value(name, names.index(name))

    def _on_param_request_list(self, m: Any) -> None:
        for i, name in enumerate(sorted(self.params)):
            if i not in self.drop_list_indices:
                self._param_value(name, i)

    def _on_param_set(self, m: Any) -> None:
        name = param_id_str(m.param_id)
        if name not in self.params:
            return
        _, ptype = self.params[name]
        if m.param_type == ptype:
            self.params[name] = (param_bytes_to_value(param_value_raw(m), ptype), ptype)
        self._param_value(name, sorted(self.params).index(name))


# ---------------------------------------------------------------------- drivers
class LockstepDriver:
    """Steps the fake 1 ms at a time: advance fake, feed its frames, advance the clock, settle."""

    def __init__(self, fake: FakeAutopilot, clock: ManualClock, step_ns: int = 1_000_000) -> None:
        self.fake = fake
        self.clock = clock
        self.step_ns = step_ns
        self.transport = MemoryTransport(fake.receive)

    async def run(self, until_ns: int | None = None) -> None:
        t = self.clock.now_ns()
        while until_ns is None or t < until_ns:
            t += self.step_ns
            self.fake.advance(t)
            for frame in self.fake.take_output():
                self.transport.feed(frame)
            self.clock.advance_to(t)
            await settle()


class UdpFakeAutopilot:
    """Real-time fake over UDP: binds an ephemeral port, sends to ``remote`` (host, port)."""

    def __init__(self, remote: tuple[str, int] | None = None, bind_port: int = 0) -> None:
        self.fake = FakeAutopilot()
        self.remote = remote
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 * 1024 * 1024)
        self.sock.bind(("127.0.0.1", bind_port))
        self.sock.setblocking(False)
        self.port = self.sock.getsockname()[1]
        self._t0 = time.monotonic_ns()
        self._task: asyncio.Task | None = None

    def _readable(self) -> None:
        while True:
            try:
                data, addr = self.sock.recvfrom(65536)
            except BlockingIOError:
                return
            if self.remote is None:
                self.remote = addr
            self.fake.receive(data)

    async def _run(self) -> None:
        loop = asyncio.get_running_loop()
        loop.add_reader(self.sock.fileno(), self._readable)
        try:
            while True:
                self.fake.advance(time.monotonic_ns() - self._t0)
                out = self.fake.take_output()
                if self.remote is not None:
                    for frame in out:
                        try:
                            self.sock.sendto(frame, self.remote)
                        except OSError:
                            pass
                await asyncio.sleep(0.001)
        finally:
            loop.remove_reader(self.sock.fileno())

    async def __aenter__(self) -> "UdpFakeAutopilot":
        self._task = asyncio.get_running_loop().create_task(self._run())
        return self

    async def __aexit__(self, *exc: Any) -> None:
        assert self._task is not None
        self._task.cancel()
        try:
            await self._task
        except asyncio.CancelledError:
            pass
        self.sock.close()


@contextlib.asynccontextmanager
async def sitl_udp(remote_port: int) -> AsyncIterator[Any]:
    """sitl.udp.UdpServer with one Onboard link: binds an ephemeral local port, sends to
    127.0.0.1:remote_port, runs the simulation in real time. Yields the server."""
    import pytest

    sim_mod = pytest.importorskip("sitl.sim")
    plant_mod = pytest.importorskip("sitl.plant")
    udp_mod = pytest.importorskip("sitl.udp")
    sim = sim_mod.Simulation(sim_mod.SimConfig(plant=plant_mod.PlantConfig(start="ground")))
    server = udp_mod.UdpServer(sim, links=(udp_mod.LinkSpec("default", 0, remote_port, "onboard"),))
    await server.start()
    task = asyncio.get_running_loop().create_task(server.run())
    try:
        yield server
    finally:
        server.stop()
        with contextlib.suppress(asyncio.CancelledError):
            await task
        server.close()


def sitl_port(server: Any) -> int:
    return server.links[0].transport.get_extra_info("sockname")[1]


def sitl_cut(server: Any, cut: bool) -> None:
    """Drop (True) or restore (False) every frame the SITL sends."""
    link = server.links[0]
    link.port.set_receiver(None if cut else link.send)



def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that was free a moment ago."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


#: Streams both link backends request from :func:`sitl_udp` in :func:`sitl_udp_link`.
SITL_STREAM_RATES = {30: 200.0, 105: 100.0, 32: 50.0, 132: 50.0, 245: 5.0}


@contextlib.asynccontextmanager
async def sitl_udp_link(link_cls: Any) -> AsyncIterator[tuple[Any, Any, dict[str, int]]]:
    """:func:`sitl_udp` and a started ``link_cls(url, stream_rates=SITL_STREAM_RATES)`` listening
    on the SITL's remote port; yields ``(link, server, names)``, ``names`` counting the received
    messages by name. The link is closed on exit."""
    port = free_udp_port()
    async with sitl_udp(port) as server:
        link = link_cls(f"udpin://127.0.0.1:{port}", stream_rates=SITL_STREAM_RATES)
        names: dict[str, int] = {}
        link.add_message_listener(lambda d, n, f, raw, t: names.__setitem__(n, names.get(n, 0) + 1)
                                  if d == "in" else None)
        await link.start(timeout_s=5.0)
        try:
            yield link, server, names
        finally:
            await link.close()


async def sitl_udp_flight(link: Any, names: dict[str, int], t_boot_ms: Any, status_timeout_s: float,
                          extra_counts: dict[str, tuple[int, int]] | None = None) -> None:
    """The flow every link backend flies against :func:`sitl_udp` (``link`` and ``names`` from
    :func:`sitl_udp_link`).

    Checks the streams over one second (``extra_counts``: more ``name -> (min, max)``), arms,
    sees OFFBOARD refused (TEMPORARILY_REJECTED) before any setpoint and accepted after 1.2 s of
    them (stamped ``t_boot_ms()``), holds, force-disarms, writes INT32 and REAL32 parameters and
    reads one back.
    """
    from companion.errors import CommandRejected
    from companion.types import RateThrustSetpoint
    import pytest

    assert all(r == 0 for r in link.stream_results.values()), link.stream_results
    names.clear()
    await asyncio.sleep(1.0)
    counts = {"ATTITUDE": (140, 230), "HIGHRES_IMU": (70, 120), "LOCAL_POSITION_NED": (35, 60),
              **(extra_counts or {})}
    for name, (lo, hi) in counts.items():
        assert lo <= names.get(name, 0) <= hi, (name, names.get(name, 0))
    await link.arm()
    await link.wait_for_status(lambda s: s.armed, timeout_s=status_timeout_s)
    with pytest.raises(CommandRejected) as ei:
        await link.set_px4_mode(6)
    assert ei.value.result == 1
    t_end = time.monotonic() + 1.2
    while time.monotonic() < t_end:
        link.send_rates(RateThrustSetpoint(0.0, 0.0, 0.0, 0.05), t_boot_ms())
        await asyncio.sleep(0.01)
    await link.set_px4_mode(6)
    await link.wait_for_status(lambda s: s.main_mode == 6, timeout_s=status_timeout_s)
    await link.hold()
    await link.disarm(force=True)
    assert await link.param_set("COM_OBL_RC_ACT", 4, 6) == 4
    assert await link.param_read("COM_OBL_RC_ACT") == (4, 6)
    assert await link.param_set("COM_OF_LOSS_T", 0.5, 9) == 0.5
