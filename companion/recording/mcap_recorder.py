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
- One channel per topic, message encoding ``json``, one ``jsonschema`` schema per topic. The schema
  is built from the first message's fields (numbers → ``number``, bools → ``boolean``, strings →
  ``string``, lists → ``array``, dicts → ``object``). Later messages may add fields (kept; JSON
  Schema allows extra properties). A field whose JSON type differs from the schema's is written as
  ``null`` and counted in :attr:`RecorderStats.type_changes`.
- JSON has no NaN/Infinity: non-finite floats are written as ``null``. When a message held
  ``±inf`` the string field ``_nonfinite`` lists where (``"max_m=inf;pos_ned_m.2=-inf"``) so that
  the replay can restore it exactly (``null`` alone means NaN).
- ``/link/in/<MSG>``, ``/link/out/<MSG>``: decoded MAVLink fields (arrays as lists, bytes as hex)
  plus ``raw_hex`` of the frame.
- ``/log``: ``foxglove.Log`` (see :class:`McapLogHandler`); ``/pose``: ``foxglove.PoseInFrame`` in
  frame ``ned`` derived from each ``/estimate``; ``/tf``: one static ``foxglove.FrameTransform``
  ``world`` (z up, ENU) ← ``ned`` so Foxglove's 3D panel shows the pose upright.
- ``/recorder/stats`` at every flush: messages written, dropped, queue depth, type changes.
- ``log_time`` = ``publish_time`` = the ``t_ns`` the application gives (its clock). ``sequence`` is
  one counter over the whole file in write order (= the order of the ``log`` calls), so a reader can
  restore the exact call order even among messages with equal ``log_time``.

