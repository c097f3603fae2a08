"""``udpin://`` with MAVLink signing: the link pins its peer to the first address that sends a
validly signed frame; datagrams from any other address are then dropped unread and counted, and
nothing we send goes anywhere else. Real bytes over UDP loopback: the autopilot and a second
sender ("intruder") are two ordinary sockets on their own ports."""

from __future__ import annotations

import asyncio
import socket
import time

import pytest

from companion.errors import LinkError
from companion.link.pymavlink_link import PymavlinkLink
from companion.link.transport import UdpTransport, make_transport
from companion.types import AttitudeSample
from mavcommon.codec import MavlinkCodec
from mavcommon.signing import SigningState, wall_clock_ticks
from sec_util import KEY, OTHER_KEY, codec

MAV_TYPE_QUADROTOR = 2
MAV_AUTOPILOT_PX4 = 12


class Peer:
    """A plain non-blocking UDP socket on 127.0.0.1 that sends frames of one codec."""

    def __init__(self, c: MavlinkCodec | None) -> None:
        self.c = c
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.addr = self.sock.getsockname()

    def send(self, to, frame: bytes) -> None:
        self.sock.sendto(frame, to)

    def heartbeat(self) -> bytes:
        return self.c.encode(self.c.mav.heartbeat_encode(MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_PX4, 0, 0, 4))

    def attitude(self, t_ms: int = 1, roll: float = 0.1) -> bytes:
        return self.c.encode(self.c.mav.attitude_encode(t_ms, roll, 0.0, 0.0, 0.0, 0.0, 0.0))

    def received(self) -> list[bytes]:
        out = []
        while True:
            try:
                data, _ = self.sock.recvfrom(65536)
            except BlockingIOError:
                return out
            out.append(data)

    def close(self) -> None:
        self.sock.close()


def _link(require: bool = True, signing: bool = True) -> PymavlinkLink:
    sg = SigningState(KEY, 0, require=require) if signing else None
    return PymavlinkLink("udpin://127.0.0.1:0", stream_rates={}, heartbeat_period_s=0.02, signing=sg)


async def _started(link: PymavlinkLink, autopilot: Peer, before=None) -> None:
    """Start ``link``; ``before(port)`` runs once the socket is open, then the autopilot's
    signed HEARTBEATs are sent until discovery."""
    task = asyncio.ensure_future(link.start(timeout_s=5.0))
    while not link.transport.is_open:
        await asyncio.sleep(0.005)
    to = link.transport.local_address
    if before is not None:
        await before(to)
    for _ in range(200):
        if task.done():
            break
        autopilot.send(to, autopilot.heartbeat())
        await asyncio.sleep(0.01)
    await task


async def _settle(s: float = 0.15) -> None:
    await asyncio.sleep(s)


def _run(scenario, *peers: Peer) -> None:
    """Run the async ``scenario``; the peers' sockets are closed whatever happens."""
    try:
        asyncio.run(scenario())
    finally:
        for p in peers:
            p.close()


def _valid_from(frames: list[bytes], sysid: int, compid: int) -> list[bytes]:
    """The frames (one per datagram) that are validly signed by ``KEY`` as sysid/compid."""
    rx = SigningState(KEY, 9, require=True)
    return [f for f in frames if f[5] == sysid and f[6] == compid and rx.check(f).name == "OK"]


