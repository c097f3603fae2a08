"""Real-time UDP front end of the SITL, laid out like PX4 SITL's MAVLink links.

Per link: bind a local UDP port, send every frame of one :class:`sitl.sim.Port` to a remote
address, and switch the remote to the source of the last datagram that held an *accepted* MAVLink
frame (CRC-valid; with signing on, also validly signed and not replayed), so that garbage or a
forged sender on the same port cannot redirect the telemetry. (PX4 itself locks onto the first
partner of a UDP link; following the last authenticated one also lets a restarted companion on a
new port reconnect.) Defaults
(instance 0, as PX4 SITL): the Onboard/API link sends from 14580 to 127.0.0.1:14540 (MAVSDK /
companion, ``udpin://0.0.0.0:14540``), the Normal/GCS link from 18570 to 127.0.0.1:14550 (QGC).
Sockets get a 4 MB receive buffer (bursts of setpoints are otherwise dropped by the kernel) and no
SO_REUSEADDR, so a second SITL on the same ports fails to start instead of mixing two vehicles.

Pacing: physics steps are scheduled on absolute wall-clock deadlines (``t_wall = t0 + t_sim /
speed``); the loop sleeps until the next deadline (no busy wait) and, when it falls behind by more
than :data:`MAX_LAG_S` of sim time (CPU starved), it re-bases instead of bursting and counts an
overrun. ``speed`` > 1 runs faster than real time.
"""

from __future__ import annotations

import asyncio
import logging
import socket
from collections.abc import Callable, Sequence
from dataclasses import dataclass

__all__ = ["LinkSpec", "DEFAULT_LINKS", "UdpLink", "UdpServer", "MAX_LAG_S", "RCVBUF_BYTES"]

log = logging.getLogger(__name__)

RCVBUF_BYTES = 4 * 1024 * 1024
MAX_LAG_S = 0.25  # s of sim time behind schedule before the pacing re-bases
_MAX_BATCH_STEPS = 200


@dataclass(frozen=True, slots=True)
class LinkSpec:
    """One MAVLink link: the port name in the Simulation, local and remote UDP ports, stream mode."""

    name: str
    local_port: int
    remote_port: int
    mode: str = "onboard"


DEFAULT_LINKS: tuple[LinkSpec, ...] = (
    LinkSpec("default", 14580, 14540, "onboard"),
    LinkSpec("gcs", 18570, 14550, "normal"),
)


class _Protocol(asyncio.DatagramProtocol):
    def __init__(self, link: UdpLink) -> None:
        self.link = link

    def connection_made(self, transport) -> None:  # type: ignore[override]
        self.link.transport = transport

    def datagram_received(self, data: bytes, addr) -> None:
        self.link.on_datagram(data, addr)

    def error_received(self, exc: Exception) -> None:
        self.link.tx_errors += 1  # ECONNREFUSED while nobody listens on the remote port


class UdpLink:
    """A bound UDP socket feeding one simulation port and sending its frames to the peer."""

    def __init__(self, spec: LinkSpec, port, remote_host: str) -> None:
        self.spec = spec
        self.port = port
        self.remote = (remote_host, spec.remote_port)
        self.transport: asyncio.DatagramTransport | None = None
        self.rx_datagrams = 0
        self.tx_datagrams = 0
        self.tx_errors = 0

    def on_datagram(self, data: bytes, addr) -> None:
        self.rx_datagrams += 1
        self.port.write(data, (addr[0], addr[1]))

    def on_accepted_source(self, addr) -> None:
        """A datagram from ``addr`` held an accepted frame: reply there from now on."""
        if addr != self.remote:
            log.info("link %s: peer is now %s:%d", self.spec.name, addr[0], addr[1])
            self.remote = addr

    def send(self, frame: bytes) -> None:
        tr = self.transport
        if tr is None or tr.is_closing():
            return
        try:
            tr.sendto(frame, self.remote)
            self.tx_datagrams += 1
        except OSError:
            self.tx_errors += 1


