"""Read a recorded MCAP log (also a truncated one) and re-drive a fresh :class:`FlightCore` with it.

``companion replay LOG.mcap`` rebuilds the configuration from the log's ``config_json`` metadata,
creates a new :class:`~companion.core.FlightCore` and re-issues, in log order, every recorded
``/core/sample``, ``/core/command`` and ``/core/tick`` call. Each tick's setpoint is compared with
the recorded ``/control/setpoint`` of the same ``t_ns``. With no overrides a lockstep run replays
bit-identically (``max_setpoint_abs_diff == 0.0``). With ``--set key=value`` / ``--config FILE`` it
is a what-if run: same inputs, changed configuration; the report says how the setpoints and the
predicted touchdown (reference vs estimate at the last landing tick) change. The replay is open
loop: the recorded vehicle motion is fed in, so it does not react to the changed setpoints.

Reading is robust to a log cut short by a crash (no summary, no footer, a partial last chunk): the
readable chunks are used and a notice says so. A missing, empty or foreign file, or a log without
the replay topics, raises :class:`ReplayError` with a one-line message.
"""

from __future__ import annotations

import argparse
import bisect
import contextlib
import copy
import dataclasses
import gc
import io
import json
import math
import operator
import struct
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from mcap.data_stream import ReadDataStream
try:                                   # 3-5x faster JSON decoding (declared dependency; json fallback)
    import orjson as _orjson
except ImportError:  # pragma: no cover
    _orjson = None
from mcap.records import Attachment, Header, Metadata

from companion.errors import CompanionError, ConfigError

__all__ = ["ReplayError", "RecordedRun", "ReplayReport", "read_log", "replay", "build_config",
           "reference_key", "recorded_touchdown",
           "main_replay", "main_report", "REPLAY_INPUT_TOPICS", "REPLAY_KEEP_TOPICS", "SETPOINT_FIELDS"]

REPLAY_INPUT_TOPICS = ("/core/sample", "/core/command", "/core/tick")
#: other topics a replay reads (recorded touchdown, drop count); ``read_log(keep_topics=...)``
REPLAY_KEEP_TOPICS = ("/estimate", "/control/diag", "/recorder/stats")
SETPOINT_FIELDS = ("roll_rate_rad_s", "pitch_rate_rad_s", "yaw_rate_rad_s", "thrust_norm")
_SP_VALUES = operator.attrgetter(*SETPOINT_FIELDS)     # RateThrustSetpoint -> 4 values
_REC_VALUES = operator.itemgetter(0, 1, 2, 3)           # recorded (4 values, phase) -> 4 values

_MAGIC = b"\x89MCAP0\r\n"
_OP_HEADER, _OP_FOOTER, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK = 0x01, 0x02, 0x04, 0x05, 0x06
_OP_MESSAGE_INDEX, _OP_ATTACHMENT, _OP_METADATA, _OP_DATA_END = 0x07, 0x09, 0x0C, 0x0F
_MSG_HEAD = struct.Struct("<HIQQ")     # channel_id, sequence, log_time, publish_time
_CHUNK_HEAD = struct.Struct("<QQQI")   # message start/end time, uncompressed size, crc
_U16, _U32, _U64 = struct.Struct("<H"), struct.Struct("<I"), struct.Struct("<Q")
_OPLEN = struct.Struct("<BQ")
_IDX_ENTRY = struct.Struct("<QQ")      # message index entry: log_time, offset in the chunk
_FOOTER = struct.Struct("<BQQQI")      # opcode, length, summary start, summary offset start, crc


def _json_loads(data: bytes | str) -> Any:
    """JSON text -> Python (orjson when installed; the stdlib for what orjson refuses, e.g. NaN)."""
    if _orjson is not None:
        try:
            return _orjson.loads(data)
        except _orjson.JSONDecodeError:
            pass
    return json.loads(data)

@contextlib.contextmanager
def quiet_gc() -> Any:
    """No cyclic garbage collection inside (re-enabled after, as it was).

    Reading and replaying a log allocates some 10^5 objects per flight minute that all stay alive to
    the end (calls, samples, setpoints): each collection would only walk them again (a replay of a
    60 s flight spent 10-25 % of its time there). Reference cycles made inside are freed by the
    first collection after.
    """
    was = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was:
            gc.enable()


CALL_SAMPLE, CALL_COMMAND, CALL_TICK = 0, 1, 2
#: seconds between two progress lines of a long replay
PROGRESS_INTERVAL_S = 1.0
_H_IGNORE, _H_SAMPLE, _H_COMMAND, _H_TICK, _H_SETPOINT, _H_RAW = range(6)


class ReplayError(CompanionError):
    """The log cannot be replayed (missing, empty, not MCAP, or without the needed topics)."""


# ============================================================================ reading
@dataclass
class RecordedRun:
    """What :func:`read_log` found in a log.

    ``calls`` are the recorded FlightCore calls in log order: ``(CALL_SAMPLE, t_ns, sample)``,
    ``(CALL_COMMAND, t_ns, (name, args))``, ``(CALL_TICK, t_ns, None)``. ``setpoints`` maps a tick
    ``t_ns`` to the recorded ``(roll_rate, pitch_rate, yaw_rate, thrust, phase)`` (a list, in case a
    deadline repeats). Other topics are kept undecoded; :meth:`messages` decodes one on demand.
    """

    path: Path
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    attachments: dict[str, tuple[str, bytes]] = field(default_factory=dict)
    topic_counts: dict[str, int] = field(default_factory=dict)
    calls: list[tuple[int, int, Any]] = field(default_factory=list)
    setpoints: dict[int, list[tuple]] = field(default_factory=dict)
    truncated: bool = False
    notice: str | None = None
    t_first_ns: int | None = None
    t_last_ns: int | None = None
    bad_samples: int = 0
    library: str = ""
    _raw: dict[str, list[tuple[int, bytes]]] = field(default_factory=dict, repr=False)
    _decoded: dict[str, list[tuple[int, dict[str, Any]]]] = field(default_factory=dict, repr=False)

    @property
    def duration_s(self) -> float:
        if self.t_first_ns is None or self.t_last_ns is None:
            return 0.0
        return (self.t_last_ns - self.t_first_ns) * 1e-9

    @property
    def topics(self) -> list[str]:
        return sorted(self.topic_counts)

    def has_topic(self, topic: str) -> bool:
        return self.topic_counts.get(topic, 0) > 0

    def messages(self, topic: str) -> list[tuple[int, dict[str, Any]]]:
        """``[(log_time_ns, fields), ...]`` of a non-input topic, in log order (decoded once)."""
        got = self._decoded.get(topic)
        if got is None:
            got = []
            for t, data in self._raw.get(topic, ()):
                try:
                    got.append((t, _restore_nonfinite(_json_loads(data))))
                except (ValueError, UnicodeDecodeError):
                    continue
            self._decoded[topic] = got
        return got

    def message_at(self, topic: str, t_ns: int) -> dict[str, Any] | None:
        """The last message of ``topic`` logged at exactly ``t_ns`` (undecoded search), or None."""
        raw = self._raw.get(topic)
        if not raw:
            return None
        i = bisect.bisect_right(raw, t_ns, key=lambda r: r[0]) - 1
        if i >= 0 and raw[i][0] == t_ns:
            try:
                return _restore_nonfinite(_json_loads(raw[i][1]))
            except ValueError:
                return None
        return None

    def series(self, topic: str, name: str) -> tuple[np.ndarray, np.ndarray]:
        """``(t_s, values)`` of one numeric field of a topic (missing/None/non-numeric → NaN)."""
        msgs = self.messages(topic)
        t = np.fromiter((m[0] for m in msgs), dtype=float, count=len(msgs)) * 1e-9
        v = np.fromiter((_num(m[1].get(name)) for m in msgs), dtype=float, count=len(msgs))
        return t, v

    def fields(self, topic: str) -> list[str]:
        """Field names seen on a topic (in first-seen order)."""
        seen: dict[str, None] = {}
        for _, m in self.messages(topic):
            for k in m:
                seen.setdefault(k, None)
        return list(seen)

    @property
    def rc_enabled(self) -> bool | None:
        v = self.metadata.get("config_json", {}).get("rc_enabled")
        if v is None:
            return None
        return str(v).strip().lower() in ("true", "1", "yes")

    @property
    def ticks(self) -> int:
        return sum(1 for c in self.calls if c[0] == CALL_TICK)

    @property
    def recorder_dropped(self) -> int | None:
        """Messages the recorder dropped during the run (queue full), or None if not recorded."""
        v = self.metadata.get("recorder_stats", {}).get("dropped")
        if v is None:
            stats = self.messages("/recorder/stats")
            v = stats[-1][1].get("dropped") if stats else None
        try:
            return None if v is None else int(v)
        except (TypeError, ValueError):
            return None