Crash safety: a chunk is finished and flushed every ``flush_interval_s`` (and whenever it exceeds
``chunk_size`` uncompressed bytes), so after ``kill -9`` everything older than about
``flush_interval_s`` + one poll interval is readable with :func:`companion.recording.replay.read_log`.
"""

from __future__ import annotations

import atexit
import collections
import dataclasses
import datetime as _dt
import enum
import json
import logging
import math
import os
import platform
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

from mcap.data_stream import RecordBuilder
from mcap.records import ChunkIndex
from mcap.writer import CompressionType, Writer

try:                                   # ~8x faster JSON encoding (declared dependency; json fallback)
    import orjson as _orjson
except ImportError:  # pragma: no cover
    _orjson = None

from companion.errors import CompanionError

log = logging.getLogger(__name__)

__all__ = ["McapRecorder", "McapLogHandler", "RecorderStats", "RecordingError",
           "LOG_SCHEMA", "POSE_IN_FRAME_SCHEMA", "FRAME_TRANSFORM_SCHEMA", "collect_run_metadata",
           "source_digest"]


class RecordingError(CompanionError, OSError):
    """The log file cannot be created or written."""


# ----------------------------------------------------------------------------- Foxglove schemas
_TIME = {"type": "object", "title": "time",
         "properties": {"sec": {"type": "integer", "minimum": 0},
                        "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}}
_VEC3 = {"title": "foxglove.Vector3", "type": "object",
         "properties": {k: {"type": "number"} for k in "xyz"}, "required": ["x", "y", "z"]}
_QUAT = {"title": "foxglove.Quaternion", "type": "object",
         "properties": {k: {"type": "number"} for k in "xyzw"}, "required": ["x", "y", "z", "w"]}

#: ``foxglove.Log`` (foxglove-sdk ``schemas/jsonschema/Log.json``, without the optional lineage)
LOG_SCHEMA: dict[str, Any] = {
    "title": "foxglove.Log", "description": "A log message", "type": "object",
    "properties": {
        "timestamp": {**_TIME, "description": "Timestamp of log message"},
        "level": {"title": "foxglove.LogLevel", "description": "Log level", "oneOf": [
            {"title": t, "const": i} for i, t in
            enumerate(("UNKNOWN", "DEBUG", "INFO", "WARNING", "ERROR", "FATAL"))]},
        "message": {"type": "string", "description": "Log message"},
        "name": {"type": "string", "description": "Process or node name"},
        "file": {"type": "string", "description": "Filename"},
        "line": {"type": "integer", "minimum": 0, "description": "Line number in the file"},
    },
    "required": ["timestamp", "level", "message", "name", "file", "line"],
}

#: ``foxglove.PoseInFrame`` (foxglove-sdk ``schemas/jsonschema/PoseInFrame.json``)
POSE_IN_FRAME_SCHEMA: dict[str, Any] = {
    "title": "foxglove.PoseInFrame",
    "description": "A timestamped pose for an object or reference frame in 3D space",
    "type": "object",
    "properties": {
        "timestamp": {**_TIME, "description": "Timestamp of pose"},
        "frame_id": {"type": "string", "description": "Frame of reference for pose position and orientation"},
        "pose": {"title": "foxglove.Pose", "description": "Pose in 3D space", "type": "object",
                 "properties": {"position": _VEC3, "orientation": _QUAT},
                 "required": ["position", "orientation"]},
    },
    "required": ["timestamp", "frame_id", "pose"],
}

#: ``foxglove.FrameTransform`` (foxglove-sdk ``schemas/jsonschema/FrameTransform.json``)
FRAME_TRANSFORM_SCHEMA: dict[str, Any] = {
    "title": "foxglove.FrameTransform",
    "description": "A transform between two reference frames in 3D space",
    "type": "object",
    "properties": {
        "timestamp": {**_TIME, "description": "Timestamp of transform"},
        "parent_frame_id": {"type": "string", "description": "Name of the parent frame"},
        "child_frame_id": {"type": "string", "description": "Name of the child frame"},
        "translation": _VEC3,
        "rotation": _QUAT,
    },
    "required": ["timestamp", "parent_frame_id", "child_frame_id", "translation", "rotation"],
}

_FOXGLOVE_TOPICS = {"/log": LOG_SCHEMA, "/pose": POSE_IN_FRAME_SCHEMA, "/tf": FRAME_TRANSFORM_SCHEMA}

_NONFINITE_KEY = "_nonfinite"
_NONFINITE_PROP = {"type": "string",
                   "description": "where this message held ±inf (written as null); null alone means NaN"}

# NED -> ENU ("world", z up): x_enu = y_ned, y_enu = x_ned, z_enu = -z_ned: a half turn about (1,1,0)/√2
_NED_IN_WORLD_Q = {"x": math.sqrt(0.5), "y": math.sqrt(0.5), "z": 0.0, "w": 0.0}

# Python logging level -> foxglove.LogLevel
def _fox_level(levelno: int) -> int:
    if levelno <= 0:
        return 0
    if levelno <= logging.DEBUG:
        return 1
    if levelno <= logging.INFO:
        return 2
    if levelno <= logging.WARNING:
        return 3
    if levelno <= logging.ERROR:
        return 4
    return 5


# ----------------------------------------------------------------------------- JSON helpers
_K_NUMBER, _K_BOOL, _K_STRING, _K_ARRAY, _K_OBJECT = "number", "boolean", "string", "array", "object"


def _kind(v: Any) -> str | None:
    """JSON type of a Python value as it will be written; None for ``None`` (fits any type)."""
    if v is None:
        return None
    if isinstance(v, bool):
        return _K_BOOL
    if isinstance(v, (int, float)):
        return _K_NUMBER
    if isinstance(v, str):
        return _K_STRING
    if isinstance(v, (list, tuple)):
        return _K_ARRAY
    if isinstance(v, dict):
        return _K_OBJECT
    if isinstance(v, (bytes, bytearray, memoryview)):
        return _K_STRING
    if isinstance(v, enum.Enum):
        return _kind(v.value)
    tolist = getattr(v, "tolist", None)     # numpy scalars and arrays
    if tolist is not None:
        return _kind(tolist())
    return _K_STRING


def _prop_schema(v: Any) -> dict[str, Any]:
    """JSON Schema of one field, in the subset Foxglove's jsonschema parser accepts."""
    if isinstance(v, enum.Enum):
        v = v.value
    elif hasattr(v, "tolist") and not isinstance(v, (bool, int, float, str)):
        v = v.tolist()
    k = _kind(v)
    if k is None:                   # unknown yet: the telemetry here is numeric unless shown otherwise
        return {"type": _K_NUMBER}
    if k == _K_ARRAY:
        first = next((x for x in v if x is not None), None)
        item = _prop_schema(first) if first is not None else {"type": _K_NUMBER}
        if item.get("type") == _K_ARRAY:   # Foxglove has no nested arrays: flatten the declaration
            item = {"type": _K_NUMBER}
        return {"type": _K_ARRAY, "items": item}
    if k == _K_OBJECT:
        return {"type": _K_OBJECT, "properties": {str(a): _prop_schema(b) for a, b in v.items()}}
    return {"type": k}


