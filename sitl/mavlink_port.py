"""One MAVLink link of the SITL autopilot: receive queue, parser, signing check and stream schedule.

Like one PX4 ``mavlink`` instance (src/modules/mavlink/mavlink_main.cpp in PX4-Autopilot): its own
parser, sequence counter, signing link id and stream rates (MAV_CMD_SET_MESSAGE_INTERVAL). Received
bytes wait out the simulated link latency; a datagram's partial frame at its end is discarded
instead of being joined to the next datagram. On an Onboard link the frames the autopilot sends wait
out the telemetry latency (``MavlinkEndpoint.telemetry_latency_us``) before they reach the receiver.

Streams are scheduled as ``MavlinkStream::update()`` (src/modules/mavlink/mavlink_stream.cpp) does:
a stream is due once ``dt > interval - 3/10 of the main-loop delay`` (1.5 ms on PX4 SITL's links:
450 us early); it sends only a topic sample newer than the one it sent last
(:data:`sitl.mavlink_telemetry.SOURCE_PERIOD_US`), else it waits for the next one; after a send
``_last_sent`` advances by one interval if ``dt < 1.5 interval`` (so the average rate holds), else
jumps to now. The first send takes the phase of the moment the stream was configured (PX4: of its
first send, one main-loop period later at most). A stream asked for faster than its topic
publishes gets the topic's rate, and the samples of a stream slower than its topic come on the
topic's grid (LOCAL_POSITION_NED at 30 Hz from a 125 Hz topic: 32/40 ms apart, median 32 ms, as
measured on PX4 main SIH).
"""

from __future__ import annotations

import collections
import heapq
import logging
from collections.abc import Callable
from operator import attrgetter
from typing import TYPE_CHECKING, Any, NamedTuple

from pymavlink.dialects.v20 import common as mavlink

from sitl.mavlink_telemetry import (COMPID, MAX_STREAM_RATE_HZ, NORMAL_RATES_HZ, ONBOARD_RATES_HZ,
                                    SOURCE_PERIOD_US, SYSID)
from sitl.mavwire import FrameDecoder, FrameEncoder, split_frames

if TYPE_CHECKING:
    from sitl.mavlink_endpoint import MavlinkEndpoint

__all__ = ["Port", "MAX_RX_CHUNKS"]

log = logging.getLogger("sitl.mavlink_endpoint")  # the endpoint's logger: one name for its records

_PARAMS_PER_STEP = 8  # PARAM_VALUEs sent per physics step while answering PARAM_REQUEST_LIST
MAX_RX_CHUNKS = 8192  # byte chunks queued per port before the oldest are dropped (a flood cannot grow memory)
_DECODER = FrameDecoder(mavlink)  # fast path for chunks of whole, valid frames (pymavlink's result)

_MSG_ID = attrgetter("msg_id")
_HEARTBEAT = mavlink.MAVLINK_MSG_ID_HEARTBEAT
#: MavlinkStream::update() sends this early: 3/10 of the main-loop delay (1500 us, MAVLINK_MIN_INTERVAL)
_EARLY_US = 450
_DISTANCE_SENSOR = mavlink.MAVLINK_MSG_ID_DISTANCE_SENSOR


class _Stream:
    __slots__ = ("msg_id", "interval_us", "due_us", "source_us", "last_sent_us", "last_sample")

    def __init__(self, msg_id: int, interval_us: int, due_us: int) -> None:
        self.msg_id = msg_id
        self.interval_us = interval_us
        self.due_us = due_us
        self.source_us = SOURCE_PERIOD_US.get(msg_id, 0)   # 0: no topic gating
        self.last_sent_us = -1                             # never sent
        self.last_sample = -1                              # index of the topic sample sent last


class _RxChunk(NamedTuple):
    """Bytes from the peer waiting for their delivery time."""

    due_s: float
    data: bytes
    source: Any


