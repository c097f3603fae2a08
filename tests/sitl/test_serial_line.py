"""The SITL's UART model (sitl.serial_link): pacing, TX-buffer drops, bit errors, PX4's rate multiplier."""

from __future__ import annotations

import pytest

from sitl.serial_link import UartLine, parse_serial_spec, rate_mult


def test_bytes_leave_at_a_tenth_of_the_baud_rate():
    line = UartLine(115200, 100_000)
    for _ in range(100):
        assert line.offer(bytes(40))
    line.take(0.0)
    sent = sum(len(line.take(0.001 * k)) for k in range(1, 201))
    assert sent == pytest.approx(11520 * 0.2, abs=2)


def test_a_frame_that_does_not_fit_the_tx_buffer_is_dropped_whole():
    line = UartLine(57600, 100)
    assert line.offer(bytes(60)) and not line.offer(bytes(60))
    assert line.stats["dropped"] == 1 and line.queued == 60


def test_received_bytes_beyond_the_buffer_are_an_overrun():
    line = UartLine(57600, 100)
    assert line.offer(bytes(150), whole=False)
    assert line.queued == 100 and line.stats["overrun_bytes"] == 50


def test_bit_errors_hit_about_ber_times_the_bits_and_count_frames():
    line = UartLine(10**10, 10**9, ber=1e-4, seed=3)  # fast enough to drain in one take()
    frames = [bytes(range(40))] * 20000
    for f in frames:
        line.offer(f)
    line.take(0.0)
    out = line.take(1.0)
    assert len(out) == 40 * len(frames)
    flipped = sum(bin(a ^ b).count("1") for a, b in zip(out, b"".join(frames)))
    assert flipped == line.stats["bits_flipped"]
    assert flipped == pytest.approx(1e-4 * 8 * len(out), rel=0.1)
    assert line.stats["corrupted"] <= flipped
    bad = sum(1 for i in range(len(frames)) if out[40 * i:40 * i + 40] != frames[i])
    assert bad == line.stats["corrupted"]


def test_rate_mult_is_pxs_bandwidth_mult():
    # ATTITUDE 40 B at 250 Hz = 10000 B/s, HEARTBEAT 21 B/s (never scaled)
    assert rate_mult({30: 4000, 0: 1_000_000}, 46080) == 1.0
    assert rate_mult({30: 4000, 0: 1_000_000}, 2880) == pytest.approx((2880 - 21) / 10000)
    assert rate_mult({30: 4000}, 100) == 0.05


def test_serial_spec_parsing():
    assert parse_serial_spec("pty").baud == 921600
    s = parse_serial_spec("/dev/ttyUSB0:57600", ber=1e-5)
    assert (s.path, s.baud, s.ber, s.datarate_bytes_s) == ("/dev/ttyUSB0", 57600, 1e-5, 2880.0)
    with pytest.raises(ValueError):
        parse_serial_spec("pty:12")
