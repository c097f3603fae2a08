"""The SITL's Onboard link on a serial device, paced like PX4's mavlink instance on a UART.

``sitl --serial PATH[:BAUD]`` opens a tty (raw, 8N1); ``--serial pty[:BAUD]`` creates a pty pair,
serves the master end and prints the companion's end (``serial: /dev/pts/N``). A pty moves bytes as
fast as both ends read, so the line itself is modelled here, per direction (:class:`UartLine`):

- bytes leave at the baud rate, 10 bits per byte (8N1);
- PX4 -> companion: a frame that does not fit the TX buffer is dropped whole and counted, as
  ``Mavlink::send_start()`` does (src/modules/mavlink/mavlink_main.cpp, PX4-Autopilot main
  @002d0ab4); PX4's send budget ``MAV_x_RATE`` (0: baud / 20, ``Mavlink::task_main``) slows the
  streams through :attr:`sitl.mavlink_port.Port.rate_mult` as ``Mavlink::update_rate_mult()``
  does: ``(MAV_x_RATE - HEARTBEAT bytes/s) / other streams' bytes/s``, clamped to [0.05, 1], at 10 Hz;
- bytes the other end does not take (nobody has the pty open, or its reader is starved and the
  pty buffer is full) are lost, as on a wire, and counted (``tx.unread_bytes``);
- companion -> PX4: the companion's bytes also leave at the baud rate: the SITL stops reading the
  device while :data:`RX_BUFFER_BYTES` wait, so its writes back up as behind a real UART;
- a bit error rate flips random bits in both directions; each corrupted frame (or received chunk)
  is counted, so a test can compare it with the frames the receiver's CRC rejected.

Frame sizes for the stream budget are the worst-case ones of :func:`mavcommon.frames.frame_bytes`.
"""

from __future__ import annotations

import collections
import logging
import math
import os
import random
import termios
import time
import tty
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from mavcommon.frames import frame_bytes, line_bytes_s

__all__ = ["SerialSpec", "parse_serial_spec", "UartLine", "SerialLink", "rate_mult",
           "DEFAULT_BAUD", "DEFAULT_TX_BUFFER_BYTES"]

log = logging.getLogger(__name__)

DEFAULT_BAUD = 921600             # SER_TEL2_BAUD default
DEFAULT_TX_BUFFER_BYTES = 3000    # UART TX buffer (assumed; NuttX boards set 1-3 kB per serial port)
RX_BUFFER_BYTES = 4096           # the companion's side: Linux serial drivers buffer a page of TX
_HEARTBEAT = 0
_RATE_UPDATE_S = 0.1              # update_rate_mult() recomputes the stream bytes/s at 10 Hz
_MAX_CREDIT_S = 0.01              # an idle line does not save up more than this much wire time


@dataclass(frozen=True, slots=True)
class SerialSpec:
    path: str                     # device, or "pty" to create a pty pair
    baud: int = DEFAULT_BAUD
    mav_rate_bytes_s: float = 0.0  # PX4 MAV_x_RATE; 0: baud / 20
    ber: float = 0.0              # bit error rate, both directions
    tx_buffer_bytes: int = DEFAULT_TX_BUFFER_BYTES
    seed: int = 0

    @property
    def datarate_bytes_s(self) -> float:
        """PX4's send budget on this port (``_datarate``)."""
        return self.mav_rate_bytes_s if self.mav_rate_bytes_s > 0 else self.baud / 20.0


def parse_serial_spec(text: str, **kw: Any) -> SerialSpec:
    """``PATH[:BAUD]`` or ``pty[:BAUD]`` -> SerialSpec (ValueError names the problem)."""
    path, sep, baud = text.rpartition(":")
    if not sep or not baud.isdigit():
        path, baud = text, str(DEFAULT_BAUD)
    if not path:
        raise ValueError(f"--serial: expected PATH[:BAUD] or pty[:BAUD], got {text!r}")
    b = int(baud)
    if not 1200 <= b <= 20_000_000:
        raise ValueError(f"--serial: baud {b} out of range [1200, 20000000]")
    return SerialSpec(path, b, **kw)


