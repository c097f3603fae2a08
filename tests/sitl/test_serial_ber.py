"""A noisy serial link (BER 1e-5) loses only the frames it corrupts: the SITL's telemetry over a pty,
stepped in lockstep (sim time drives the UART), decoded by the companion's codec."""

from __future__ import annotations

import asyncio
import os

from mavcommon.codec import MavlinkCodec
from sitl.serial_link import SerialLink, parse_serial_spec
from sitl.sim import SimConfig, Simulation


def _run(ber: float, seconds: float):
    sim = Simulation(SimConfig(seed=1))
    spec = parse_serial_spec("pty:921600", ber=ber, seed=7)
    drain_s = [0.0]  # after the run: time for the frames still queued in the UART to go out
    link = SerialLink(spec, sim.ports["default"], clock=lambda: sim.t_s + drain_s[0])
    loop = asyncio.new_event_loop()
    codec = MavlinkCodec(255, 190)
    got = []
    try:
        dev = link.open(loop)
        fd = os.open(dev, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        try:
            while sim.t_s < seconds:
                sim.step()
                link.pump()
                try:
                    got += codec.decode(os.read(fd, 65536))
                except BlockingIOError:
                    pass
            sim.ports["default"].set_receiver(None)   # nothing new; let the queue run out
            drain_s[0] = 0.1
            link.pump()
            got += codec.decode(os.read(fd, 65536))
            assert link.tx.queued == 0
        finally:
            os.close(fd)
    finally:
        link.close()
        loop.close()
    return link.tx.stats, codec.stats, got


def test_ber_1e5_loses_exactly_the_corrupted_frames():
    tx, rx, got = _run(1e-5, 20.0)
    sent = tx["offered"] - tx.get("dropped", 0)
    lost = sent - len(got)
    assert tx.get("dropped", 0) == 0 and tx.get("unread_bytes", 0) == 0   # the line keeps up
    assert tx["corrupted"] >= 5                                             # ~4 Mbit at 1e-5
    assert lost == tx["corrupted"]              # every corrupted frame is lost, no clean one is
    assert rx.bad_frames >= tx["corrupted"] - rx.unknown_frames              # rejected by the CRC
    assert all(m.get_msgId() >= 0 for m in got)


def test_clean_line_delivers_every_frame_in_order():
    tx, rx, got = _run(0.0, 2.0)
    assert len(got) == tx["offered"] and rx.bad_frames == 0
    seqs = [m.get_seq() for m in got]
    assert all((b - a) % 256 == 1 for a, b in zip(seqs, seqs[1:]))
