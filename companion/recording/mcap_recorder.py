"""Foxglove-viewable MCAP recorder, kept off the control path.

:class:`McapRecorder` implements :class:`companion.recording.base.Recorder`. The calls the control
loop makes (:meth:`~McapRecorder.log`, :meth:`~McapRecorder.log_mavlink`) only append a tuple to a
bounded deque — no encoding, no I/O, no lock, never blocking; when the deque is full the message is
dropped and counted. A background thread does the JSON encoding and the MCAP writing, finishes a
chunk and flushes the file every ``flush_interval_s``, and works in short slices with a sleep
between them so that it never holds the GIL for long while the control loop wants it.

File layout
-----------
- Header, then metadata ``run`` (package versions, git revision, start wall time, whatever the
  caller passes in ``run_metadata``: seed, slope, vehicle, ...), then the metadata and attachments
  the application adds (``config_json``, params files) — all at the start of the data section so
  they survive a crash.
- One channel per topic, message encoding ``json``, one ``jsonschema`` schema per topic, built
  from the first message's fields (:mod:`companion.recording.schemas`). Later messages may add
  fields (kept; JSON Schema allows extra properties). A field whose JSON type differs from the
  schema's is written as ``null`` and counted in :attr:`RecorderStats.type_changes`.
- Non-finite floats are written as ``null``, with ``_nonfinite`` saying where ``±inf`` was
  (:mod:`companion.recording.jsonenc`, which also restores them for the reader).
- ``/link/in/<MSG>``, ``/link/out/<MSG>``: decoded MAVLink fields (arrays as lists, bytes as hex)
  plus ``raw_hex`` of the frame.
- ``/log``: ``foxglove.Log`` (see :mod:`companion.recording.log_handler`); ``/pose``:
  ``foxglove.PoseInFrame`` in frame ``ned`` derived from each ``/estimate``; ``/tf``: one static
  ``foxglove.FrameTransform`` ``world`` (z up, ENU) ← ``ned`` so Foxglove's 3D panel shows the
  pose upright.
- ``/recorder/stats`` at every flush: messages written, dropped, queue depth, type changes.
- ``log_time`` = ``publish_time`` = the ``t_ns`` the application gives (its clock). ``sequence`` is
  one counter over the whole file in write order (= the order of the ``log`` calls), so a reader can
  restore the exact call order even among messages with equal ``log_time``.

Crash safety: a chunk is finished and flushed every ``flush_interval_s`` (and whenever it exceeds
``chunk_size`` uncompressed bytes), so after ``kill -9`` everything older than about
``flush_interval_s`` + one poll interval is readable with
:func:`companion.recording.log_reader.read_log`.
"""

from __future__ import annotations

import atexit
import collections
import dataclasses
import json
import logging
import math
import os
import threading
import time
from pathlib import Path
from typing import Any

from mcap.writer import CompressionType, Writer

from companion.recording.errors import RecordingError
from companion.recording.jsonenc import dumps, dumps_fast, dumps_marking_nonfinite, kind
from companion.recording.mcap_write import NoFile, NoFileWriter, PackedRecords, pack_chunk_indexes
from companion.recording.provenance import collect_run_metadata
from companion.recording.schemas import log_message, pose_message, static_tf, topic_schema

log = logging.getLogger(__name__)

__all__ = ["McapRecorder", "RecorderStats", "RecordingError"]


@dataclasses.dataclass(slots=True)
class RecorderStats:
    """Counters of one recorder; read them with :attr:`McapRecorder.stats` (a copy)."""

    queued: int = 0                 # items taken by log()/log_mavlink()/metadata()/attach()
    written: int = 0                # messages written to the file (incl. derived /pose, /tf, stats)
    dropped: int = 0                # log()/log_mavlink() calls dropped because the queue was full
    dropped_after_close: int = 0
    queue_high_water: int = 0
    type_changes: collections.Counter = dataclasses.field(default_factory=collections.Counter)
    extra_fields: int = 0           # fields first seen after a topic's schema was registered
    negative_times: int = 0         # t_ns < 0, written with log_time 0
    encode_errors: int = 0          # messages that could not be encoded at all (skipped)
    flushes: int = 0
    channels: int = 0

    def as_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["type_changes"] = dict(self.type_changes)
        return d