def _default(o: Any) -> Any:
    """``json.dumps`` fallback: bytes as hex, numpy via tolist, enums by value, else str."""
    if isinstance(o, (bytes, bytearray, memoryview)):
        return bytes(o).hex()
    if isinstance(o, enum.Enum):
        return o.value
    tolist = getattr(o, "tolist", None)
    if tolist is not None:
        return tolist()
    if dataclasses.is_dataclass(o) and not isinstance(o, type):
        return {f.name: getattr(o, f.name) for f in dataclasses.fields(o)}
    return str(o)


def _sanitize(v: Any, path: str, infs: list[str]) -> Any:
    """Copy of ``v`` with non-finite floats as None (±inf noted in ``infs``), bytes as hex, lists."""
    if isinstance(v, float):
        if math.isfinite(v):
            return v
        if v != v:
            return None
        infs.append(f"{path}={'inf' if v > 0 else '-inf'}")
        return None
    if isinstance(v, (bool, int, str)) or v is None:
        return v
    if isinstance(v, (list, tuple)):
        return [_sanitize(x, f"{path}.{i}", infs) for i, x in enumerate(v)]
    if isinstance(v, dict):
        return {str(k): _sanitize(x, f"{path}.{k}" if path else str(k), infs) for k, x in v.items()}
    if isinstance(v, (bytes, bytearray, memoryview)):
        return bytes(v).hex()
    if isinstance(v, enum.Enum):
        return _sanitize(v.value, path, infs)
    tolist = getattr(v, "tolist", None)
    if tolist is not None:
        return _sanitize(tolist(), path, infs)
    return _default(v)


_dumps = json.JSONEncoder(allow_nan=False, separators=(",", ":"), default=_default).encode


def _dumps_fast(fields: dict[str, Any]) -> bytes:
    """``_dumps(fields).encode()``, through orjson when it can (same values; the float text may
    differ, e.g. ``1e-5`` for ``1e-05``).

    orjson writes NaN and ±inf as ``null`` without a word, so output containing ``null`` goes the
    standard library's way (which raises ValueError on a non-finite float: the caller's slow path
    then marks where ±inf was). Whatever orjson refuses (non-str keys, ints beyond 64 bits) too.

    Raises
    ------
    ValueError
        A non-finite float (from ``_dumps``).
    TypeError
        Not JSON-encodable at all.
    """
    if _orjson is not None:
        try:
            data = _orjson.dumps(fields, default=_default)
        except TypeError:              # (orjson.JSONEncodeError is a TypeError)
            data = b"null"
        if b"null" not in data:
            return data
    return _dumps(fields).encode()


