"""Byte transports for the MAVLink link, asyncio all the way (no threads), plus an in-memory one.

URLs follow MAVSDK's syntax:

=================================  ==========================================================
``serial:///dev/ttyAMA0:921600``   serial port, baud rate after the last ``:`` (default 57600)
``serial_flowcontrol:///dev/x:N``  the same with RTS/CTS hardware flow control
``udpin://0.0.0.0:14540``          bind and listen; the peer is learned from the first datagram
``udpout://127.0.0.1:14580``       send to host:port from an ephemeral port, accept the answers
``tcpout://host:5760``             TCP client
``tcpin://0.0.0.0:5760``           TCP server; the newest client is the peer
``memory://``                      :class:`MemoryTransport` collecting what is written
=================================  ==========================================================

The deprecated MAVSDK forms ``udp://[host]:port`` (= udpin) and ``tcp://host:port`` (= tcpout)
are accepted with a log warning. IPv6 hosts go in brackets: ``udpin://[::]:14540``.

Every transport's :meth:`Transport.write` is synchronous and never blocks: bytes go to the
kernel or to asyncio's write buffer; when that is impossible (no peer yet, closed, buffer over
its limit) the write is dropped and counted in :attr:`Transport.stats`.
"""

from __future__ import annotations

import asyncio
import errno
import logging
import os
import socket
from dataclasses import dataclass
from typing import Any, Callable

from companion.errors import LinkError

log = logging.getLogger(__name__)

Receiver = Callable[[bytes], None]

SOCKET_BUFFER_BYTES = 4 * 1024 * 1024
DEFAULT_SERIAL_BAUD = 57600
_WRITE_BUFFER_LIMIT = 1024 * 1024      # bytes queued in asyncio/our buffer before we drop
_SCHEMES = ("serial", "serial_flowcontrol", "udpin", "udpout", "tcpin", "tcpout", "memory")


# ---------------------------------------------------------------------- URL parsing
@dataclass(frozen=True, slots=True)
class Endpoint:
    """A parsed link URL."""

    scheme: str                 # one of udpin, udpout, tcpin, tcpout, serial, memory
    host: str = ""
    port: int = 0
    path: str = ""              # serial device
    baudrate: int = 0           # serial
    flow_control: bool = False  # serial RTS/CTS

    @property
    def url(self) -> str:
        if self.scheme == "serial":
            return f"{'serial_flowcontrol' if self.flow_control else 'serial'}://{self.path}:{self.baudrate}"
        if self.scheme == "memory":
            return "memory://"
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"{self.scheme}://{host}:{self.port}"


def _split_host_port(url: str, rest: str, *, listen: bool) -> tuple[str, int]:
    if rest.startswith("["):
        close = rest.find("]")
        if close < 0 or rest[close + 1:close + 2] != ":":
            raise LinkError(f"{url!r}: expected [ipv6]:port")
        host, port_s = rest[1:close], rest[close + 2:]
    else:
        host, sep, port_s = rest.rpartition(":")
        if not sep:
            raise LinkError(f"{url!r}: missing ':port' (expected e.g. udpin://0.0.0.0:14540)")
    if not host:
        hint = " (use 0.0.0.0 to listen on all interfaces)" if listen else ""
        raise LinkError(f"{url!r}: no host given{hint}")
    try:
        port = int(port_s)
    except ValueError:
        raise LinkError(f"{url!r}: port {port_s!r} is not an integer") from None
    lo = 0 if listen else 1
    if not lo <= port <= 65535:
        raise LinkError(f"{url!r}: port {port} out of range {lo}..65535")
    return host, port


