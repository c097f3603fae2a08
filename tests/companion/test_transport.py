"""companion.link.transport: URL parsing and loopback round trips for every transport."""

from __future__ import annotations

import asyncio
import os
import pathlib
import socket
from typing import Any, Awaitable, Callable

import pytest

from companion.errors import LinkError
from companion.link.transport import (DEFAULT_SERIAL_BAUD, Endpoint, MemoryTransport, SerialTransport,
                                      TcpClientTransport, TcpServerTransport, UdpTransport, make_transport,
                                      parse_url)


def run(fn: Callable[[], Awaitable[Any]], timeout_s: float = 10.0) -> Any:
    async def main() -> Any:
        async with asyncio.timeout(timeout_s):
            return await fn()
    return asyncio.run(main())


async def until(pred: Callable[[], bool], timeout_s: float = 2.0) -> None:
    async with asyncio.timeout(timeout_s):
        while not pred():
            await asyncio.sleep(0.001)


@pytest.mark.parametrize("url,expected", [
    ("udpin://0.0.0.0:14540", Endpoint("udpin", host="0.0.0.0", port=14540)),
    ("udpin://127.0.0.1:0", Endpoint("udpin", host="127.0.0.1", port=0)),
    ("udpout://localhost:14580", Endpoint("udpout", host="localhost", port=14580)),
    ("udpin://[::1]:14540", Endpoint("udpin", host="::1", port=14540)),
    ("tcpout://10.0.0.2:5760", Endpoint("tcpout", host="10.0.0.2", port=5760)),
    ("tcpin://0.0.0.0:5760", Endpoint("tcpin", host="0.0.0.0", port=5760)),
    ("serial:///dev/ttyAMA0:921600", Endpoint("serial", path="/dev/ttyAMA0", baudrate=921600)),
    ("serial:///dev/ttyUSB0", Endpoint("serial", path="/dev/ttyUSB0", baudrate=DEFAULT_SERIAL_BAUD)),
    ("serial_flowcontrol:///dev/ttyACM0:57600",
     Endpoint("serial", path="/dev/ttyACM0", baudrate=57600, flow_control=True)),
    ("serial://COM3:115200", Endpoint("serial", path="COM3", baudrate=115200)),
    ("udp://:14540", Endpoint("udpin", host="0.0.0.0", port=14540)),
    ("tcp://127.0.0.1:5760", Endpoint("tcpout", host="127.0.0.1", port=5760)),
    ("memory://", Endpoint("memory")),
])
def test_transport_parse_url_valid(url: str, expected: Endpoint) -> None:
    assert parse_url(url) == expected


@pytest.mark.parametrize("url,msg", [
    ("udpin://:14540", "no host"),
    ("udpin://0.0.0.0", "missing ':port'"),
    ("udpout://127.0.0.1:0", "out of range 1..65535"),
    ("udpin://0.0.0.0:70000", "out of range"),
    ("tcpout://host:abc", "not an integer"),
    ("serial://", "no serial device"),
    ("serial:///dev/ttyS0:fast", "not an integer"),
    ("serial:///dev/ttyS0:0", "positive"),
    ("bluetooth://aa:bb", "unknown scheme"),
    ("/dev/ttyUSB0", "not a URL"),
    ("udpin://[::1]14540", "[ipv6]:port"),
    ("memory://x", "no address"),
])
def test_transport_parse_url_invalid(url: str, msg: str) -> None:
    with pytest.raises(LinkError, match=msg.replace("[", r"\[").replace("(", r"\(")) as ei:
        parse_url(url)
    assert repr(url) in str(ei.value) or url == ""


def test_transport_parse_url_non_str() -> None:
    with pytest.raises(LinkError, match="must be a str"):
        parse_url(14540)  # type: ignore[arg-type]


def test_transport_endpoint_url_roundtrip() -> None:
    for url in ("udpin://0.0.0.0:14540", "tcpout://h:1", "serial:///dev/x:9600", "udpin://[::1]:5"):
        assert parse_url(parse_url(url).url) == parse_url(url)


def test_transport_factory_types() -> None:
    assert isinstance(make_transport("udpin://0.0.0.0:1"), UdpTransport)
    assert isinstance(make_transport("udpout://127.0.0.1:1"), UdpTransport)
    assert isinstance(make_transport("tcpout://127.0.0.1:1"), TcpClientTransport)
    assert isinstance(make_transport("tcpin://127.0.0.1:0"), TcpServerTransport)
    assert isinstance(make_transport("serial:///dev/null:9600"), SerialTransport)
    assert isinstance(make_transport("memory://"), MemoryTransport)


def test_transport_memory_write_fn_and_feed() -> None:
    async def body() -> None:
        sent: list[bytes] = []
        got: list[bytes] = []
        t = MemoryTransport(sent.append)
        t.set_receiver(got.append)
        t.feed(b"early")                       # not open yet: ignored
        await t.open()
        t.write(b"abc")
        t.feed(b"xyz")
        assert sent == [b"abc"] and got == [b"xyz"]
        assert (t.stats.tx_bytes, t.stats.rx_bytes) == (3, 3)
        await t.close()
        t.write(b"late")
        assert sent == [b"abc"] and t.stats.tx_dropped == 1
        m = MemoryTransport()
        await m.open()
        m.write(b"1")
        m.write(b"23")
        assert m.take_written() == b"123" and m.take_written() == b""
    run(body)