# ----------------------------------------------------------------------------- run metadata
def _git_revision(pkg_dir: Path) -> tuple[str, str]:
    """(revision, dirty) of the checkout holding the package; ("unknown", "unknown") if none."""
    try:
        rev = subprocess.run(["git", "rev-parse", "HEAD"], cwd=pkg_dir, capture_output=True,
                             text=True, timeout=3.0)
        if rev.returncode != 0:
            return "unknown", "unknown"
        # --no-optional-locks: read-only, never refreshes .git/index under other people's feet
        st = subprocess.run(["git", "--no-optional-locks", "status", "--porcelain",
                             "--untracked-files=no"], cwd=pkg_dir, capture_output=True, text=True,
                            timeout=3.0)
        dirty = "unknown" if st.returncode != 0 else ("true" if st.stdout.strip() else "false")
        return rev.stdout.strip(), dirty
    except (OSError, subprocess.SubprocessError):
        return "unknown", "unknown"


def source_digest() -> str:
    """SHA-256 over the ``companion`` package's ``.py`` files (paths + contents).

    Stored in the ``run`` metadata; the replay compares it with the running code, so a replay that
    differs can tell "the code changed since the recording" from "the run is not deterministic".
    """
    import hashlib
    root = Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    for f in sorted(root.rglob("*.py")):
        try:
            data = f.read_bytes()
        except OSError:
            continue
        h.update(str(f.relative_to(root)).encode() + b"\0" + data + b"\0")
    return h.hexdigest()


def collect_run_metadata(extra: dict[str, Any] | None = None) -> dict[str, str]:
    """Metadata ``run``: start wall time, versions, git revision, host, plus ``extra`` (str()-ed)."""
    from importlib import metadata as im
    now = time.time_ns()
    out: dict[str, str] = {
        "start_wall_time_ns": str(now),
        "start_wall_time": _dt.datetime.fromtimestamp(now / 1e9, _dt.timezone.utc).isoformat(),
        "python": platform.python_version(),
        "platform": platform.platform(),
        "hostname": socket.gethostname(),
        "pid": str(os.getpid()),
        "argv": json.dumps(sys.argv),
    }
    for dist in ("slope-lander", "numpy", "scipy", "mcap", "pymavlink", "mavsdk", "matplotlib",
                 "zstandard", "lz4"):
        try:
            out[f"version_{dist}"] = im.version(dist)
        except im.PackageNotFoundError:
            pass
    rev, dirty = _git_revision(Path(__file__).resolve().parents[1])
    out["git_revision"] = rev
    out["git_dirty"] = dirty
    out["source_sha256"] = source_digest()
    for k, v in (extra or {}).items():
        out[str(k)] = v if isinstance(v, str) else json.dumps(v, default=str)
    return out


# ----------------------------------------------------------------------------- recorder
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


class _PackedRecords:
    """Summary records already serialized: what the mcap ``Writer`` keeps per chunk, packed.

    The ``Writer`` keeps one :class:`mcap.records.ChunkIndex` per chunk for the summary (a
    dataclass with a dict of message-index offsets per channel: ~2.6 KB of Python objects per
    chunk with ~30 channels, ~0.4 MB per minute at the 2-3 chunks/s of a flight). Stored as the
    bytes the summary will hold it is ~0.4 KB. ``Writer.finish`` only calls ``write(builder)`` on
    each entry of its list, so one of these in place of the ChunkIndex objects writes the same
    summary, byte for byte.
    """

    __slots__ = ("data", "count")

    def __init__(self) -> None:
        self.data = bytearray()
        self.count = 0

    def write(self, stream: RecordBuilder) -> None:
        stream.write(bytes(self.data))


class _NoFileWriter:
    """Stands in for the mcap ``Writer`` when only the live view is wanted (no ``--log``)."""

    def __init__(self) -> None:
        self._ids = 0

    def _next(self) -> int:
        self._ids += 1
        return self._ids

    def start(self, *a: Any, **k: Any) -> None:
        pass

    def register_schema(self, *a: Any, **k: Any) -> int:
        return self._next()

    def register_channel(self, *a: Any, **k: Any) -> int:
        return self._next()

    def add_message(self, *a: Any, **k: Any) -> None:
        pass

    add_metadata = add_attachment = flush = finish = add_message