def test_locks_to_the_first_validly_signed_sender_and_drops_everyone_else():
    autopilot, intruder = Peer(codec(1, 1, KEY)), Peer(codec(1, 1, KEY, link_id=7))
    unsigned = Peer(codec(1, 1))

    async def scenario():
        link = _link(require=True)
        samples: list = []
        link.add_sample_listener(lambda s, t: samples.append(s))

        async def before(to):
            # an unsigned sender talks first: it must not become the peer (nothing is sent to it)
            for _ in range(5):
                unsigned.send(to, unsigned.heartbeat())
            await _settle(0.1)
            assert link.transport.peer is None and not link.peer_locked
            assert link.transport.stats.tx_dropped > 0          # our heartbeats: nowhere to go

        try:
            await _started(link, autopilot, before)
            tr = link.transport
            assert link.peer_locked and tr.locked_peer == autopilot.addr and tr.peer == autopilot.addr
            n0 = link.stats["rx_foreign_dropped"]
            before_att = sum(isinstance(s, AttitudeSample) for s in samples)
            # frames signed with the right key (a second key holder, or fresh-looking replays) from
            # another address: dropped unread, counted, no sample
            for i in range(10):
                intruder.send(tr.local_address, intruder.attitude(100 + i, roll=1.0))
                unsigned.send(tr.local_address, unsigned.attitude(200 + i, roll=1.0))
            # the same message from the locked peer is accepted (control)
            autopilot.send(tr.local_address, autopilot.attitude(300, roll=0.2))
            await _settle()
            att = [s for s in samples if isinstance(s, AttitudeSample)][before_att:]
            assert [round(s.roll_rad, 3) for s in att] == [0.2]
            assert link.stats["rx_foreign_dropped"] - n0 == 20
            assert link.stats["signing_rx_signed_ok"] >= 2
            # replies go to the locked peer only, all signed
            got_ap = autopilot.received()
            assert got_ap and len(_valid_from(got_ap, 1, 191)) == len(got_ap)
            assert intruder.received() == [] and unsigned.received() == []
        finally:
            await link.close()

    _run(scenario, autopilot, intruder, unsigned)


@pytest.mark.parametrize("first", ["wrong_key", "own_identity", "bad_signature"])
def test_frames_that_prove_nothing_do_not_win_the_lock(first):
    """A frame signed with another key, a frame carrying our own sysid/compid (a reflected copy
    of what we sign is valid but authenticates no-one) and a tampered signature: sent first from
    another address, none of them locks the peer; the real autopilot then does."""
    autopilot = Peer(codec(1, 1, KEY))
    other = Peer({"wrong_key": codec(1, 1, OTHER_KEY), "own_identity": codec(1, 191, KEY),
                  "bad_signature": codec(1, 1, KEY, link_id=4)}[first])

    async def scenario():
        link = _link(require=True)

        async def before(to):
            for i in range(5):
                f = other.heartbeat() if first != "own_identity" else other.attitude(i)
                if first == "bad_signature":
                    f = f[:-1] + bytes((f[-1] ^ 0x55,))
                other.send(to, f)
            await _settle(0.1)
            assert not link.peer_locked and link.transport.peer is None
            assert other.received() == []

        try:
            await _started(link, autopilot, before)
            assert link.transport.locked_peer == autopilot.addr
            other.send(link.transport.local_address, other.heartbeat())
            await _settle()
            assert link.stats["rx_foreign_dropped"] == 1
            assert other.received() == []
        finally:
            await link.close()

    _run(scenario, autopilot, other)


def test_optional_signing_learns_the_first_sender_then_moves_to_the_signed_one():
    """``require=False`` (MAV_SIGN_CFG 0): unsigned input is accepted, so the first sender is the
    peer as without signing; the first validly signed sender then takes the peer for good."""
    autopilot, early = Peer(codec(1, 1, KEY)), Peer(codec(1, 1))

    async def scenario():
        link = _link(require=False)

        async def before(to):
            early.send(to, early.attitude())
            await _settle(0.1)
            assert link.transport.peer == early.addr and not link.peer_locked

        try:
            await _started(link, autopilot, before)
            assert link.transport.locked_peer == autopilot.addr
            early.received()                                   # what it got before the lock
            early.send(link.transport.local_address, early.heartbeat())
            await _settle()
            assert early.received() == [] and link.stats["rx_foreign_dropped"] == 1
            assert autopilot.received()
        finally:
            await link.close()

    _run(scenario, autopilot, early)