def _num(v: Any) -> float:
    if isinstance(v, bool):
        return float(v)
    if isinstance(v, (int, float)):
        return float(v)
    return math.nan


def _restore_nonfinite(d: dict[str, Any]) -> dict[str, Any]:
    """Undo the recorder's NaN/Inf mapping: ``_nonfinite`` lists where ``±inf`` was (``a=inf;b.2=-inf``)."""
    spec = d.pop("_nonfinite", None) if isinstance(d, dict) else None
    if not spec:
        return d
    for item in str(spec).split(";"):
        path, _, val = item.partition("=")
        x = math.inf if val == "inf" else (-math.inf if val == "-inf" else math.nan)
        parts = path.split(".")
        node: Any = d
        try:
            for p in parts[:-1]:
                node = node[int(p)] if isinstance(node, list) else node[p]
            last = parts[-1]
            if isinstance(node, list):
                node[int(last)] = x
            else:
                node[last] = x
        except (KeyError, IndexError, ValueError, TypeError):
            continue
    return d


def sample_classes() -> tuple[type, ...]:
    """The dataclasses of :mod:`companion.types` (what ``/core/sample`` carries), in name order."""
    from companion import types as t
    return tuple(cls for name in sorted(dir(t)) for cls in (getattr(t, name),)
                 if isinstance(cls, type) and dataclasses.is_dataclass(cls) and cls.__module__ == t.__name__)


def _sample_builders() -> dict[str, Any]:
    """kind name -> function(fields dict) -> dataclass instance, for every dataclass in companion.types.

    Values keep the type they were logged with (an int stays an int), so the rebuilt samples are
    the ones the core saw; ``null`` becomes NaN and lists become tuples.
    """
    out: dict[str, Any] = {}
    nan = math.nan
    for cls in sample_classes():
        name = cls.__name__
        names = tuple(f.name for f in dataclasses.fields(cls) if f.init)
        # fields declared as tuples (logged as JSON arrays): converted without a per-value test
        seq = tuple(i for i, f in enumerate(dataclasses.fields(cls))
                    if f.init and str(f.type).startswith("tuple"))

        def build(d: dict[str, Any], cls=cls, names=names, seq=seq, get=list.__getitem__) -> Any:
            try:
                vals = list(map(d.__getitem__, names))
            except KeyError:                      # an older/newer log: defaults (or TypeError) decide
                return cls(**{n: d[n] for n in names if n in d})
            for i in seq:
                v = vals[i]
                if type(v) is list:
                    vals[i] = tuple(v) if None not in v else tuple(nan if x is None else x for x in v)
            if None in vals or list in map(type, vals):
                for i, v in enumerate(vals):
                    if v is None:
                        vals[i] = nan
                    elif type(v) is list:
                        vals[i] = tuple(v) if None not in v else tuple(nan if x is None else x for x in v)
            return cls(*vals)
        out[name] = build
    return out


def _read_str(buf: bytes, off: int) -> tuple[str, int]:
    (n,) = _U32.unpack_from(buf, off)
    off += 4
    return buf[off:off + n].decode("utf-8", "replace"), off + n