def parse_url(url: str) -> Endpoint:
    """Parse a MAVSDK-style connection URL.

    Raises
    ------
    LinkError
        Unknown scheme, missing host/port/device, non-numeric or out-of-range port or baud rate.
    """
    if not isinstance(url, str):
        raise LinkError(f"link URL must be a str, got {type(url).__name__}")
    scheme, sep, rest = url.partition("://")
    if not sep:
        raise LinkError(f"{url!r}: not a URL (expected scheme://..., schemes: {', '.join(_SCHEMES)})")
    scheme = scheme.lower()
    if scheme == "udp":
        log.warning("%r: udp:// is deprecated, use udpin://", url)
        if rest.startswith(":"):
            rest = "0.0.0.0" + rest
        scheme = "udpin"
    elif scheme == "tcp":
        log.warning("%r: tcp:// is deprecated, use tcpout://", url)
        scheme = "tcpout"
    if scheme in ("udpin", "udpout", "tcpin", "tcpout"):
        host, port = _split_host_port(url, rest, listen=scheme.endswith("in"))
        return Endpoint(scheme, host=host, port=port)
    if scheme in ("serial", "serial_flowcontrol"):
        path, sep, baud_s = rest.rpartition(":")
        if not sep or "/" in baud_s or "\\" in baud_s:
            path, baud_s = rest, ""
        if not path:
            raise LinkError(f"{url!r}: no serial device (expected e.g. serial:///dev/ttyAMA0:921600)")
        if baud_s:
            try:
                baud = int(baud_s)
            except ValueError:
                raise LinkError(f"{url!r}: baud rate {baud_s!r} is not an integer") from None
            if baud <= 0:
                raise LinkError(f"{url!r}: baud rate must be positive, got {baud}")
        else:
            baud = DEFAULT_SERIAL_BAUD
        return Endpoint("serial", path=path, baudrate=baud, flow_control=scheme == "serial_flowcontrol")
    if scheme == "memory":
        if rest:
            raise LinkError(f"{url!r}: memory:// takes no address")
        return Endpoint("memory")
    raise LinkError(f"{url!r}: unknown scheme {scheme!r} (supported: {', '.join(_SCHEMES)})")


# ---------------------------------------------------------------------- base
@dataclass(slots=True)
class TransportStats:
    rx_bytes: int = 0
    rx_packets: int = 0     # datagrams / reads / feeds
    tx_bytes: int = 0
    tx_packets: int = 0     # write() calls that were accepted
    tx_dropped: int = 0     # write() calls dropped (no peer, closed, buffer full)
    errors: int = 0         # socket / device errors reported by the OS
    rx_foreign_dropped: int = 0  # UDP datagrams dropped unread: not from the locked peer


class Transport:
    """Base class: one bidirectional byte pipe.

    ``datagram`` is True when every received chunk holds whole MAVLink frames (UDP).
    """

    datagram = False

    def __init__(self, endpoint: Endpoint) -> None:
        self.endpoint = endpoint
        self.stats = TransportStats()
        self._receiver: Receiver | None = None
        self._open = False
        self._drop_logged = False

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.endpoint.url}{'' if self._open else ' closed'}>"

    def set_receiver(self, fn: Receiver | None) -> None:
        """``fn(data)`` is called on the event loop thread for every received chunk."""
        self._receiver = fn

    @property
    def is_open(self) -> bool:
        return self._open

    async def open(self) -> None:
        raise NotImplementedError

    def write(self, data: bytes) -> None:
        raise NotImplementedError

    async def close(self) -> None:
        raise NotImplementedError

    def _deliver(self, data: bytes) -> None:
        self.stats.rx_bytes += len(data)
        self.stats.rx_packets += 1
        fn = self._receiver
        if fn is None:
            return
        try:
            fn(data)
        except Exception:  # a receiver bug must not kill the transport
            log.exception("%r: receiver raised", self)

    def _drop(self, why: str, level: int = logging.WARNING) -> None:
        self.stats.tx_dropped += 1
        if not self._drop_logged:
            self._drop_logged = True
            log.log(level, "%r: dropping writes (%s); further drops are only counted", self, why)

    def _accepted(self, n: int) -> None:
        self.stats.tx_bytes += n
        self.stats.tx_packets += 1
        self._drop_logged = False


# ---------------------------------------------------------------------- memory (lockstep)
class MemoryTransport(Transport):
    """In-process transport for lockstep simulation and tests.

    Parameters
    ----------
    write_fn : callable, optional
        Called synchronously with every outgoing chunk (e.g. ``Simulation.write``). Without it
        the chunks are appended to :attr:`written`.
    datagram : bool
        Whether :meth:`feed` always receives whole frames.
    """

    def __init__(self, write_fn: Callable[[bytes], Any] | None = None, *, datagram: bool = False) -> None:
        super().__init__(Endpoint("memory"))
        self._write_fn = write_fn
        self.datagram = datagram
        self.written: list[bytes] = []

    async def open(self) -> None:
        self._open = True

    def feed(self, data: bytes) -> None:
        """Hand bytes from the other side (the SITL) to our receiver, synchronously."""
        if self._open and data:
            self._deliver(bytes(data))

    def write(self, data: bytes) -> None:
        if not self._open:
            self._drop("closed")
            return
        if self._write_fn is None:
            self.written.append(bytes(data))
        else:
            self._write_fn(data)
        self._accepted(len(data))

    def take_written(self) -> bytes:
        """All bytes collected since the last call (only without ``write_fn``)."""
        out = b"".join(self.written)
        self.written.clear()
        return out

    async def close(self) -> None:
        self._open = False