def test_without_signing_there_is_no_lock():
    """Nothing authenticates a sender without signing: the peer is the first sender and foreign
    datagrams are still delivered (the old behaviour, unchanged)."""
    autopilot, other = Peer(codec(1, 1)), Peer(codec(1, 1))

    async def scenario():
        link = _link(signing=False)
        samples: list = []
        link.add_sample_listener(lambda s, t: samples.append(s))
        try:
            await _started(link, autopilot)
            other.send(link.transport.local_address, other.attitude(5, roll=0.3))
            await _settle()
            assert not link.peer_locked and link.stats["rx_foreign_dropped"] == 0
            assert any(isinstance(s, AttitudeSample) and abs(s.roll_rad - 0.3) < 1e-6 for s in samples)
        finally:
            await link.close()

    _run(scenario, autopilot, other)


def test_transport_lock_is_one_shot_and_counts_foreign_datagrams():
    async def scenario():
        tr = make_transport("udpin://127.0.0.1:0")
        assert isinstance(tr, UdpTransport)
        got: list[tuple[bytes, object]] = []
        tr.set_receiver(lambda d: got.append((d, tr.last_rx_addr)))
        await tr.open()
        a, b = Peer(None), Peer(None)
        try:
            a.send(tr.local_address, b"a1")
            b.send(tr.local_address, b"b1")
            await _settle(0.05)
            assert got == [(b"a1", a.addr), (b"b1", b.addr)] and tr.last_rx_addr is None
            tr.lock_peer(b.addr)                                  # the peer moves to b
            assert tr.peer == b.addr
            tr.lock_peer(b.addr)                                  # idempotent
            with pytest.raises(LinkError):
                tr.lock_peer(a.addr)                              # never re-locked elsewhere
            t0 = time.monotonic()
            for i in range(100):
                a.send(tr.local_address, b"a%d" % i)
            b.send(tr.local_address, b"b2")
            await _settle(0.05)
            assert got[2:] == [(b"b2", b.addr)]
            assert tr.stats.rx_foreign_dropped == 100 and time.monotonic() - t0 < 5
            tr.write(b"reply")
            await _settle(0.05)
            assert b.received() == [b"reply"] and a.received() == []
        finally:
            await tr.close()
            a.close()
            b.close()

    asyncio.run(scenario())


def test_wall_clock_signing_streams_are_fresh():
    """The helpers above sign with the wall clock, as the link checks: a sanity check."""
    assert abs(wall_clock_ticks() - SigningState(KEY).timestamp) < 10 * 100_000


# ---------------------------------------------------------------------- bounded hand-over queue
def test_mavsdk_inbox_is_bounded_and_sheds_the_oldest_telemetry():
    """MAVSDK's threads hand every received message to the event loop through ``_inbox``; with the
    loop stalled it must not grow without bound: the oldest entries go, counted."""
    import threading

    from companion.link.mavsdk_link import INBOX_MAX, MavsdkLink

    link = MavsdkLink("udpin://127.0.0.1:14999")
    seen: list[int] = []
    item = lambda k: (seen.append, k)                         # noqa: E731
    threads = [threading.Thread(target=lambda base=b: [link._post(item(base + i)) for i in range(3000)])
               for b in (0, 10_000)]
    for t in threads:                                         # no loop yet: nothing drains
        t.start()
    for t in threads:
        t.join()
    assert len(link._inbox) == INBOX_MAX
    assert link.stats["inbox_dropped"] == 6000 - INBOX_MAX and link.stats["inbox_depth"] == INBOX_MAX
    link._drain()
    assert len(seen) == INBOX_MAX and len(link._inbox) == 0
    for base in (0, 10_000):                                  # each thread's newest survive, in order
        mine = [k for k in seen if base <= k < base + 3000]
        assert mine == sorted(mine) and (not mine or mine[-1] == base + 2999)
    with pytest.raises(ValueError):
        MavsdkLink("udpin://127.0.0.1:14999", inbox_max=0)