class _Scanner:
    """Walks MCAP records (top level and inside chunks) into a RecordedRun.

    A hand-written record walk instead of ``mcap.stream_reader.StreamReader``: the same records,
    but messages of unneeded channels are never looked at. A chunk whose Message Index records
    follow it (the MCAP writers write one per channel per chunk) and whose channels are all known
    is read through the index: only the wanted messages are sliced out (by offset, so the call
    order is the recorded one), the others are just counted. Any other chunk (no or incomplete
    index, a channel first seen in it, an index that does not match) is walked record by record.
    The channels come from the summary when the file has one. Like the StreamReader recovery
    loop it stops at the first incomplete record, so a crash-truncated file yields every complete
    chunk. Replay inputs are decoded with orjson, one call per chunk.
    """

    def __init__(self, run: RecordedRun, keep: Any) -> None:
        self.run = run
        self.keep = keep                   # topic -> bool: store the raw payload
        self.handlers: dict[int, int] = {}
        self.topic_of: dict[int, str] = {}
        self.counts: dict[int, int] = {}
        self.builders = _sample_builders()
        self.n_messages = 0
        self.t_min: int | None = None
        self.t_max: int | None = None
        self._loads = _orjson.loads if _orjson is not None else json.loads
        self.indexed_chunks = 0
        self.walked_chunks = 0
        #: called after each chunk with (run, file offset reached); it may take ``run.calls`` and
        #: ``run.setpoints`` away (swap in empty ones): the scanner only appends to them
        self.on_chunk: Any = None

    def channel(self, cid: int, topic: str, encoding: str) -> None:
        if cid in self.handlers:
            return
        self.topic_of[cid] = topic
        self.counts.setdefault(cid, 0)
        h = {"/core/sample": _H_SAMPLE, "/core/command": _H_COMMAND, "/core/tick": _H_TICK,
             "/control/setpoint": _H_SETPOINT}.get(topic)
        if h is None:
            h = _H_RAW if self.keep(topic) else _H_IGNORE
            if h == _H_RAW:
                self.run._raw.setdefault(topic, [])
        elif encoding != "json":
            raise ReplayError(f"{self.run.path}: topic {topic} is {encoding!r}-encoded, expected json "
                              "(not a slope-lander companion log?)")
        self.handlers[cid] = h

    def _times(self, t_lo: int, t_hi: int) -> None:
        if self.t_min is None or t_lo < self.t_min:
            self.t_min = t_lo
        if self.t_max is None or t_hi > self.t_max:
            self.t_max = t_hi

    def message(self, cid: int, log_time: int, data: bytes) -> None:
        """One top-level (unchunked) message."""
        h = self.handlers.get(cid)
        self.counts[cid] = self.counts.get(cid, 0) + 1
        self.n_messages += 1
        self._times(log_time, log_time)
        if h is None or h == _H_IGNORE:     # (None: message before its channel)
            return
        if h == _H_RAW:
            self.run._raw.setdefault(self.topic_of[cid], []).append((log_time, data))
            return
        self.decode(h, log_time, data)

    def decode(self, h: int, log_time: int, data: bytes) -> None:
        """A replay-input or setpoint message."""
        try:
            d = _json_loads(bytes(data))
        except (ValueError, UnicodeDecodeError):
            self.run.bad_samples += 1
            return
        self.use(h, log_time, d)

    def decode_batch(self, batch: list[tuple[int, int, bytes]]) -> None:
        """Decode many messages with one ``json.loads`` (per-call overhead is half the cost).

        ``/core/tick`` payloads (``{"t_ns":N}``) are parsed without JSON; order is kept.
        """
        try:
            objs = self._loads(b"[" + b",".join([b[2] for b in batch if b[0] != _H_TICK]) + b"]")
        except (ValueError, UnicodeDecodeError):
            objs = None
        if objs is None or len(objs) != sum(1 for b in batch if b[0] != _H_TICK):
            for h, t, data in batch:
                self.decode(h, t, data)
            return
        use, calls, builders = self.use, self.run.calls, self.builders
        it = iter(objs)
        for h, t, data in batch:
            if h == _H_SAMPLE:                  # the common case, inlined (use() does the rest)
                d = next(it)
                if type(d) is dict and "_nonfinite" not in d:
                    b = builders.get(d.get("kind"))
                    if b is not None:
                        try:
                            calls.append((CALL_SAMPLE, t, b(d)))
                            continue
                        except (TypeError, ValueError):
                            pass
                use(h, t, d)
            elif h == _H_TICK:
                if data[:8] == b'{"t_ns":' and data[-1:] == b"}":
                    try:
                        calls.append((CALL_TICK, int(data[8:-1]), None))
                        continue
                    except ValueError:
                        pass
                self.decode(h, t, data)
            else:
                use(h, t, next(it))

    def use(self, h: int, log_time: int, d: Any) -> None:
        run = self.run
        if not isinstance(d, dict):
            run.bad_samples += 1
            return
        if h == _H_SAMPLE:
            if "_nonfinite" in d:
                _restore_nonfinite(d)
            b = self.builders.get(d.get("kind"))
            if b is None:
                run.bad_samples += 1
                return
            try:
                run.calls.append((CALL_SAMPLE, log_time, b(d)))
            except (TypeError, ValueError):
                run.bad_samples += 1
        elif h == _H_TICK:
            t = d.get("t_ns", log_time)
            run.calls.append((CALL_TICK, t if isinstance(t, int) else log_time, None))
        elif h == _H_SETPOINT:
            if "_nonfinite" in d:
                _restore_nonfinite(d)
            g = d.get
            sp = (g("roll_rate_rad_s"), g("pitch_rate_rad_s"), g("yaw_rate_rad_s"), g("thrust_norm"),
                  g("phase"))
            if not all(type(v) is float for v in sp[:4]):
                sp = tuple(_num(v) for v in sp[:4]) + (sp[4],)
            lst = run.setpoints.get(log_time)
            if lst is None:
                run.setpoints[log_time] = [sp]
            else:
                lst.append(sp)
        elif h == _H_COMMAND:
            args = d.get("args") or "{}"
            try:
                args = json.loads(args) if isinstance(args, str) else dict(args)
            except (ValueError, TypeError):
                args = {}
            run.calls.append((CALL_COMMAND, log_time, (str(d.get("name")), args)))

    def records(self, buf: bytes | memoryview, off: int, n: int, top: bool) -> tuple[int, bool]:
        """Walk records in ``buf[off:n]``; returns (offset reached, data end seen).

        Raises ValueError if a record runs past ``n`` (inside a chunk: a damaged chunk). The
        replay inputs and setpoints found are decoded together at the end (one JSON call).
        """
        batch: list[tuple[int, int, bytes]] = []
        add = batch.append
        try:
            if top:
                return self._walk(buf, off, n, top, add)
            self._walk_chunk(buf, n, add)
            return n, False
        finally:
            if batch:
                self.decode_batch(batch)

    def _walk_chunk(self, buf: bytes, n: int, add: Any) -> None:
        """The hot loop: records of one decompressed chunk (messages, channels, schemas)."""
        unpack_oplen, unpack_head = _OPLEN.unpack_from, _MSG_HEAD.unpack_from
        handlers, counts, raw = self.handlers, self.counts, self.run._raw
        topic_of = self.topic_of
        off = 0
        while off + 9 <= n:
            op, length = unpack_oplen(buf, off)
            body = off + 9
            off = body + length
            if off > n:
                raise ValueError("record runs past the end of its chunk")
            if op == _OP_MESSAGE:
                cid, _seq, log_time, _pub = unpack_head(buf, body)
                h = handlers.get(cid)
                if h == _H_IGNORE:
                    counts[cid] += 1
                elif h == _H_RAW:
                    counts[cid] += 1
                    raw[topic_of[cid]].append((log_time, buf[body + 22:off]))
                elif h is None:                 # before its channel record: count only
                    counts[cid] = counts.get(cid, 0) + 1
                else:
                    counts[cid] += 1
                    add((h, log_time, buf[body + 22:off]))
            elif op == _OP_CHANNEL:
                self._channel_record(buf, body)

    def _walk(self, buf: bytes | memoryview, off: int, n: int, top: bool, add: Any) -> tuple[int, bool]:
        unpack_oplen, unpack_head = _OPLEN.unpack_from, _MSG_HEAD.unpack_from
        handlers, counts, raw = self.handlers, self.counts, self.run._raw
        topic_of = self.topic_of
        pending: tuple[int, int] | None = None    # a top-level chunk waiting for its message indexes
        index: dict[int, tuple[int, int]] = {}    # its indexes: channel id -> (entries offset, count)
        while off + 9 <= n:
            op, length = unpack_oplen(buf, off)
            body = off + 9
            end = body + length
            if end > n:
                if top:
                    if pending is not None:         # its index may be cut short: walk the chunk
                        self._chunk(buf, pending[0], pending[1], None)
                    return off, False
                raise ValueError("record runs past the end of its chunk")
            if top:
                if op == _OP_MESSAGE_INDEX and pending is not None:
                    (cid,) = _U16.unpack_from(buf, body)
                    (nbytes,) = _U32.unpack_from(buf, body + 2)
                    if 6 + nbytes <= length:
                        index[cid] = (body + 6, nbytes // 16)
                    off = end
                    continue
                if pending is not None:             # the chunk's index run is over: read the chunk
                    self._chunk(buf, pending[0], pending[1], index)
                    pending, index = None, {}
                if op == _OP_CHUNK:
                    pending = (body, end)
                    off = end
                    continue
            if op == _OP_MESSAGE and not top:
                cid, _seq, log_time, _pub = unpack_head(buf, body)
                h = handlers.get(cid)
                if h is None:                   # before its channel record: count only
                    counts[cid] = counts.get(cid, 0) + 1
                else:
                    counts[cid] += 1
                    if h == _H_RAW:
                        raw.setdefault(topic_of[cid], []).append((log_time, buf[body + 22:end]))
                    elif h != _H_IGNORE:
                        add((h, log_time, buf[body + 22:end]))
            elif op == _OP_MESSAGE:
                cid, _seq, log_time, _pub = unpack_head(buf, body)
                self.message(cid, log_time, bytes(buf[body + 22:end]))
            elif op == _OP_CHUNK:
                self._chunk(buf, body, end, None)
            elif op == _OP_CHANNEL:
                self._channel_record(buf, body)
            elif top and op in (_OP_DATA_END, _OP_FOOTER):
                return end, True
            elif top and op == _OP_METADATA:
                md = Metadata.read(ReadDataStream(io.BytesIO(bytes(buf[body:end]))))
                self.run.metadata[md.name] = dict(md.metadata)
            elif top and op == _OP_ATTACHMENT:
                at = Attachment.read(ReadDataStream(io.BytesIO(bytes(buf[body:end]))))
                self.run.attachments[at.name] = (at.media_type, at.data)
            elif top and op == _OP_HEADER:
                hd = Header.read(ReadDataStream(io.BytesIO(bytes(buf[body:end]))))
                self.run.library = hd.library
            off = end
        if pending is not None:
            self._chunk(buf, pending[0], pending[1], None)
        return off, False

    def _chunk(self, buf: bytes | memoryview, off: int, end: int,
               index: dict[int, tuple[int, int]] | None) -> None:
        t_start, t_end, usize, _crc = _CHUNK_HEAD.unpack_from(buf, off)
        off += 28
        comp, off = _read_str(buf, off)
        (clen,) = _U64.unpack_from(buf, off)
        off += 8
        if off + clen > end:
            raise ValueError("chunk data runs past its record")
        data = _decompress(comp, bytes(buf[off:off + clen]), usize)
        before = sum(self.counts.values())
        if not (index and self._chunk_indexed(buf, index, data)):
            self.walked_chunks += 1
            self.records(data, 0, len(data), top=False)
        got = sum(self.counts.values()) - before
        if got:
            self.n_messages += got
            self._times(t_start, t_end)
        if self.on_chunk is not None:
            self.on_chunk(self.run, end)

    def _chunk_indexed(self, buf: bytes | memoryview, index: dict[int, tuple[int, int]],
                       data: bytes) -> bool:
        """Read one decompressed chunk through its message indexes; False: walk it instead."""
        handlers = self.handlers
        if any(cid not in handlers for cid in index):
            return False        # a channel first seen here: its record is in this chunk, walk it
        n = len(data)
        unpack_oplen = _OPLEN.unpack_from
        iter_entries = _IDX_ENTRY.iter_unpack
        calls: list[tuple[int, int, int]] = []          # (offset, handler, log_time)
        raws: list[tuple[str, list[tuple[int, bytes]]]] = []
        counted: list[tuple[int, int]] = []
        try:
            for cid, (start, count) in index.items():
                counted.append((cid, count))
                h = handlers[cid]
                if h == _H_IGNORE or count == 0:
                    continue
                entries = iter_entries(buf[start:start + 16 * count])
                if h == _H_RAW:
                    got = []
                    for log_time, o in entries:
                        op, length = unpack_oplen(data, o)
                        e = o + 9 + length
                        if op != _OP_MESSAGE or e > n:
                            return False
                        got.append((o, log_time, data[o + 31:e]))
                    got.sort()
                    raws.append((self.topic_of[cid], [(t, d) for _, t, d in got]))
                else:
                    calls.extend((o, h, log_time) for log_time, o in entries)
            calls.sort()
            batch = []
            add = batch.append
            for o, h, log_time in calls:
                op, length = unpack_oplen(data, o)
                e = o + 9 + length
                if op != _OP_MESSAGE or e > n:
                    return False
                add((h, log_time, data[o + 31:e]))
        except struct.error:
            return False
        counts, raw = self.counts, self.run._raw
        for cid, count in counted:
            counts[cid] += count
        for topic, msgs in raws:
            raw[topic].extend(msgs)
        if batch:
            self.decode_batch(batch)
        self.indexed_chunks += 1
        return True

    def summary_channels(self, buf: bytes) -> None:
        """Register the channels of the summary section (a complete file), so that every chunk can
        be read through its index. A missing or unreadable summary is ignored (chunks are walked)."""
        n = len(buf)
        if n < len(_MAGIC) * 2 + _FOOTER.size or buf[n - len(_MAGIC):] != _MAGIC:
            return
        try:
            op, length, start, _ofs, _crc = _FOOTER.unpack_from(buf, n - len(_MAGIC) - _FOOTER.size)
            if op != _OP_FOOTER or length != 20 or start == 0 or not len(_MAGIC) <= start < n:
                return
            off, stop = start, n - len(_MAGIC) - _FOOTER.size
            while off + 9 <= stop:
                op, length = _OPLEN.unpack_from(buf, off)
                body = off + 9
                off = body + length
                if off > stop:
                    return
                if op == _OP_CHANNEL:
                    self._channel_record(buf, body)
        except (struct.error, UnicodeDecodeError):
            return

    def _channel_record(self, buf: bytes | memoryview, off: int) -> None:
        (cid,) = _U16.unpack_from(buf, off)
        off += 4                                  # id, schema id
        topic, off = _read_str(buf, off)
        enc, off = _read_str(buf, off)
        self.channel(cid, topic, enc)


def _decompress(comp: str, data: bytes, usize: int) -> bytes:
    if comp == "":
        return data
    if comp == "zstd":
        import zstandard
        return zstandard.decompress(data, max_output_size=usize)
    if comp == "lz4":
        import lz4.frame
        return lz4.frame.decompress(data)
    raise ReplayError(f"unsupported chunk compression {comp!r}")


def _default_keep(topic: str) -> bool:
    return not (topic.startswith("/link/") or topic in ("/pose", "/tf"))


def read_log(path: str | Path, *, keep_topics: Iterable[str] | None = None,
             include_link: bool = False, on_chunk: Any = None) -> RecordedRun:
    """Read a companion MCAP log, tolerating a crash-truncated tail.

    Parameters
    ----------
    path : str or Path
    keep_topics : iterable of str, optional
        Non-input topics to keep for :meth:`RecordedRun.messages` (default: every topic except
        ``/link/*``, ``/pose``, ``/tf``). The replay inputs and ``/control/setpoint`` are always read.
    include_link : bool
        Also keep the ``/link/*`` topics.
    on_chunk : callable, optional
        ``on_chunk(run, offset)`` after each chunk (``offset``: bytes of the file read so far); it
        may take the calls and setpoints found so far by swapping ``run.calls`` / ``run.setpoints``
        for empty ones (the streaming replay does).

    Raises
    ------
    ReplayError
        Missing, empty or non-MCAP file, or no readable message at all.
    """
    p = Path(path)
    try:
        size = p.stat().st_size
    except FileNotFoundError:
        raise ReplayError(f"log file {p} not found") from None
    except OSError as exc:
        raise ReplayError(f"cannot read log file {p}: {exc.strerror or exc}") from None
    if p.is_dir():
        raise ReplayError(f"{p} is a directory, expected an .mcap log file")
    if size == 0:
        raise ReplayError(f"{p} is empty (0 bytes): not an MCAP log")
    if keep_topics is not None:
        wanted = set(keep_topics)

        def keep(t: str) -> bool:
            return t in wanted or (include_link and t.startswith("/link/"))
    else:
        def keep(t: str) -> bool:
            return _default_keep(t) or (include_link and t.startswith("/link/"))

    run = RecordedRun(path=p)
    sc = _Scanner(run, keep)
    sc.on_chunk = on_chunk
    complete = False
    error: str | None = None
    try:
        with open(p, "rb") as f:
            buf = f.read()
    except OSError as exc:
        raise ReplayError(f"cannot read log file {p}: {exc.strerror or exc}") from None
    if not buf.startswith(_MAGIC):
        raise ReplayError(f"{p} is not an MCAP file (bad magic bytes)")
    sc.summary_channels(buf)
    try:
        with quiet_gc():
            off, complete = sc.records(buf, len(_MAGIC), len(buf), top=True)
        if not complete and off < len(buf):
            error = f"incomplete record at byte {off} of {len(buf)}"
    except ReplayError:
        raise
    except Exception as exc:  # noqa: BLE001 (zstd/lz4/struct errors: a damaged tail; keep what was read)
        error = f"{type(exc).__name__}: {exc}"
    run.topic_counts = {sc.topic_of.get(cid, f"<channel {cid}>"): n for cid, n in sc.counts.items() if n}
    run.t_first_ns, run.t_last_ns = sc.t_min, sc.t_max
    if not complete:
        run.truncated = True
        if sc.n_messages == 0:
            raise ReplayError(f"{p}: no readable message (truncated or damaged MCAP: {error or 'no data'})")
        run.notice = f"log truncated after {run.duration_s:.1f} s; replaying the readable part"
    return run


# ============================================================================ config
def _merge(dst: dict[str, Any], src: dict[str, Any]) -> None:
    for k, v in src.items():
        if isinstance(v, dict) and isinstance(dst.get(k), dict):
            _merge(dst[k], v)
        else:
            dst[k] = v


def _flat(d: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(d, dict):
        out: dict[str, Any] = {}
        for k, v in d.items():
            out.update(_flat(v, f"{prefix}.{k}" if prefix else str(k)))
        return out
    return {prefix: d}


def build_config(run: RecordedRun, overrides: dict[str, Any] | None = None,
                 config_file: str | Path | None = None) -> tuple[Any, bool, list[str]]:
    """``(AppConfig, rc_enabled, changed keys)`` for a replay of ``run``.

    The recorded ``config_json`` is the base; ``config_file`` (TOML) is merged over it (so a file
    with just ``[controller]`` changes is a what-if), then the dotted ``overrides``. The special
    override ``rc_enabled`` (true/false) switches the robust compensator.
    """
    from companion.config import AppConfig, from_dict, read_toml_file, set_dotted, to_dict
    meta = run.metadata.get("config_json")
    if meta is not None and "config" in meta:
        try:
            base = json.loads(meta["config"])
        except ValueError as exc:
            raise ReplayError(f"{run.path}: config_json metadata is not JSON ({exc})") from None
    elif config_file is not None:
        base = {}
    else:
        raise ReplayError(f"{run.path}: no config_json metadata in the log "
                          "(not recorded by companion fly/demo?); pass --config FILE")
    data = copy.deepcopy(base)
    if config_file is not None:
        _merge(data, read_toml_file(config_file))
    ov = dict(overrides or {})
    rec_rc = run.rc_enabled
    rc = True if rec_rc is None else rec_rc
    changed: list[str] = []
    if "rc_enabled" in ov:
        v = ov.pop("rc_enabled")
        if isinstance(v, str):
            v = v.strip().lower() in ("true", "1", "yes", "on")
        if not isinstance(v, bool):
            raise ConfigError(f"rc_enabled = {v!r}: expected true or false")
        if v != rc:
            changed.append("rc_enabled")
        rc = v
    for k, v in ov.items():
        set_dotted(data, k, v)
    cfg = from_dict(AppConfig, data)
    if not ov and config_file is None:
        return cfg, rc, changed          # the recorded configuration itself: nothing else changed
    try:
        base_flat = _flat(to_dict(from_dict(AppConfig, base))) if base else {}
    except ConfigError:
        base_flat = {}
    new_flat = _flat(to_dict(cfg))
    for k, v in new_flat.items():
        old = base_flat.get(k, _MISSING)
        same = old == v or (isinstance(v, float) and isinstance(old, float) and v != v and old != old)
        if not same:
            changed.append(k)
    return cfg, rc, changed


_MISSING = object()


# ============================================================================ replay
@dataclass
class ReplayReport:
    """Outcome of :func:`replay`. :meth:`to_dict` is the ``--json`` object."""

    ticks: int = 0
    compared_ticks: int = 0
    max_setpoint_abs_diff: float = 0.0
    field_max_abs_diff: dict[str, float] = field(default_factory=dict)
    field_rms_diff: dict[str, float] = field(default_factory=dict)
    differing_ticks: int = 0
    first_difference_t_s: float | None = None
    missing_setpoints: int = 0      # recorded a setpoint, the replay produced none
    extra_setpoints: int = 0        # the replay produced a setpoint where none was recorded
    phase_mismatches: int = 0
    identical: bool = False
    what_if: bool = False
    changed_keys: list[str] = field(default_factory=list)
    rc_enabled: bool = True
    truncated: bool = False
    notice: str | None = None
    samples: int = 0
    commands: int = 0
    command_errors: list[str] = field(default_factory=list)
    bad_samples: int = 0
    recorder_dropped: int | None = None
    same_code: bool | None = None   # companion sources identical to the recording's (None: unknown)
    final_phase: str | None = None
    fault: str | None = None
    recorded_touchdown: dict[str, Any] = field(default_factory=dict)
    replayed_touchdown: dict[str, Any] = field(default_factory=dict)
    touchdown_change: dict[str, Any] = field(default_factory=dict)
    flight_s: float = 0.0
    wall_s: float = 0.0
    rtf: float = 0.0
    parallel_read: bool = False     # the log was read by a forked process while the core replayed
    trace: dict[str, np.ndarray] = field(default_factory=dict, repr=False)

    def to_dict(self) -> dict[str, Any]:
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "trace"}
        return _json_safe(d)


def _json_safe(v: Any) -> Any:
    if isinstance(v, dict):
        return {str(k): _json_safe(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_json_safe(x) for x in v]
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, (np.floating, np.integer)):
        return _json_safe(v.item())
    return v


def reference_key(names: Iterable[str], channel: str) -> str | None:
    """Name of the reference field of ``channel`` among ``/control/diag`` field names.

    The controller writes ``y_ref_<channel>`` (height m; roll, pitch, yaw rad); ``ref_height_m`` /
    ``ref_<channel>_rad`` are accepted too.
    """
    names = set(names)
    unit = "m" if channel == "height" else "rad"
    for k in (f"y_ref_{channel}", f"ref_{channel}_{unit}", f"y_ref.{channel}"):
        if k in names:
            return k
    return None


def _touchdown(t_ns: int | None, est: dict[str, Any] | None, diag: dict[str, Any] | None,
               t0_s: float | None, tf_s: float | None) -> dict[str, Any]:
    """Predicted touchdown at the last landing tick: estimate vs reference per channel."""
    out: dict[str, Any] = {"t0_s": t0_s, "tf_s": tf_s,
                           "last_landing_tick_s": None if t_ns is None else t_ns * 1e-9}
    if est is None:
        return out
    diag = diag or {}
    for ch, est_key, ref_name in (("height", "height_m", "ref_height_m"),
                                  ("roll", "roll_rad", "ref_roll_rad"),
                                  ("pitch", "pitch_rad", "ref_pitch_rad")):
        e = _num(est.get(est_key))
        rk = reference_key(diag, ch)
        r = _num(diag.get(rk)) if rk else math.nan
        ref_key = ref_name
        out[est_key] = e
        out[ref_key] = r
        unit = "m" if ch == "height" else "rad"
        out[f"{ch}_error_{unit}"] = e - r if math.isfinite(e) and math.isfinite(r) else None
    out["vz_up_m_s"] = _num(est.get("vz_up_m_s"))
    return out


def _estimate_dict(e: Any) -> dict[str, Any]:
    return {"height_m": e.height_m, "roll_rad": e.roll_rad, "pitch_rad": e.pitch_rad,
            "vz_up_m_s": e.vz_up_m_s}


class _Progress:
    def __init__(self, total: int, enabled: bool, stream: Any = None, unit: str = "calls") -> None:
        self.total = max(1, total)
        self.unit = unit
        self.enabled = enabled
        self.stream = stream or sys.stderr
        self.t0 = time.monotonic()
        self.last = self.t0
        self.shown = False
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())

    def update(self, done: int) -> None:
        now = time.monotonic()
        if now - self.last < PROGRESS_INTERVAL_S:
            return
        self.last = now
        self.shown = True
        end = "\r" if self.tty else "\n"
        print(f"replay: {100.0 * done / self.total:5.1f}% ({done}/{self.total} {self.unit})", end=end,
              file=self.stream, flush=True)

    def finish(self) -> None:
        if self.enabled and self.shown:
            print(f"replay: 100.0% ({self.total}/{self.total} {self.unit})", file=self.stream, flush=True)