def _rmem_max() -> int:
    try:
        return int(pathlib.Path("/proc/sys/net/core/rmem_max").read_text())
    except OSError:
        return 0


def test_transport_udp_in_out_loopback() -> None:
    async def body() -> None:
        server = make_transport("udpin://127.0.0.1:0")
        assert isinstance(server, UdpTransport)
        srv_rx: list[bytes] = []
        server.set_receiver(srv_rx.append)
        await server.open()
        port = server.local_address[1]
        server.write(b"nobody yet")            # no peer learned: dropped, not raised
        assert server.stats.tx_dropped == 1
        client = make_transport(f"udpout://127.0.0.1:{port}")
        cli_rx: list[bytes] = []
        client.set_receiver(cli_rx.append)
        await client.open()
        try:
            assert client.datagram and server.datagram
            granted = min(4 * 1024 * 1024, _rmem_max())
            assert server.rcvbuf_bytes >= granted   # Linux reports twice the set value
            for i in range(50):
                client.write(bytes([i]) * 100)
            await until(lambda: len(srv_rx) == 50)
            assert srv_rx[7] == bytes([7]) * 100
            assert server.peer[1] == client.local_address[1]
            server.write(b"reply")
            await until(lambda: cli_rx == [b"reply"])
            assert client.stats.tx_packets == 50 and server.stats.rx_packets == 50
        finally:
            await client.close()
            await server.close()
        client.write(b"closed")
        assert client.stats.tx_dropped == 1
    run(body)


def test_transport_udp_bind_conflict_is_link_error() -> None:
    async def body() -> None:
        a = make_transport("udpin://127.0.0.1:0")
        await a.open()
        try:
            b = make_transport(f"udpin://127.0.0.1:{a.local_address[1]}")
            with pytest.raises(LinkError, match="cannot open UDP socket"):
                await b.open()
        finally:
            await a.close()
    run(body)


def test_transport_udp_unresolvable_host() -> None:
    async def body() -> None:
        t = make_transport("udpout://no-such-host.invalid:14580")
        with pytest.raises(LinkError, match="cannot resolve"):
            await t.open()
    run(body)


def test_transport_tcp_loopback_and_disconnect() -> None:
    async def body() -> None:
        server = make_transport("tcpin://127.0.0.1:0")
        assert isinstance(server, TcpServerTransport)
        srv_rx: list[bytes] = []
        server.set_receiver(srv_rx.append)
        await server.open()
        port = server.local_address[1]
        client = make_transport(f"tcpout://127.0.0.1:{port}")
        cli_rx: list[bytes] = []
        client.set_receiver(cli_rx.append)
        await client.open()
        try:
            assert not client.datagram
            await asyncio.wait_for(server.connected.wait(), 2)
            client.write(b"hello ")
            client.write(b"world")
            await until(lambda: b"".join(srv_rx) == b"hello world")
            server.write(b"back")
            await until(lambda: b"".join(cli_rx) == b"back")
            await client.close()
            await until(lambda: not server.connected.is_set())
            server.write(b"gone")
            assert server.stats.tx_dropped == 1
        finally:
            await client.close()
            await server.close()
    run(body)


def test_transport_tcp_connect_refused() -> None:
    async def body() -> None:
        s = socket.socket()
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
        s.close()                               # nothing listens there now
        with pytest.raises(LinkError, match="cannot connect"):
            await make_transport(f"tcpout://127.0.0.1:{port}").open()
    run(body)


def test_transport_serial_over_pty() -> None:
    async def body() -> None:
        master, slave = os.openpty()
        path = os.ttyname(slave)
        t = make_transport(f"serial://{path}:921600")
        got: list[bytes] = []
        t.set_receiver(got.append)
        await t.open()
        try:
            import tty
            tty.setraw(master)
            t.write(b"\xfd\x01\x02ping")
            loop = asyncio.get_running_loop()
            buf = b""
            async with asyncio.timeout(2):
                while len(buf) < 7:
                    await asyncio.sleep(0.005)
                    try:
                        buf += await loop.run_in_executor(None, os.read, master, 100)
                    except BlockingIOError:
                        pass
            assert buf == b"\xfd\x01\x02ping"
            os.write(master, b"pong\xfe")
            await until(lambda: b"".join(got) == b"pong\xfe")
            big = bytes(200_000)                # more than the pty buffer: queued, not blocking
            t.write(big)
            assert t.stats.tx_bytes == 7 + len(big)
        finally:
            await t.close()
            os.close(master)
            os.close(slave)
        t.write(b"x")
        assert t.stats.tx_dropped == 1
    run(body)


def test_transport_serial_missing_device() -> None:
    async def body() -> None:
        with pytest.raises(LinkError, match="cannot open serial port"):
            await make_transport("serial:///dev/does-not-exist-42:57600").open()
    run(body)