class Port:
    """One MAVLink link of the autopilot (like one PX4 ``mavlink`` instance).

    ``write(bytes)`` hands it bytes from the peer (delivered after the simulation's link latency);
    ``set_receiver(fn)`` registers the callable that gets every frame the autopilot emits on this
    link, one call per frame, as it is emitted.
    """

    def __init__(self, endpoint: MavlinkEndpoint, name: str, mode: str, link_id: int = 0) -> None:
        if mode not in ("onboard", "normal"):
            raise ValueError(f"port mode: expected 'onboard' or 'normal', got {mode!r}")
        self.name = name
        self.mode = mode
        self.link_id = link_id
        self.signing = None  # mavcommon.signing.SigningState when signing is on
        self.on_accepted_source: Callable[[Any], None] | None = None
        self._ep = endpoint
        self._rx = mavlink.MAVLink(None, srcSystem=SYSID, srcComponent=COMPID)
        self._rx.robust_parsing = True
        self._tx = mavlink.MAVLink(None, srcSystem=SYSID, srcComponent=COMPID)
        self._enc = FrameEncoder(SYSID, COMPID, mavlink)  # = msg.pack(self._tx), faster
        self._receiver: Callable[[bytes], None] | None = None
        self._queue: collections.deque[_RxChunk] = collections.deque()
        defaults = ONBOARD_RATES_HZ if mode == "onboard" else NORMAL_RATES_HZ
        self.default_rates_hz = dict(defaults)
        self._streams: dict[int, _Stream] = {}
        self._active: list[_Stream] = []
        # heap of (due_us, msg_id, stream) over _active: _emit visits only the streams that are due
        self._schedule: list[tuple[int, int, _Stream]] = []
        self._next_due_us = 0
        for mid, hz in defaults.items():
            self._configure(mid, hz, 0)
        self._param_queue: collections.deque[int] = collections.deque()
        self.peer: tuple[int, int] | None = None  # (sysid, compid) of the last HEARTBEAT seen
        self.stats = collections.Counter()
        # autopilot -> peer latency (us) of this link: the telemetry latency on Onboard links (the
        # companion's), none on Normal (GCS) ones; frames wait in _tx_delayed until they are due
        self.tx_latency_us = int(endpoint.telemetry_latency_us) if mode == "onboard" else 0
        self._tx_delayed: collections.deque[tuple[int, bytes]] = collections.deque()
        # PX4's Mavlink::_rate_mult: every stream but HEARTBEAT runs at interval / rate_mult; a
        # rate-limited front end (sitl.serial_link) lowers it when the streams exceed MAV_x_RATE
        self.rate_mult = 1.0

    # --- public API --------------------------------------------------------------------------
    def write(self, data: bytes, source: Any = None) -> None:
        """Bytes from the peer; ``source`` (e.g. a UDP address) is reported back through
        :attr:`on_accepted_source` once a frame in them has been accepted."""
        if not data:
            return
        q = self._queue
        if len(q) >= MAX_RX_CHUNKS:
            q.popleft()
            self.stats["rx_dropped_overflow"] += 1
        ep = self._ep
        due = ep.now_s() + ep.latency_s
        q.append(_RxChunk(due, bytes(data), source))
        if not ep.pending or due < ep.rx_due_s:  # (a lower bound if it is not the head: harmless)
            ep.rx_due_s = due
        ep.pending = True

    def set_receiver(self, fn: Callable[[bytes], None] | None) -> None:
        self._receiver = fn

    def stream_rate_hz(self, msg_id: int) -> float:
        st = self._streams.get(msg_id)
        return 0.0 if st is None or st.interval_us <= 0 else 1e6 / st.interval_us

    def stream_intervals_us(self) -> dict[int, int]:
        """msg id -> configured interval (us) of every active stream (before ``rate_mult``)."""
        return {st.msg_id: st.interval_us for st in self._active}

    # --- internals -----------------------------------------------------------------------------
    def _configure(self, msg_id: int, hz: float, now_us: int) -> None:
        if hz <= 0:
            self._streams.pop(msg_id, None)
        else:
            hz = min(hz, MAX_STREAM_RATE_HZ)
            self._streams[msg_id] = _Stream(msg_id, max(1, int(round(1e6 / hz))), now_us)
        self._active = sorted(self._streams.values(), key=_MSG_ID)
        self._rebuild_schedule()
        self._next_due_us = now_us

    def _rebuild_schedule(self) -> None:
        sched = [(st.due_us, st.msg_id, st) for st in self._active]
        heapq.heapify(sched)
        self._schedule = sched

    def send(self, msg) -> None:
        fn = self._receiver
        if fn is None:
            return
        tx = self._tx
        buf = self._enc.frame(msg, tx.seq, tx)
        tx.seq = (tx.seq + 1) & 0xFF
        if self.signing is not None:
            buf = self.signing.sign_frame(buf, msg.crc_extra)
        self._transmit(fn, buf)

    def send_args(self, cls: type, args: tuple) -> None:
        """``send(cls(*args))`` without building the message object (same bytes)."""
        fn = self._receiver
        if fn is None:
            return
        tx = self._tx
        buf = self._enc.frame_args(cls, args, tx.seq, tx)
        tx.seq = (tx.seq + 1) & 0xFF
        if self.signing is not None:
            buf = self.signing.sign_frame(buf, cls.crc_extra)
        self._transmit(fn, buf)

    def _transmit(self, fn: Callable[[bytes], None], buf: bytes) -> None:
        self.stats["tx"] += 1
        if self.tx_latency_us:
            self._tx_delayed.append((self._ep.ctx.t_us + self.tx_latency_us, buf))
            return
        try:
            fn(buf)
        except Exception:  # a broken receiver must not stop the autopilot
            self.stats["receiver_errors"] += 1
            log.exception("port %s: receiver raised", self.name)

    def _release(self, now_us: int) -> None:
        """Hand the delayed frames that are due at ``now_us`` to the receiver, oldest first."""
        q = self._tx_delayed
        while q and q[0][0] <= now_us:
            _, buf = q.popleft()
            fn = self._receiver
            if fn is None:
                self.stats["tx_delayed_dropped"] += 1
                continue
            try:
                fn(buf)
            except Exception:  # a broken receiver must not stop the autopilot
                self.stats["receiver_errors"] += 1
                log.exception("port %s: receiver raised", self.name)

    def _deliver(self, t_s: float) -> None:
        q = self._queue
        n = len(q)  # bytes written while we dispatch (a synchronous reply) wait for the next step
        while n and q[0].due_s <= t_s + 1e-9:
            n -= 1
            _, data, source = q.popleft()
            self.stats["rx_bytes"] += len(data)
            msgs = self._fast_parse(data)
            try:
                if msgs is None:
                    msgs = self._rx.parse_buffer(data)
            except Exception as exc:  # robust_parsing should prevent this; never let it through
                self.stats["rx_parse_errors"] += 1
                log.warning("port %s: parser error %s", self.name, exc)
                self._new_parser()
                continue
            if source is not None and self._rx.buf_len():
                # a datagram (source given) holds whole frames: a partial one at its end must not
                # swallow the next datagram (a forger could otherwise null every genuine frame)
                self.stats["rx_truncated_datagrams"] += 1
                self._new_parser()
            if msgs:
                accepted = False
                sg = self.signing
                for m in msgs:
                    if sg is not None and m.get_msgId() >= 0 and not self._signature_ok(sg, m):
                        continue
                    accepted = accepted or m.get_msgId() >= 0
                    self._ep.handle(self, m)
                if accepted and source is not None and self.on_accepted_source is not None:
                    self.on_accepted_source(source)

    def _fast_parse(self, data: bytes) -> list | None:
        """The messages of a chunk of whole, valid frames (as ``parse_buffer`` would return them),
        or None: the parser holds a partial frame, or the chunk has anything else in it."""
        if self._rx.buf_len():
            return None
        spans = split_frames(data)
        if spans is None:
            return None
        out = []
        dec = _DECODER.decode
        for start, flen in spans:
            try:
                m = dec(bytearray(data[start:start + flen]))
            except Exception:  # pymavlink reports it (BAD_DATA)
                return None
            if m is None:
                return None
            out.append(m)
        return out

    def _new_parser(self) -> None:
        self._rx = mavlink.MAVLink(None, srcSystem=SYSID, srcComponent=COMPID)
        self._rx.robust_parsing = True

    def _signature_ok(self, sg, m) -> bool:
        try:
            raw = m.get_msgbuf()
        except Exception:  # a message object without its frame: cannot be verified
            raw = b""
        if sg.accept(raw, m.get_msgId()):
            return True
        v = sg.last_reject[0].name.lower() if sg.last_reject else "unknown"
        self.stats["rx_sig_rejected"] += 1
        self.stats[f"rx_sig_{v}"] += 1
        self._ep.stats["rx_sig_rejected"] += 1
        return False

    def _emit(self, now_us: int) -> None:
        if now_us < self._next_due_us:
            return
        # the due streams, sent in message-id order (as a walk over _active would send them)
        sched = self._schedule
        heappop, heappush = heapq.heappop, heapq.heappush
        due = []
        while sched and sched[0][0] <= now_us:
            _, _, st = heappop(sched)
            due.append(st)
        if len(due) > 1:
            due.sort(key=_MSG_ID)
        ep = self._ep
        builders, arg_builders = ep._builders, ep._arg_builders
        for st in due:
            mid = st.msg_id
            period = st.source_us
            if period:
                k = now_us // period
                if k == st.last_sample:    # nothing new since the last send: the next sample
                    st.due_us = (k + 1) * period
                    heappush(sched, (st.due_us, mid, st))
                    continue
                st.last_sample = k
            if self._receiver is not None:
                ab = arg_builders.get(mid)
                if ab is not None:
                    cls, args = ab
                    self.send_args(cls, args())
                    if mid == _DISTANCE_SENSOR:  # the extra rangefinders' (issue 18), if any
                        for a in ep._extra_distance_sensor_args():
                            self.send_args(cls, a)
                else:
                    b = builders.get(mid)
                    msg = b() if b is not None else None
                    if msg is not None:
                        self.send(msg)
            iv = st.interval_us
            if self.rate_mult < 1.0 and mid != _HEARTBEAT:  # PX4 never slows its const-rate stream
                iv = int(iv / self.rate_mult)
            last = st.last_sent_us
            if last < 0:     # the first send: the stream's phase is when it was configured
                st.last_sent_us = min(st.due_us, now_us)
            else:
                st.last_sent_us = last + iv if now_us - last < 1.5 * iv else now_us
            st.due_us = max(st.last_sent_us + iv - (_EARLY_US if iv > _EARLY_US else 0), now_us + 1)
            heappush(sched, (st.due_us, mid, st))
        if self._schedule is not sched:  # streams reconfigured from inside a receiver
            self._rebuild_schedule()
            sched = self._schedule
        nxt = now_us + 10_000_000
        if sched and sched[0][0] < nxt:
            nxt = sched[0][0]
        self._next_due_us = nxt

    def _emit_params(self) -> None:
        pq = self._param_queue
        ep = self._ep
        for _ in range(min(_PARAMS_PER_STEP, len(pq))):
            self.send(ep.param_value_msg(ep.params.name_at(pq.popleft())))