class UdpServer:
    """Run a :class:`sitl.sim.Simulation` in (scaled) real time behind PX4-SITL-like UDP links.

    Parameters
    ----------
    sim : sitl.sim.Simulation
    links : sequence of LinkSpec
        The link named ``"default"`` uses the simulation's default port; others are added.
    bind_host : str
        Local address to bind (loopback by default).
    remote_host : str
        Initial destination host of every link (until a peer talks to us).
    speed : float
        Sim seconds per wall second.
    """

    def __init__(self, sim, links: Sequence[LinkSpec] = DEFAULT_LINKS, bind_host: str = "127.0.0.1",
                 remote_host: str = "127.0.0.1", speed: float = 1.0) -> None:
        if not speed > 0:
            raise ValueError(f"speed: expected > 0, got {speed!r}")
        self.sim = sim
        self.specs = tuple(links)
        self.bind_host = bind_host
        self.remote_host = remote_host
        self.speed = float(speed)
        self.links: list[UdpLink] = []
        self.overruns = 0
        self.after_steps: list[Callable[[], None]] = []  # run after every batch of physics steps
        self._stop = asyncio.Event()

    async def start(self) -> None:
        """Bind every link's socket (raises OSError if a port is taken)."""
        loop = asyncio.get_running_loop()
        try:
            for spec in self.specs:
                port = self.sim.ports.get(spec.name) or self.sim.add_port(spec.name, spec.mode)
                link = UdpLink(spec, port, self.remote_host)
                sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                try:
                    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RCVBUF_BYTES)
                    sock.bind((self.bind_host, spec.local_port))
                    sock.setblocking(False)
                except OSError:
                    sock.close()
                    raise
                await loop.create_datagram_endpoint(lambda link=link: _Protocol(link), sock=sock)
                port.set_receiver(link.send)
                port.on_accepted_source = link.on_accepted_source
                self.links.append(link)
                log.info("link %s: udp %s:%d -> %s:%d (%s)", spec.name, self.bind_host,
                         spec.local_port, self.remote_host, spec.remote_port, spec.mode)
        except BaseException:
            self.close()
            raise

    def stop(self) -> None:
        """Ask :meth:`run` to return after the current batch of steps."""
        self._stop.set()

    def close(self) -> None:
        for link in self.links:
            link.port.set_receiver(None)
            link.port.on_accepted_source = None
            if link.transport is not None:
                link.transport.close()
        self.links.clear()

    async def run(self, duration_s: float | None = None) -> None:
        """Step the simulation on wall-clock deadlines until :meth:`stop` or ``duration_s`` sim s."""
        loop = asyncio.get_running_loop()
        sim = self.sim
        dt = sim.dt
        speed = self.speed
        wall0 = loop.time()
        sim0 = sim.t_s
        stop = self._stop
        while not stop.is_set():
            if duration_s is not None and sim.t_s >= duration_s - 0.5 * dt:
                break
            now = loop.time()
            target = sim0 + (now - wall0) * speed
            if duration_s is not None:
                target = min(target, duration_s)
            if target - sim.t_s > MAX_LAG_S:
                self.overruns += 1
                log.warning("sitl: %.3f s behind real time, re-basing the schedule",
                            target - sim.t_s)
                wall0, sim0 = now, sim.t_s
                target = sim.t_s + dt
            n = 0
            while sim.t_s + 0.5 * dt <= target and n < _MAX_BATCH_STEPS:
                sim.step()
                n += 1
            for fn in self.after_steps:
                fn()
            next_wall = wall0 + (sim.t_s + dt - sim0) / speed
            delay = next_wall - loop.time()
            await asyncio.sleep(delay if delay > 0 else 0)

    async def __aenter__(self) -> UdpServer:
        await self.start()
        return self

    async def __aexit__(self, *exc) -> None:
        self.close()