# ---------------------------------------------------------------------- UDP
class _UdpProtocol(asyncio.DatagramProtocol):
    def __init__(self, owner: "UdpTransport") -> None:
        self.owner = owner

    def datagram_received(self, data: bytes, addr: Any) -> None:
        self.owner._on_datagram(data, addr)

    def error_received(self, exc: Exception) -> None:
        self.owner.stats.errors += 1
        log.debug("%r: socket error %s", self.owner, exc)


class UdpTransport(Transport):
    """``udpin`` (bind, learn the peer from the first datagram) or ``udpout`` (send to host:port).

    Peer locking (used by the link with MAVLink signing on ``udpin``): :meth:`lock_peer` pins the
    peer to one address; from then on datagrams from any other address are dropped before they
    are read (counted in ``stats.rx_foreign_dropped``) and replies always go to the locked peer.
    With ``learn_peer = False`` the first datagram does not make its sender the peer: nothing is
    sent until :meth:`lock_peer` (writes are dropped and counted as "no peer yet").
    ``last_rx_addr`` is the sender of the datagram being delivered (valid inside the receiver).
    """

    datagram = True

    def __init__(self, endpoint: Endpoint, *, bufsize: int = SOCKET_BUFFER_BYTES) -> None:
        if endpoint.scheme not in ("udpin", "udpout"):
            raise LinkError(f"UdpTransport cannot serve {endpoint.url}")
        super().__init__(endpoint)
        self._bufsize = bufsize
        self._transport: asyncio.DatagramTransport | None = None
        self.peer: Any = None            # address we send to
        self.local_address: Any = None
        self.rcvbuf_bytes = 0            # what the kernel granted (Linux reports double)
        self.learn_peer = True           # udpin: the first datagram's sender becomes the peer
        self.locked_peer: Any = None     # set by lock_peer(): only this address is read
        self.last_rx_addr: Any = None    # sender of the datagram being delivered
        self._foreign_logged = False

    def lock_peer(self, addr: Any) -> None:
        """Pin the peer to ``addr``: later datagrams from other addresses are dropped and counted."""
        if addr is None:
            raise LinkError("lock_peer(None)")
        if self.locked_peer is not None:
            if addr != self.locked_peer:
                raise LinkError(f"{self.endpoint.url}: peer already locked to {self.locked_peer}")
            return
        self.locked_peer = addr
        if self.peer != addr:
            if self.peer is not None:
                log.warning("%s: peer %s replaced by %s (locked)", self.endpoint.url, self.peer, addr)
            self.peer = addr
        log.info("%s: peer locked to %s; datagrams from other addresses are dropped", self.endpoint.url, addr)

    async def open(self) -> None:
        if self._open:
            return
        ep = self.endpoint
        loop = asyncio.get_running_loop()
        try:
            infos = await loop.getaddrinfo(ep.host, ep.port, type=socket.SOCK_DGRAM)
        except OSError as exc:
            raise LinkError(f"{ep.url}: cannot resolve {ep.host!r}: {exc}") from exc
        family, _, _, _, addr = infos[0]
        sock = socket.socket(family, socket.SOCK_DGRAM)
        try:
            for opt in (socket.SO_RCVBUF, socket.SO_SNDBUF):
                try:
                    sock.setsockopt(socket.SOL_SOCKET, opt, self._bufsize)
                except OSError as exc:
                    log.warning("%s: cannot set socket buffer to %d bytes: %s", ep.url, self._bufsize, exc)
            self.rcvbuf_bytes = sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
            if ep.scheme == "udpin":
                sock.bind(addr)
            else:
                sock.bind(("::" if family == socket.AF_INET6 else "0.0.0.0", 0))
                self.peer = addr
            sock.setblocking(False)
            self._transport, _ = await loop.create_datagram_endpoint(lambda: _UdpProtocol(self), sock=sock)
        except OSError as exc:
            sock.close()
            raise LinkError(f"{ep.url}: cannot open UDP socket: {exc}") from exc
        self.local_address = sock.getsockname()
        self._open = True
        log.info("%s: UDP open on %s (SO_RCVBUF %d)", ep.url, self.local_address, self.rcvbuf_bytes)

    def _on_datagram(self, data: bytes, addr: Any) -> None:
        locked = self.locked_peer
        if locked is not None and addr != locked:
            st = self.stats
            st.rx_foreign_dropped += 1
            if st.rx_foreign_dropped == 1 or st.rx_foreign_dropped % 1000 == 0:
                log.warning("%s: dropped a datagram from %s: the peer is locked to %s (%d dropped so far)",
                            self.endpoint.url, addr, locked, st.rx_foreign_dropped)
            return
        if self.peer is None:
            if self.learn_peer:
                self.peer = addr
                log.info("%s: peer is %s", self.endpoint.url, addr)
        elif addr != self.peer and self.endpoint.scheme == "udpin" and not self._foreign_logged:
            self._foreign_logged = True
            log.warning("%s: datagram from %s, but the peer is %s (still delivered, replies go to the peer)",
                        self.endpoint.url, addr, self.peer)
        self.last_rx_addr = addr
        try:
            self._deliver(data)
        finally:
            self.last_rx_addr = None

    def write(self, data: bytes) -> None:
        tr = self._transport
        if tr is None or tr.is_closing():
            self._drop("closed")
            return
        if self.peer is None:
            self._drop("no peer yet: nothing (with signing: nothing validly signed) received on udpin",
                       logging.DEBUG)
            return
        if tr.get_write_buffer_size() > _WRITE_BUFFER_LIMIT:
            self._drop("socket send buffer full")
            return
        tr.sendto(data, self.peer)
        self._accepted(len(data))

    async def close(self) -> None:
        self._open = False
        if self._transport is not None:
            self._transport.close()
            self._transport = None
            await asyncio.sleep(0)  # let connection_lost run