_MSG, _MAV, _META, _ATT = 0, 1, 2, 3


class _Channel:
    __slots__ = ("id", "topic", "kinds", "ok_sigs", "live")

    def __init__(self, cid: int, topic: str, kinds: dict[str, str | None]) -> None:
        self.id = cid
        self.topic = topic
        self.kinds = kinds              # field -> JSON kind declared in the schema (None: open)
        self.ok_sigs: set[tuple] = set()
        self.live: Any = None           # the live view's channel (FoxgloveLive.channel), if any


class McapRecorder:
    """Record the application's topics to a Foxglove-viewable MCAP file, off the control path.

    Parameters
    ----------
    path : str or Path or None
        Output file (created or truncated). None: no file (only the ``live`` view is fed).
    chunk_size : int
        Uncompressed bytes after which a chunk is finished (256 KiB: at most that much in memory).
    flush_interval_s : float
        The open chunk is finished and the file flushed this often: the data lost on ``kill -9``.
    queue_max : int
        Bound of the hand-off queue (messages). When full, ``log`` drops and counts.
    compression : {"zstd", "lz4", "none"}
    run_metadata : dict, optional
        Extra entries of the ``run`` metadata record (seed, slope, vehicle, ...).
    pose_from_estimate : bool
        Derive ``/pose`` (foxglove.PoseInFrame) and one static ``/tf`` from ``/estimate``.
    fsync : bool
        Also ``os.fsync`` at every flush (power-loss safety; SIGKILL does not need it).
    wake_topic : str or None
        Logging this topic wakes the writer at once (default ``/loop/timing``, the last message of
        every control tick), so the encoding runs in the idle time right after a tick instead of
        overlapping the next deadline. None: the writer only polls every ``poll_interval_s``.
    live : FoxgloveLive, optional
        A running live view (:mod:`companion.recording.foxglove_live`): every channel and message
        written to the file also goes to it, from the writer thread (the same JSON bytes, the same
        log_time). The recorder unadvertises its channels on close; the caller stops the server.
    block_when_full : bool
        For lockstep / offline runs only (simulated time, nothing real waits): when the queue is
        full, ``log`` waits (up to ``block_timeout_s``) until the writer has drained it to half
        instead of dropping, so the log is complete and the replay bit-identical. Never use it in
        a real flight: there the default drop-and-count keeps the control loop unblocked.
    threaded : bool
        Encode and write in a writer thread (default; what a real flight needs). False, for
        lockstep / offline runs only: no thread, the caller's ``log`` encodes each batch of
        ``inline_batch`` messages itself (nothing then waits on the wall clock, and a writer
        thread only costs GIL hand-overs: a lockstep demo took 2.4x as long with it). The file is
        the same; a writer error still never reaches the caller (logged, logging stops).

    Raises
    ------
    RecordingError
        The file cannot be created.
    """

    #: seconds between the writer thread's checks of the queue
    poll_interval_s = 0.02
    #: the writer works at most this long before sleeping ``yield_s`` (GIL hand-back to the loop)
    slice_s = 0.0001
    yield_s = 0.0002
    #: above this backlog the writer stops yielding (the producer is outrunning it)
    greedy_backlog = 2000
    #: longest a ``block_when_full`` log() call waits before it drops after all
    block_timeout_s = 10.0
    #: ``threaded=False``: queued messages encoded per inline batch
    inline_batch = 512

    def __init__(self, path: str | os.PathLike[str], *, chunk_size: int = 256 * 1024,
                 flush_interval_s: float = 1.0, queue_max: int = 100_000,
                 compression: str = "zstd", run_metadata: dict[str, Any] | None = None,
                 pose_from_estimate: bool = True, fsync: bool = False,
                 wake_topic: str | None = "/loop/timing", block_when_full: bool = False,
                 live: Any = None, threaded: bool = True) -> None:
        if chunk_size <= 0:
            raise ValueError(f"chunk_size must be > 0, got {chunk_size}")
        if not (flush_interval_s > 0 and math.isfinite(flush_interval_s)):
            raise ValueError(f"flush_interval_s must be a finite value > 0, got {flush_interval_s}")
        if queue_max <= 0:
            raise ValueError(f"queue_max must be > 0, got {queue_max}")
        comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
                "none": CompressionType.NONE}.get(compression)
        if comp is None:
            raise ValueError(f"compression = {compression!r}: expected 'zstd', 'lz4' or 'none'")
        self.path = Path(path) if path is not None else None
        self._live = live
        self._live_tf: tuple[Any, bytes] | None = None   # re-sent every flush for late live clients
        self.flush_interval_s = float(flush_interval_s)
        self.queue_max = int(queue_max)
        self._pose = pose_from_estimate
        self._fsync = fsync
        self._block = block_when_full
        self._wake_topic = wake_topic
        self._stats = RecorderStats()
        self._q: collections.deque = collections.deque()
        self._closed = False                # no more input (close() called, or the writer died)
        self._close_started = False
        self._close_lock = threading.Lock()
        self._stop = threading.Event()
        self._wake = threading.Event()      # set by close() and by a blocked log() call
        self._failed: BaseException | None = None
        self.last_t_ns = 0              # newest t_ns seen by log(); McapLogHandler's default clock
        self._channels: dict[str, _Channel] = {}
        self._packed = PackedRecords()
        self._next_flush = math.inf
        self._seq = 0
        self._tf_sent = False
        from companion import __version__
        if self.path is None:
            if live is None:
                raise ValueError("McapRecorder needs a path or a live view")
            self._file: Any = NoFile()
            self._fsync = False
            self._writer: Any = NoFileWriter()
        else:
            try:
                self._file = open(self.path, "wb")
            except OSError as exc:
                raise RecordingError(f"cannot create log file {self.path}: {exc.strerror or exc}") from exc
            self._writer = Writer(self._file, chunk_size=chunk_size, compression=comp)
        self._writer.start(profile="", library=f"slope-lander/{__version__} mcap-python")
        self._writer.add_metadata("run", collect_run_metadata(run_metadata))
        self._file.flush()
        self._thread: threading.Thread | None = None
        self._pump_lock = threading.Lock()
        if threaded:
            self._thread = threading.Thread(target=self._run, name="mcap-recorder", daemon=True)
            self._thread.start()
        else:
            self._next_flush = time.monotonic() + self.flush_interval_s
            self.log = self._log_inline                # type: ignore[method-assign]
            self.log_mavlink = self._log_mavlink_inline  # type: ignore[method-assign]
        atexit.register(self.close)

    # ----------------------------------------------------------- control path (cheap, never blocks)
    def log(self, topic: str, t_ns: int, fields: dict[str, Any]) -> None:
        """Queue one message (a shallow copy of ``fields``); drops and counts when the queue is full."""
        q = self._q
        if (len(q) >= self.queue_max or self._closed) and not self._make_room():
            return
        self.last_t_ns = t_ns
        q.append((_MSG, topic, t_ns, fields.copy(), None))
        if topic == self._wake_topic:
            self._wake.set()

    def log_mavlink(self, direction: str, msg_name: str, fields: dict[str, Any], raw: bytes,
                    t_ns: int) -> None:
        """Queue one MAVLink message for ``/link/<direction>/<msg_name>``."""
        q = self._q
        if (len(q) >= self.queue_max or self._closed) and not self._make_room():
            return
        self.last_t_ns = t_ns
        q.append((_MAV, f"/link/{direction}/{msg_name}", t_ns, dict(fields), raw))

    def _log_inline(self, topic: str, t_ns: int, fields: dict[str, Any]) -> None:
        McapRecorder.log(self, topic, t_ns, fields)
        if len(self._q) >= self.inline_batch:
            self._pump()

    def _log_mavlink_inline(self, direction: str, msg_name: str, fields: dict[str, Any], raw: bytes,
                            t_ns: int) -> None:
        McapRecorder.log_mavlink(self, direction, msg_name, fields, raw, t_ns)
        if len(self._q) >= self.inline_batch:
            self._pump()

    def _pump(self, final: bool = False) -> None:
        """``threaded=False``: encode what is queued now, on the caller's thread (one at a time:
        a log line from another thread while a batch is written just queues). Never raises."""
        if not self._pump_lock.acquire(blocking=final):
            return
        try:
            if self._failed is None:
                self._drain(yielding=False)
                if final:
                    self._finish()
                else:
                    self._maybe_flush()
        except BaseException as exc:  # noqa: BLE001 (a failing log must not stop the run)
            self._writer_failed(exc)
        finally:
            self._pump_lock.release()

    def _make_room(self) -> bool:
        """Slow path of a full queue (or a closed recorder): True if the message may be queued."""
        if self._closed:
            self._stats.dropped_after_close += 1
            return False
        if self._thread is None:              # inline: make the room now
            self._pump()
            return self._failed is None
        if self._block and threading.current_thread() is not self._thread:
            deadline = time.monotonic() + self.block_timeout_s
            low = self.queue_max // 2
            while len(self._q) > low and not self._closed and self._failed is None:
                if time.monotonic() > deadline:
                    break
                self._wake.set()
                time.sleep(0.001)
            else:
                if not self._closed:
                    return True
        self._stats.dropped += 1
        return False

    # ----------------------------------------------------------- metadata / attachments (never dropped)
    def metadata(self, name: str, values: dict[str, str]) -> None:
        """Queue a metadata record (values are str()-ed). Never dropped."""
        if self._closed:
            log.warning("metadata %r after close: ignored", name)
            return
        vals = {str(k): (v if isinstance(v, str) else str(v)) for k, v in values.items()}
        self._q.append((_META, name, 0, vals, None))

    def attach(self, name: str, media_type: str, data: bytes) -> None:
        """Queue an attachment (log_time = the newest t_ns seen). Never dropped."""
        if self._closed:
            log.warning("attachment %r after close: ignored", name)
            return
        self._q.append((_ATT, name, self.last_t_ns, bytes(data), media_type))

    # ----------------------------------------------------------- lifecycle
    @property
    def stats(self) -> RecorderStats:
        s = dataclasses.replace(self._stats)
        s.type_changes = collections.Counter(self._stats.type_changes)
        return s

    @property
    def closed(self) -> bool:
        return self._closed

    def __enter__(self) -> McapRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self, timeout_s: float = 60.0) -> None:
        """Drain the queue, finish the file (summary + footer), close it. Idempotent."""
        with self._close_lock:
            if self._close_started:
                return
            self._close_started = True
            self._closed = True
        atexit.unregister(self.close)
        self._stop.set()
        self._wake.set()
        if self._thread is None:
            self._pump(final=True)
        else:
            self._thread.join(timeout_s)
        if self._thread is not None and self._thread.is_alive():
            log.error("mcap recorder: writer did not finish within %.0f s; %s left unfinished",
                      timeout_s, self.path)
            return
        if self._failed is not None:
            log.error("mcap recorder: writer failed (%s); %s is incomplete", self._failed, self.path)
        try:
            self._file.close()
        except OSError as exc:
            log.error("mcap recorder: closing %s: %s", self.path, exc)

    # ----------------------------------------------------------- writer thread
    def _run(self) -> None:
        w = self._writer
        try:
            self._next_flush = time.monotonic() + self.flush_interval_s
            while True:
                self._wake.wait(self.poll_interval_s)
                self._wake.clear()
                stopping = self._stop.is_set()
                self._drain(yielding=not stopping)
                if not stopping:
                    self._maybe_flush()
                if stopping:
                    self._drain(yielding=False)
                    self._finish()
                    return
        except BaseException as exc:  # noqa: BLE001 (a dead writer must not kill the flight)
            self._writer_failed(exc)

    def _finish(self) -> None:
        """Summary and footer, after the last message (the queue is drained)."""
        w = self._writer
        self._write_stats()
        w.add_metadata("recorder_stats", {k: json.dumps(v) for k, v in self._stats.as_dict().items()})
        w.finish()
        self._file.flush()
        if self._fsync:
            os.fsync(self._file.fileno())
        self._close_live()

    def _writer_failed(self, exc: BaseException) -> None:
        self._failed = exc
        log.exception("mcap recorder: writer failed; logging stops", exc_info=exc)
        self._closed = True
        self._q.clear()
        self._close_live()

    def _close_live(self) -> None:
        if self._live is not None:
            try:
                self._live.close_channels()
            except Exception:  # noqa: BLE001
                pass

    def _flush(self) -> None:
        self._write_stats()
        if self._live_tf is not None:        # the static transform, again for clients that joined later
            ch, data = self._live_tf
            self._live.log(ch.live, data, self.last_t_ns)
        self._writer.flush()
        if self._fsync:
            os.fsync(self._file.fileno())
        self._stats.flushes += 1
        pack_chunk_indexes(self._writer, self._packed)

    def _maybe_flush(self) -> None:
        now = time.monotonic()
        if now >= self._next_flush:
            self._flush()
            self._next_flush = now + self.flush_interval_s

    def _drain(self, yielding: bool) -> None:
        q = self._q
        pop = q.popleft
        write = self._write_item
        st = self._stats
        clock = time.perf_counter
        depth = len(q)
        if depth > st.queue_high_water:
            st.queue_high_water = depth
        end = clock() + self.slice_s
        while q:
            item = pop()
            try:
                write(item)
            except OSError:
                raise
            except Exception as exc:  # noqa: BLE001 (one bad message must not stop the log)
                st.encode_errors += 1
                if st.encode_errors <= 5:
                    log.warning("mcap recorder: skipped a %s message: %s: %s", item[1],
                                type(exc).__name__, exc)
            if yielding and clock() > end:
                if len(q) < self.greedy_backlog:
                    time.sleep(self.yield_s)
                # a queue that never empties (lockstep, a backlog) must not hold off the
                # flush (crash safety) and the chunk-index packing (memory)
                self._maybe_flush()
                end = clock() + self.slice_s

    def _write_item(self, item: tuple) -> None:
        code, name, t_ns, fields, extra = item
        st = self._stats
        st.queued += 1
        if code == _MSG:
            if name == "/log":
                self._write_log(t_ns, fields)
                return
            self._write_message(name, t_ns, fields)
            if name == "/estimate" and self._pose:
                self._write_pose(t_ns, fields)
        elif code == _MAV:
            fields["raw_hex"] = bytes(extra).hex() if extra else ""
            self._write_message(name, t_ns, fields)
        elif code == _META:
            self._writer.add_metadata(name, fields)
        else:
            now = time.time_ns()
            self._writer.add_attachment(create_time=now, log_time=max(0, t_ns), name=name,
                                        media_type=extra, data=fields)

    def _channel(self, topic: str, fields: dict[str, Any]) -> _Channel:
        name, schema, kinds = topic_schema(topic, fields)
        schema_data = json.dumps(schema).encode()
        sid = self._writer.register_schema(name, "jsonschema", schema_data)
        cid = self._writer.register_channel(topic, "json", sid)
        ch = _Channel(cid, topic, kinds)
        if self._live is not None:
            ch.live = self._live.channel(topic, name, schema_data)
        self._channels[topic] = ch
        self._stats.channels += 1
        return ch

    def _write_message(self, topic: str, t_ns: int, fields: dict[str, Any]) -> None:
        ch = self._channels.get(topic)
        if ch is None:
            ch = self._channel(topic, fields)
        sig = (tuple(fields), tuple(map(type, fields.values())))
        try:
            if sig in ch.ok_sigs:
                try:
                    data = dumps_fast(fields)
                except ValueError:          # a non-finite float somewhere
                    data = self._encode_slow(ch, fields, check=False)
            else:
                data = self._encode_slow(ch, fields, check=True, sig=sig)
        except (TypeError, ValueError, RecursionError) as exc:
            self._stats.encode_errors += 1
            if self._stats.encode_errors <= 5:
                log.warning("mcap recorder: cannot encode a %s message: %s", topic, exc)
            return
        self._add(ch, t_ns, data)

    def _encode_slow(self, ch: _Channel, fields: dict[str, Any], check: bool,
                     sig: tuple | None = None) -> str:
        out = fields
        if check:
            kinds = ch.kinds
            clean = True
            for k, v in fields.items():
                want = kinds.get(k, _MISSING)
                if want is _MISSING:
                    kinds[k] = kind(v)
                    self._stats.extra_fields += 1
                    continue
                got = kind(v)
                if got is None:
                    continue
                if want is None:        # declared from a None: the first real value decides
                    kinds[k] = got
                    continue
                if got != want:
                    if out is fields:
                        out = dict(fields)
                    out[k] = None
                    clean = False
                    self._stats.type_changes[f"{ch.topic}.{k}"] += 1
            if clean and sig is not None:
                ch.ok_sigs.add(sig)
        return dumps_marking_nonfinite(out)

    def _add(self, ch: _Channel, t_ns: int, data: str | bytes) -> bytes:
        t_ns = int(t_ns)                    # validated here: a bad value inside the mcap Writer
        if t_ns < 0:                        # would leave a half-written record in the chunk
            self._stats.negative_times += 1
            t_ns = 0
        elif t_ns >= 1 << 64:
            t_ns = (1 << 64) - 1
        self._seq = seq = (self._seq + 1) & 0xFFFFFFFF
        raw = data if type(data) is bytes else data.encode()
        self._writer.add_message(ch.id, log_time=t_ns, data=raw, publish_time=t_ns, sequence=seq)
        self._stats.written += 1
        if ch.live is not None:
            self._live.log(ch.live, raw, t_ns)
        return raw

    # ----------------------------------------------------------- derived / well-known topics
    def _write_log(self, t_ns: int, fields: dict[str, Any]) -> None:
        msg = log_message(t_ns, fields)
        ch = self._channels.get("/log") or self._channel("/log", msg)
        self._add(ch, t_ns, dumps(msg))

    def _write_pose(self, t_ns: int, e: dict[str, Any]) -> None:
        msg = pose_message(t_ns, e)
        if msg is None:
            return
        if not self._tf_sent:
            self._tf_sent = True
            tf = static_tf(msg["timestamp"])
            ch = self._channels.get("/tf") or self._channel("/tf", tf)
            raw = self._add(ch, t_ns, dumps(tf))
            if ch.live is not None:
                self._live_tf = (ch, raw)
        ch = self._channels.get("/pose") or self._channel("/pose", msg)
        self._add(ch, t_ns, dumps(msg))

    def _write_stats(self) -> None:
        st = self._stats
        fields = {"written": st.written, "dropped": st.dropped, "queue_depth": len(self._q),
                  "queue_high_water": st.queue_high_water,
                  "type_changes": sum(st.type_changes.values()), "encode_errors": st.encode_errors,
                  "flushes": st.flushes}
        self._write_message("/recorder/stats", self.last_t_ns, fields)



_MISSING = object()