class _Driver:
    """A fresh :class:`FlightCore` re-driven with recorded calls; per-tick outputs kept for the comparison.

    :meth:`feed` takes calls in log order (any number of batches), :meth:`finish` compares the
    replayed setpoints with the recorded ones. Used whole by :func:`replay` and batch by batch by
    :func:`companion.recording.parallel_replay.replay_log` (reading overlapped with the replay).
    """

    def __init__(self, run: RecordedRun, config_overrides: dict[str, Any] | None,
                 config_file: str | Path | None) -> None:
        from companion.core import FlightCore, Phase
        cfg, rc, changed = build_config(run, config_overrides, config_file)
        try:
            self.core = FlightCore(cfg, rc_enabled=rc)
        except ImportError as exc:
            raise ReplayError(f"cannot build the flight core: {exc}") from None
        self.rep = ReplayReport(what_if=bool(changed), changed_keys=changed, rc_enabled=rc)
        self.tick_t: list[int] = []
        self.tick_sp: list[Any] = []           # RateThrustSetpoint or None
        self.tick_phase: list[Any] = []
        self.last_landing: tuple[int, Any] | None = None  # (t_ns, TickResult): diag flattened once, at the end
        self._landing = Phase.LANDING
        self.done = 0                           # calls fed

    def feed(self, calls: list[tuple[int, int, Any]], prog: "_Progress | None" = None) -> None:
        rep, core = self.rep, self.core
        on_sample, tick, command = core.on_sample, core.tick, core.command
        t_app, sp_app, ph_app = self.tick_t.append, self.tick_sp.append, self.tick_phase.append
        landing = self._landing
        last_landing = self.last_landing
        samples = commands = ticks = 0
        for code, t_ns, payload in calls:
            if code == CALL_SAMPLE:
                on_sample(payload, t_ns)
                samples += 1
                continue
            if code == CALL_COMMAND:
                name, args = payload
                commands += 1
                try:
                    command(name, t_ns, **args)
                except (RuntimeError, ValueError, TypeError) as exc:
                    rep.command_errors.append(f"{name} at {t_ns * 1e-9:.3f} s: {exc}")
                continue
            res = tick(t_ns)
            ticks += 1
            t_app(t_ns)
            sp_app(res.setpoint)
            ph_app(res.phase)
            if res.phase is landing and res.estimate is not None:
                last_landing = (t_ns, res)
            if prog is not None and (ticks & 1023) == 0:
                prog.update(self.done + samples + commands + ticks)
        self.last_landing = last_landing
        rep.samples += samples
        rep.commands += commands
        rep.ticks += ticks
        self.done += samples + commands + ticks

    def finish(self, recorded: dict[int, list[tuple]], recorded_td: dict[str, Any]) -> ReplayReport:
        """Compare with the recorded setpoints (``{t_ns: [(4 values, phase), ...]}``)."""
        rep, core = self.rep, self.core
        used: dict[int, int] = {}
        nf = len(SETPOINT_FIELDS)
        t_list: list[int] = []
        sp_rep: list[Any] = []            # RateThrustSetpoint
        sp_rec: list[tuple] = []          # (4 values, phase); NaN values where none was recorded
        nan5 = (math.nan,) * nf + (None,)
        for t_ns, sp, phase in zip(self.tick_t, self.tick_sp, self.tick_phase):
            rl = recorded.get(t_ns)
            rec_sp = None
            if rl:
                k = used.get(t_ns, 0)
                if k < len(rl):
                    rec_sp = rl[k]
                    used[t_ns] = k + 1
            if sp is None:
                if rec_sp is not None:
                    rep.missing_setpoints += 1
                continue
            t_list.append(t_ns)
            sp_rep.append(sp)
            if rec_sp is None:
                rep.extra_setpoints += 1
                sp_rec.append(nan5)
                continue
            sp_rec.append(rec_sp)
            if rec_sp[nf] is not None and rec_sp[nf] != phase.value:
                rep.phase_mismatches += 1
        # the comparison, vectorized: |replayed - recorded| per field; NaN on both sides is equal,
        # NaN on one side is an infinite difference
        a = np.asarray(list(map(_SP_VALUES, sp_rep)), dtype=float).reshape(-1, nf)
        b = np.asarray(list(map(_REC_VALUES, sp_rec)), dtype=float).reshape(-1, nf)
        compared = np.fromiter((r is not nan5 for r in sp_rec), dtype=bool, count=len(sp_rec))
        rep.compared_ticks = int(compared.sum())
        with np.errstate(invalid="ignore"):
            d = np.where(a == b, 0.0, np.abs(a - b))      # (a == b also for equal infinities)
        an, bn = np.isnan(a), np.isnan(b)
        d[an & bn] = 0.0
        d[an ^ bn] = math.inf
        d[~compared] = 0.0
        fmax = d.max(axis=0).tolist() if len(d) else [0.0] * nf
        fsq = (d * d).sum(axis=0).tolist() if len(d) else [0.0] * nf
        differ = (d > 0.0).any(axis=1)
        rep.differing_ticks = int(differ.sum())
        if rep.differing_ticks:
            rep.first_difference_t_s = t_list[int(np.argmax(differ))] * 1e-9
        rep.field_max_abs_diff = dict(zip(SETPOINT_FIELDS, fmax))
        n = max(1, rep.compared_ticks)
        rep.field_rms_diff = {k: math.sqrt(s / n) for k, s in zip(SETPOINT_FIELDS, fsq)}
        rep.max_setpoint_abs_diff = max(fmax) if fmax else 0.0
        rep.identical = (rep.max_setpoint_abs_diff == 0.0 and rep.missing_setpoints == 0
                         and rep.extra_setpoints == 0 and rep.phase_mismatches == 0)
        rep.final_phase = core.phase.value
        rep.fault = core.fault
        if self.tick_t:
            rep.flight_s = (self.tick_t[-1] - self.tick_t[0]) * 1e-9
        rep.trace = {"t_s": np.asarray(t_list, dtype=float) * 1e-9, "replayed": a, "recorded": b}
        # predicted touchdown, replayed and recorded
        if self.last_landing is not None:
            t_ns, res = self.last_landing
            rep.replayed_touchdown = _touchdown(t_ns, _estimate_dict(res.estimate), res.diag,
                                                core.t0_s, core.tf_s)
        else:
            rep.replayed_touchdown = _touchdown(None, None, None, core.t0_s, core.tf_s)
        rep.recorded_touchdown = recorded_td
        rep.touchdown_change = {}
        for k, v in rep.replayed_touchdown.items():
            o = rep.recorded_touchdown.get(k)
            if isinstance(v, (int, float)) and isinstance(o, (int, float)) and math.isfinite(v - o):
                rep.touchdown_change[k] = v - o
        return rep