class _NoFile:
    def flush(self) -> None:
        pass

    def close(self) -> None:
        pass

    def fileno(self) -> int:
        raise OSError("no log file")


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
        self._packed = _PackedRecords()
        self._next_flush = math.inf
        self._seq = 0
        self._tf_sent = False
        from companion import __version__
        if self.path is None:
            if live is None:
                raise ValueError("McapRecorder needs a path or a live view")
            self._file: Any = _NoFile()
            self._fsync = False
            self._writer: Any = _NoFileWriter()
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
        self._pack_chunk_indexes()

    def _pack_chunk_indexes(self) -> None:
        """Replace the Writer's per-chunk ChunkIndex objects by their serialized bytes (bounded
        memory: ~0.4 KB per chunk instead of ~2.6 KB). Leaves the list alone if it is not what
        mcap 1.x keeps there (another mcap version: correct output wins over memory)."""
        lst = getattr(self._writer, "_Writer__chunk_indices", None)
        if not isinstance(lst, list) or not lst:
            return
        packed = self._packed
        new = lst[1:] if lst[0] is packed else lst
        if not new or not all(type(ci) is ChunkIndex for ci in new):
            return
        b = RecordBuilder()
        for ci in new:
            ci.write(b)
        packed.data += b.end()
        packed.count += len(new)
        lst[:] = [packed]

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
        schema = _FOXGLOVE_TOPICS.get(topic)
        if schema is None:
            props = {str(k): _prop_schema(v) for k, v in fields.items()}
            if topic == "/core/sample":     # one schema for every sample kind: the union of fields
                for k, v in _sample_union_props().items():
                    props.setdefault(k, v)
            props.setdefault(_NONFINITE_KEY, _NONFINITE_PROP)
            name = "slope_lander" + topic.replace("/", ".")
            schema = {"title": name, "type": "object", "properties": props}
            kinds = {k: v.get("type") for k, v in props.items()}
            for k, v in fields.items():
                if v is None:           # declared "number" for Foxglove, but the first value decides
                    kinds[str(k)] = None
        else:
            name = schema["title"]
            kinds = {}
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
                    data = _dumps_fast(fields)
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
                    kinds[k] = _kind(v)
                    self._stats.extra_fields += 1
                    continue
                got = _kind(v)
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
        try:
            return _dumps(out)
        except ValueError:
            pass
        infs: list[str] = []
        clean_out = {str(k): _sanitize(v, str(k), infs) for k, v in out.items()}
        if infs:
            clean_out[_NONFINITE_KEY] = ";".join(infs)
        return _dumps(clean_out)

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
    @staticmethod
    def _stamp(t_ns: int) -> dict[str, int]:
        t_ns = max(0, int(t_ns))
        return {"sec": t_ns // 1_000_000_000, "nsec": t_ns % 1_000_000_000}

    def _write_log(self, t_ns: int, fields: dict[str, Any]) -> None:
        lvl = fields.get("level", 2)
        msg = {"timestamp": self._stamp(t_ns),
               "level": lvl if isinstance(lvl, int) and 0 <= lvl <= 5 else 0,
               "message": str(fields.get("message", "")),
               "name": str(fields.get("name", "")),
               "file": str(fields.get("file", "")),
               "line": max(0, int(fields.get("line", 0) or 0))}
        ch = self._channels.get("/log") or self._channel("/log", msg)
        self._add(ch, t_ns, _dumps(msg))

    def _write_pose(self, t_ns: int, e: dict[str, Any]) -> None:
        try:
            roll, pitch, yaw = float(e["roll_rad"]), float(e["pitch_rad"]), float(e["yaw_rad"])
            pos = {"x": float(e["north_m"]), "y": float(e["east_m"]), "z": float(e["down_m"])}
        except (KeyError, TypeError, ValueError):
            return
        if not all(math.isfinite(v) for v in (roll, pitch, yaw, *pos.values())):
            return
        cr, sr = math.cos(roll / 2), math.sin(roll / 2)
        cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
        cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
        q = {"x": sr * cp * cy - cr * sp * sy, "y": cr * sp * cy + sr * cp * sy,
             "z": cr * cp * sy - sr * sp * cy, "w": cr * cp * cy + sr * sp * sy}  # ZYX Euler -> (x,y,z,w)
        stamp = self._stamp(t_ns)
        if not self._tf_sent:
            self._tf_sent = True
            tf = {"timestamp": stamp, "parent_frame_id": "world", "child_frame_id": "ned",
                  "translation": {"x": 0.0, "y": 0.0, "z": 0.0}, "rotation": _NED_IN_WORLD_Q}
            ch = self._channels.get("/tf") or self._channel("/tf", tf)
            raw = self._add(ch, t_ns, _dumps(tf))
            if ch.live is not None:
                self._live_tf = (ch, raw)
        msg = {"timestamp": stamp, "frame_id": "ned",
               "pose": {"position": pos, "orientation": q}}
        ch = self._channels.get("/pose") or self._channel("/pose", msg)
        self._add(ch, t_ns, _dumps(msg))

    def _write_stats(self) -> None:
        st = self._stats
        fields = {"written": st.written, "dropped": st.dropped, "queue_depth": len(self._q),
                  "queue_high_water": st.queue_high_water,
                  "type_changes": sum(st.type_changes.values()), "encode_errors": st.encode_errors,
                  "flushes": st.flushes}
        self._write_message("/recorder/stats", self.last_t_ns, fields)


_MISSING = object()


def _sample_union_props() -> dict[str, Any]:
    """Schema properties of every sample dataclass the core consumes (``/core/sample``)."""
    from companion import types as t
    props: dict[str, Any] = {"kind": {"type": _K_STRING}}
    for cls in (t.AttitudeSample, t.ImuSample, t.LocalPositionSample, t.DistanceSample):
        for f in dataclasses.fields(cls):
            tp = str(f.type)
            if tp.startswith("tuple"):
                props.setdefault(f.name, {"type": _K_ARRAY, "items": {"type": _K_NUMBER}})
            elif tp == "bool":
                props.setdefault(f.name, {"type": _K_BOOL})
            else:
                props.setdefault(f.name, {"type": _K_NUMBER})
    return props


class McapLogHandler(logging.Handler):
    """A :class:`logging.Handler` that forwards records to ``/log`` (foxglove.Log) of a recorder.

    Parameters
    ----------
    recorder : McapRecorder (or any object with ``log(topic, t_ns, fields)``)
    clock : object with ``now_ns()``, optional
        The application clock for log_time. Default: the newest ``t_ns`` the recorder has seen,
        which keeps log lines on the application's timeline without needing the clock.
    level : int
    """

    def __init__(self, recorder: Any, clock: Any = None, level: int = logging.NOTSET) -> None:
        super().__init__(level)
        self.recorder = recorder
        self.clock = clock

    def emit(self, record: logging.LogRecord) -> None:
        try:
            msg = self.format(record) if self.formatter is not None else record.getMessage()
            if record.exc_info and self.formatter is None:
                msg = f"{msg}\n{logging.Formatter().formatException(record.exc_info)}"
            if self.clock is not None:
                t_ns = self.clock.now_ns()
            else:
                t_ns = getattr(self.recorder, "last_t_ns", 0)
            self.recorder.log("/log", t_ns, {"level": _fox_level(record.levelno), "message": msg,
                                             "name": record.name, "file": record.pathname or "",
                                             "line": record.lineno or 0})
        except Exception:  # noqa: BLE001 (logging must never raise)
            self.handleError(record)