def rate_mult(intervals_us: dict[int, int], datarate_bytes_s: float) -> float:
    """PX4's ``_rate_mult`` for streams ``msg id -> interval`` on a link of ``datarate`` bytes/s."""
    const = sum(frame_bytes(m) * 1e6 / iv for m, iv in intervals_us.items() if m == _HEARTBEAT and iv > 0)
    rate = sum(frame_bytes(m) * 1e6 / iv for m, iv in intervals_us.items() if m != _HEARTBEAT and iv > 0)
    if rate <= 0:
        return 1.0
    return min(1.0, max(0.05, (datarate_bytes_s - const) / rate))


class UartLine:
    """One direction of a UART: a byte queue drained at ``baud / 10`` bytes/s, with bit errors.

    ``offer(data, whole=True)`` queues a frame (dropped whole if the buffer cannot take it) or, with
    ``whole=False``, received bytes (what does not fit is lost). ``take(now_s)`` returns the bytes
    whose wire time has passed. Bit errors are drawn as gaps between errors (geometric), so the
    cost does not grow with the byte count.
    """

    def __init__(self, baud: int, buffer_bytes: int, ber: float = 0.0, seed: int = 0) -> None:
        self.bytes_s = line_bytes_s(baud)
        self.capacity = int(buffer_bytes)
        self.ber = float(ber)
        self._rng = random.Random(seed)
        self._queue: collections.deque[bytes] = collections.deque()
        self._queued = 0
        self._credit = 0.0
        self._t_last: float | None = None
        self._bits_to_error = self._next_gap()
        self.stats = collections.Counter()

    def _next_gap(self) -> float:
        if self.ber <= 0:
            return math.inf
        return math.floor(math.log(1.0 - self._rng.random()) / math.log1p(-self.ber))

    def _corrupt(self, data: bytes) -> bytes:
        nbits = 8 * len(data)
        if self._bits_to_error >= nbits:
            self._bits_to_error -= nbits
            return data
        buf = bytearray(data)
        pos = self._bits_to_error
        while pos < nbits:
            buf[int(pos) // 8] ^= 1 << (int(pos) % 8)
            self.stats["bits_flipped"] += 1
            pos += 1 + self._next_gap()
        self._bits_to_error = pos - nbits
        self.stats["corrupted"] += 1
        return bytes(buf)

    @property
    def queued(self) -> int:
        return self._queued

    def offer(self, data: bytes, whole: bool = True) -> bool:
        free = self.capacity - self._queued
        if len(data) > free:
            if whole or free <= 0:
                self.stats["dropped" if whole else "overrun_bytes"] += 1 if whole else len(data)
                return False
            self.stats["overrun_bytes"] += len(data) - free
            data = data[:free]
        self._queue.append(self._corrupt(data))
        self._queued += len(data)
        self.stats["offered"] += 1
        return True

    def take(self, now_s: float) -> bytes:
        if self._t_last is None:
            self._t_last = now_s
        self._credit = min(self._credit + (now_s - self._t_last) * self.bytes_s,
                           max(1.0, _MAX_CREDIT_S * self.bytes_s))
        self._t_last = now_s
        n = min(int(self._credit), self._queued)
        if n <= 0:
            return b""
        out = bytearray()
        q = self._queue
        while len(out) < n:
            chunk = q[0]
            need = n - len(out)
            if len(chunk) <= need:
                out += q.popleft()
            else:
                out += chunk[:need]
                q[0] = chunk[need:]
        self._queued -= n
        self._credit -= n
        self.stats["bytes"] += n
        return bytes(out)


def _open_device(spec: SerialSpec) -> tuple[int, int | None, str]:
    """(fd we serve, fd we hold open or None, the companion's device path)."""
    if spec.path == "pty":
        master, slave = os.openpty()
        tty.setraw(slave)
        # we keep the slave open: reading the master of a pty nobody holds gives EIO on Linux
        os.set_blocking(master, False)
        return master, slave, os.ttyname(slave)
    fd = os.open(spec.path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
    try:
        tty.setraw(fd)
        attrs = termios.tcgetattr(fd)
        speed = getattr(termios, f"B{spec.baud}", None)
        if speed is not None:
            attrs[4] = attrs[5] = speed
            termios.tcsetattr(fd, termios.TCSANOW, attrs)
    except termios.error as exc:
        os.close(fd)
        raise OSError(f"{spec.path}: not a serial device: {exc}") from exc
    return fd, None, spec.path


class SerialLink:
    """Serve one :class:`sitl.mavlink_port.Port` on a serial device through two :class:`UartLine`.

    ``open(loop)`` opens the device and starts reading; :meth:`pump` (called after every batch of
    physics steps) moves the bytes whose wire time has passed and updates the port's rate
    multiplier; ``close()`` releases everything.
    """

    def __init__(self, spec: SerialSpec, port, clock: Callable[[], float] = time.monotonic) -> None:
        self.spec = spec
        self.port = port
        self.clock = clock
        self.tx = UartLine(spec.baud, spec.tx_buffer_bytes, spec.ber, seed=spec.seed * 2 + 1)
        self.rx = UartLine(spec.baud, RX_BUFFER_BYTES, spec.ber, seed=spec.seed * 2 + 2)
        self.fd: int | None = None
        self._hold: int | None = None
        self.device = ""
        self._loop = None
        self._next_rate_update = 0.0
        self._reading = False
        self.write_errors = 0

    def open(self, loop) -> str:
        self.fd, self._hold, self.device = _open_device(self.spec)
        self._loop = loop
        self._set_reading(True)
        self.port.set_receiver(self._on_frame)
        log.info("link default: serial %s at %d baud (PX4 send budget %.0f B/s, BER %g)", self.device,
                 self.spec.baud, self.spec.datarate_bytes_s, self.spec.ber)
        return self.device

    def _set_reading(self, on: bool) -> None:
        if on != self._reading and self._loop is not None and self.fd is not None:
            if on:
                self._loop.add_reader(self.fd, self._on_readable)
            else:
                self._loop.remove_reader(self.fd)
            self._reading = on

    def _on_frame(self, frame: bytes) -> None:
        self.tx.offer(frame, whole=True)

    def _on_readable(self) -> None:
        free = self.rx.capacity - self.rx.queued
        if free <= 0:
            self._set_reading(False)   # back-pressure: resumed by pump() once the line drained
            return
        try:
            data = os.read(self.fd, free)
        except BlockingIOError:
            return
        except OSError as exc:  # EIO: the other end of a device went away
            self.rx.stats["read_errors"] += 1
            log.debug("serial read: %s", exc)
            return
        if data:
            self.rx.offer(data, whole=False)

    def pump(self) -> None:
        now = self.clock()
        if now >= self._next_rate_update:
            self._next_rate_update = now + _RATE_UPDATE_S
            self.port.rate_mult = rate_mult(self.port.stream_intervals_us(), self.spec.datarate_bytes_s)
        data = self.rx.take(now)
        if data:
            self.port.write(data, None)   # a byte stream: frames may span reads
        if not self._reading and self.rx.queued < self.rx.capacity:
            self._set_reading(True)
        out = self.tx.take(now)
        if out and self.fd is not None:
            try:
                n = os.write(self.fd, out)
            except BlockingIOError:
                n = 0
            except OSError:
                self.write_errors += 1
                n = 0
            if n < len(out):
                self.tx.stats["unread_bytes"] += len(out) - n

    def stats(self) -> dict[str, Any]:
        return {"device": self.device, "baud": self.spec.baud,
                "datarate_bytes_s": self.spec.datarate_bytes_s, "ber": self.spec.ber,
                "rate_mult": round(self.port.rate_mult, 4),
                "tx": dict(self.tx.stats), "rx": dict(self.rx.stats), "write_errors": self.write_errors}

    def close(self) -> None:
        self._set_reading(False)
        self.port.set_receiver(None)
        for fd in (self.fd, self._hold):
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self.fd = self._hold = None