def before_last_tick(calls: list[tuple[int, int, Any]]) -> list[tuple[int, int, Any]]:
    """The calls before the last tick (a truncated log: that tick's outputs may be cut off mid-way,
    so it is not replayed)."""
    last = max(i for i, c in enumerate(calls) if c[0] == CALL_TICK)
    return calls[:last]


def no_ticks_error(run: RecordedRun) -> ReplayError:
    present = ", ".join(run.topics[:8]) or "none"
    return ReplayError(f"{run.path}: no /core/tick messages to replay (topics: {present})")


def replay(run: RecordedRun, config_overrides: dict[str, Any] | None = None, *,
           config_file: str | Path | None = None, progress: bool = False) -> ReplayReport:
    """Re-drive a fresh FlightCore with the recorded calls and compare the setpoints.

    Parameters
    ----------
    run : RecordedRun
        From :func:`read_log`.
    config_overrides : dict, optional
        Dotted keys (``{"controller.rc_f_roll": 30}``) applied over the recorded configuration;
        ``rc_enabled`` switches the robust compensator. Any change makes this a what-if run.
    config_file : path, optional
        TOML merged over the recorded configuration before the overrides.
    progress : bool
        Print a rate-limited ``%`` line on stderr.

    Raises
    ------
    ReplayError
        No replay inputs in the log, or the core cannot be built.
    ConfigError
        A bad override or config file.
    """
    if not any(c[0] == CALL_TICK for c in run.calls):
        raise no_ticks_error(run)
    drv = _Driver(run, config_overrides, config_file)
    calls = before_last_tick(run.calls) if run.truncated else run.calls
    rep = drv.rep
    rep.truncated, rep.notice, rep.bad_samples = run.truncated, run.notice, run.bad_samples
    rep.recorder_dropped, rep.same_code = run.recorder_dropped, same_code(run)
    prog = _Progress(len(calls), progress)
    wall0 = time.perf_counter()
    with quiet_gc():
        drv.feed(calls, prog if progress else None)
        rep.wall_s = time.perf_counter() - wall0
        prog.finish()
        drv.finish(run.setpoints, recorded_touchdown(run))
    rep.rtf = rep.flight_s / rep.wall_s if rep.wall_s > 0 else math.inf
    return rep