# ---------------------------------------------------------------------- TCP
class _TcpProtocol(asyncio.Protocol):
    def __init__(self, owner: "_TcpBase") -> None:
        self.owner = owner
        self.transport: asyncio.Transport | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        assert isinstance(transport, asyncio.Transport)
        self.transport = transport
        sock = transport.get_extra_info("socket")
        if sock is not None:
            try:
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            except OSError:
                pass
        self.owner._connected(self)

    def data_received(self, data: bytes) -> None:
        self.owner._deliver(data)

    def connection_lost(self, exc: Exception | None) -> None:
        self.owner._disconnected(self, exc)


class _TcpBase(Transport):
    def __init__(self, endpoint: Endpoint) -> None:
        super().__init__(endpoint)
        self._conn: _TcpProtocol | None = None
        self.connected = asyncio.Event()

    def _connected(self, proto: _TcpProtocol) -> None:
        old = self._conn
        self._conn = proto
        self.connected.set()
        if old is not None and old.transport is not None:
            log.warning("%s: new client %s replaces %s", self.endpoint.url,
                        proto.transport.get_extra_info("peername") if proto.transport else None,
                        old.transport.get_extra_info("peername"))
            old.transport.close()

    def _disconnected(self, proto: _TcpProtocol, exc: Exception | None) -> None:
        if self._conn is proto:
            self._conn = None
            self.connected.clear()
            if self._open:
                log.warning("%s: connection lost (%s)", self.endpoint.url, exc or "closed by peer")

    def write(self, data: bytes) -> None:
        conn = self._conn
        if not self._open or conn is None or conn.transport is None or conn.transport.is_closing():
            self._drop("not connected")
            return
        if conn.transport.get_write_buffer_size() > _WRITE_BUFFER_LIMIT:
            self._drop("TCP write buffer full")
            return
        conn.transport.write(data)
        self._accepted(len(data))

    async def close(self) -> None:
        self._open = False
        if self._conn is not None and self._conn.transport is not None:
            self._conn.transport.close()
        self._conn = None
        await asyncio.sleep(0)


class TcpClientTransport(_TcpBase):
    """``tcpout://host:port``; no automatic reconnection."""

    async def open(self) -> None:
        if self._open:
            return
        ep = self.endpoint
        loop = asyncio.get_running_loop()
        try:
            await loop.create_connection(lambda: _TcpProtocol(self), ep.host, ep.port)
        except OSError as exc:
            raise LinkError(f"{ep.url}: cannot connect: {exc}") from exc
        self._open = True