def same_code(run: RecordedRun) -> bool | None:
    """Whether the running ``companion`` sources are those the log was recorded with."""
    rec = run.metadata.get("run", {}).get("source_sha256")
    if not rec:
        return None
    from companion.recording.mcap_recorder import source_digest
    return source_digest() == rec


def recorded_touchdown(run: RecordedRun) -> dict[str, Any]:
    """The predicted touchdown of the recorded run (last tick whose setpoint phase was landing)."""
    t_land = None
    for t_ns in sorted(run.setpoints):
        if any(sp[-1] == "landing" for sp in run.setpoints[t_ns]):
            t_land = t_ns
    t0 = next((c[1] * 1e-9 for c in run.calls if c[0] == CALL_COMMAND and c[2][0] == "land"), None)
    tf = None
    if t0 is not None:
        try:
            dur = json.loads(run.metadata["config_json"]["config"])["mission"]["landing_duration_s"]
            tf = t0 + float(dur)
        except (KeyError, ValueError, TypeError):
            tf = None
    if t_land is None:
        return _touchdown(None, None, None, t0, tf)
    return _touchdown(t_land, run.message_at("/estimate", t_land), run.message_at("/control/diag", t_land),
                      t0, tf)


# ============================================================================ CLI entry points
class _ArgError(Exception):
    pass


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:    # one line, no usage dump, no SystemExit
        raise _ArgError(message)