class TcpServerTransport(_TcpBase):
    """``tcpin://host:port``: listens; the newest client is the peer (an older one is closed)."""

    def __init__(self, endpoint: Endpoint) -> None:
        super().__init__(endpoint)
        self._server: asyncio.base_events.Server | None = None
        self.local_address: Any = None

    async def open(self) -> None:
        if self._open:
            return
        ep = self.endpoint
        loop = asyncio.get_running_loop()
        try:
            self._server = await loop.create_server(lambda: _TcpProtocol(self), ep.host, ep.port,
                                                    reuse_address=True)
        except OSError as exc:
            raise LinkError(f"{ep.url}: cannot listen: {exc}") from exc
        self.local_address = self._server.sockets[0].getsockname()
        self._open = True

    async def close(self) -> None:
        await super().close()
        if self._server is not None:
            self._server.close()
            await self._server.wait_closed()
            self._server = None


# ---------------------------------------------------------------------- serial
class SerialTransport(Transport):
    """Serial port opened non-blocking with pyserial, driven by ``loop.add_reader/add_writer`` (POSIX)."""

    def __init__(self, endpoint: Endpoint) -> None:
        if endpoint.scheme != "serial":
            raise LinkError(f"SerialTransport cannot serve {endpoint.url}")
        super().__init__(endpoint)
        self._ser: Any = None
        self._fd = -1
        self._loop: asyncio.AbstractEventLoop | None = None
        self._pending = bytearray()

    async def open(self) -> None:
        if self._open:
            return
        import serial  # pyserial; imported lazily so UDP-only users do not need it

        ep = self.endpoint
        try:
            self._ser = serial.Serial(ep.path, ep.baudrate, timeout=0, write_timeout=0,
                                      rtscts=ep.flow_control, exclusive=True)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise LinkError(f"{ep.url}: cannot open serial port: {exc}") from exc
        self._fd = self._ser.fileno()
        os.set_blocking(self._fd, False)
        self._loop = asyncio.get_running_loop()
        self._loop.add_reader(self._fd, self._on_readable)
        self._open = True

    def _on_readable(self) -> None:
        try:
            data = os.read(self._fd, 65536)
        except BlockingIOError:
            return
        except OSError as exc:
            self._fail(exc)
            return
        if data:
            self._deliver(data)

    def _fail(self, exc: Exception) -> None:
        self.stats.errors += 1
        log.error("%s: serial error, closing: %s", self.endpoint.url, exc)
        self._teardown()

    def write(self, data: bytes) -> None:
        if not self._open:
            self._drop("closed")
            return
        if self._pending:
            if len(self._pending) + len(data) > _WRITE_BUFFER_LIMIT:
                self._drop("serial write buffer full")
                return
            self._pending += data
            self._accepted(len(data))
            return
        try:
            n = os.write(self._fd, data)
        except BlockingIOError:
            n = 0
        except OSError as exc:
            self._fail(exc)
            return
        self._accepted(len(data))
        if n < len(data):
            self._pending += data[n:]
            assert self._loop is not None
            self._loop.add_writer(self._fd, self._on_writable)

    def _on_writable(self) -> None:
        try:
            n = os.write(self._fd, self._pending)
        except BlockingIOError:
            return
        except OSError as exc:
            if exc.errno == errno.EAGAIN:
                return
            self._fail(exc)
            return
        del self._pending[:n]
        if not self._pending and self._loop is not None:
            self._loop.remove_writer(self._fd)

    def _teardown(self) -> None:
        self._open = False
        if self._loop is not None and self._fd >= 0:
            self._loop.remove_reader(self._fd)
            self._loop.remove_writer(self._fd)
        if self._ser is not None:
            try:
                self._ser.close()
            except Exception:  # closing a vanished device may fail; nothing to do
                pass
        self._ser = None
        self._fd = -1
        self._pending.clear()

    async def close(self) -> None:
        self._teardown()


# ---------------------------------------------------------------------- factory
def make_transport(url: str | Endpoint) -> Transport:
    """An unopened transport for ``url`` (call ``await t.open()``)."""
    ep = parse_url(url) if isinstance(url, str) else url
    if ep.scheme in ("udpin", "udpout"):
        return UdpTransport(ep)
    if ep.scheme == "tcpout":
        return TcpClientTransport(ep)
    if ep.scheme == "tcpin":
        return TcpServerTransport(ep)
    if ep.scheme == "serial":
        return SerialTransport(ep)
    if ep.scheme == "memory":
        return MemoryTransport()
    raise LinkError(f"no transport for scheme {ep.scheme!r}")