def _fmt(v: Any, scale: float = 1.0, spec: str = ".6g") -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "—"
    return format(v * scale, spec)


def _print_human(rep: ReplayReport, run: RecordedRun) -> None:
    print(f"replayed {rep.ticks} ticks ({rep.samples} samples, {rep.commands} commands) of "
          f"{rep.flight_s:.1f} s of flight in {rep.wall_s:.2f} s ({rep.rtf:.0f}x real time)")
    if rep.what_if:
        print(f"what-if: changed {', '.join(rep.changed_keys)} (open loop: the recorded motion is fed in)")
    if rep.identical:
        print(f"setpoints: bit-identical on all {rep.compared_ticks} compared ticks "
              f"(max |diff| = {rep.max_setpoint_abs_diff!r})")
    else:
        if rep.same_code is False and not rep.what_if:
            print("note: the companion sources changed since this log was recorded "
                  "(source_sha256 differs): differences may come from the code, not the run")
        print(f"setpoints: {rep.differing_ticks} of {rep.compared_ticks} compared ticks differ"
              + (f", first at {rep.first_difference_t_s:.3f} s" if rep.first_difference_t_s is not None else ""))
        print(f"  {'field':<18} {'max |diff|':>12} {'rms diff':>12}")
        for k in SETPOINT_FIELDS:
            print(f"  {k:<18} {_fmt(rep.field_max_abs_diff.get(k)):>12} {_fmt(rep.field_rms_diff.get(k)):>12}")
        if rep.missing_setpoints or rep.extra_setpoints or rep.phase_mismatches:
            print(f"  setpoints recorded but not replayed: {rep.missing_setpoints}; replayed but not "
                  f"recorded: {rep.extra_setpoints}; phase mismatches: {rep.phase_mismatches}")
    a, b = rep.recorded_touchdown, rep.replayed_touchdown
    if a.get("last_landing_tick_s") is not None or b.get("last_landing_tick_s") is not None:
        print("predicted touchdown (last landing tick)   recorded      replayed")
        for key, label, scale, unit in (("tf_s", "tf", 1.0, "s"),
                                        ("height_m", "height estimate", 1e3, "mm"),
                                        ("ref_height_m", "height reference", 1e3, "mm"),
                                        ("height_error_m", "height error", 1e3, "mm"),
                                        ("roll_rad", "roll estimate", 180 / math.pi, "deg"),
                                        ("ref_roll_rad", "roll reference", 180 / math.pi, "deg"),
                                        ("roll_error_rad", "roll error", 180 / math.pi, "deg"),
                                        ("pitch_error_rad", "pitch error", 180 / math.pi, "deg")):
            print(f"  {label + ' (' + unit + ')':<38} {_fmt(a.get(key), scale, '.4f'):>10}    "
                  f"{_fmt(b.get(key), scale, '.4f'):>10}")
    print(f"final phase: {rep.final_phase}" + (f" (fault: {rep.fault})" if rep.fault else ""))
    for e in rep.command_errors[:5]:
        print(f"command error: {e}")


def main_replay(argv: list[str] | None = None) -> int:
    """``companion replay LOG.mcap [--config FILE] [--set key=value ...] [--json]``."""
    from companion.config import parse_override
    ap = _Parser(prog="companion replay", description=__doc__,
                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("log_file", metavar="LOG.mcap")
    ap.add_argument("--config", metavar="FILE", help="TOML merged over the recorded configuration")
    ap.add_argument("--set", metavar="KEY=VALUE", action="append", default=[],
                    help="override one recorded config value (what-if); rc_enabled=false switches RC off")
    ap.add_argument("--json", action="store_true", help="print one JSON object as the last line")
    ap.add_argument("--no-progress", action="store_true", help="no progress line on stderr")
    try:
        args = ap.parse_args(argv)
        overrides = dict(parse_override(s) for s in args.set)
        from companion.recording.parallel_replay import replay_log
        run, rep = replay_log(args.log_file, overrides, config_file=args.config,
                              progress=not args.no_progress)
        if run.notice:
            print(f"companion replay: {run.notice}", file=sys.stderr)
        if rep.recorder_dropped:
            print(f"companion replay: warning: the recorder dropped {rep.recorder_dropped} messages "
                  "during the run (queue full); the replay may diverge where inputs are missing",
                  file=sys.stderr)
    except _ArgError as exc:
        print(f"companion replay: {exc}", file=sys.stderr)
        return 2
    except SystemExit as exc:          # --help
        return int(exc.code or 0)
    except CompanionError as exc:
        print(f"companion replay: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:          # Ctrl-C: nothing half-written to clean up, no traceback
        print("companion replay: interrupted", file=sys.stderr)
        return 130
    _print_human(rep, run)
    if args.json:
        print(json.dumps(rep.to_dict()))
    return 0


def main_report(argv: list[str] | None = None) -> int:
    """``companion report LOG.mcap --out DIR``: PNG figures + summary.md."""
    ap = _Parser(prog="companion report", description="Figures and a Markdown summary from an MCAP log.")
    ap.add_argument("log_file", metavar="LOG.mcap")
    ap.add_argument("--out", metavar="DIR", required=True, help="output directory (created)")
    ap.add_argument("--no-replay", action="store_true", help="do not replay the log for the summary")
    try:
        args = ap.parse_args(argv)
        from companion.recording.report import make_report
        run = read_log(args.log_file)
        if run.notice:
            print(f"companion report: {run.notice}", file=sys.stderr)
        paths = make_report(run, args.out, do_replay=not args.no_replay)
    except _ArgError as exc:
        print(f"companion report: {exc}", file=sys.stderr)
        return 2
    except SystemExit as exc:
        return int(exc.code or 0)
    except CompanionError as exc:
        print(f"companion report: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"companion report: cannot write to {args.out}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    for p in paths:
        print(p)
    return 0
