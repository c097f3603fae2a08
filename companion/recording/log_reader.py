"""Read a recorded MCAP log (also a truncated one) into a :class:`RecordedRun`.

The replay inputs (``/core/sample``, ``/core/command``, ``/core/tick``) become the FlightCore calls
in log order, with each sample rebuilt as the dataclass the core saw; ``/control/setpoint`` becomes
the recorded setpoints by tick time; other kept topics stay undecoded until asked for.

Reading is robust to a log cut short by a crash (no summary, no footer, a partial last chunk): the
readable chunks are used and a notice says so. A missing, empty or foreign file raises
:class:`~companion.recording.errors.ReplayError` with a one-line message.
"""

from __future__ import annotations

import bisect
import contextlib
import dataclasses
import gc
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from companion.recording.errors import ReplayError
from companion.recording.jsonenc import NONFINITE_KEY, as_float, fast_loads, loads, restore_nonfinite
from companion.recording.mcap_scan import H_IGNORE, H_RAW, MAGIC, McapScanner

__all__ = ["RecordedRun", "read_log", "quiet_gc", "sample_classes", "sample_builders",
           "CALL_SAMPLE", "CALL_COMMAND", "CALL_TICK", "REPLAY_INPUT_TOPICS", "REPLAY_KEEP_TOPICS"]

REPLAY_INPUT_TOPICS = ("/core/sample", "/core/command", "/core/tick")
#: other topics a replay reads (recorded touchdown, drop count); ``read_log(keep_topics=...)``
REPLAY_KEEP_TOPICS = ("/estimate", "/control/diag", "/recorder/stats")
CALL_SAMPLE, CALL_COMMAND, CALL_TICK = 0, 1, 2
_H_SAMPLE, _H_COMMAND, _H_TICK, _H_SETPOINT = range(2, 6)
_DECODED = {"/core/sample": _H_SAMPLE, "/core/command": _H_COMMAND, "/core/tick": _H_TICK,
            "/control/setpoint": _H_SETPOINT}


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


# ============================================================================ the run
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
    raw: dict[str, list[tuple[int, bytes]]] = field(default_factory=dict, repr=False)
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
            for t, data in self.raw.get(topic, ()):
                try:
                    got.append((t, restore_nonfinite(loads(data))))
                except (ValueError, UnicodeDecodeError):
                    continue
            self._decoded[topic] = got
        return got

    def message_at(self, topic: str, t_ns: int) -> dict[str, Any] | None:
        """The last message of ``topic`` logged at exactly ``t_ns`` (undecoded search), or None."""
        raw = self.raw.get(topic)
        if not raw:
            return None
        i = bisect.bisect_right(raw, t_ns, key=lambda r: r[0]) - 1
        if i >= 0 and raw[i][0] == t_ns:
            try:
                return restore_nonfinite(loads(raw[i][1]))
            except ValueError:
                return None
        return None

    def series(self, topic: str, name: str) -> tuple[np.ndarray, np.ndarray]:
        """``(t_s, values)`` of one numeric field of a topic (missing/None/non-numeric → NaN)."""
        msgs = self.messages(topic)
        t = np.fromiter((m[0] for m in msgs), dtype=float, count=len(msgs)) * 1e-9
        v = np.fromiter((as_float(m[1].get(name)) for m in msgs), dtype=float, count=len(msgs))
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


def sample_classes() -> tuple[type, ...]:
    """The dataclasses of :mod:`companion.types` (what ``/core/sample`` carries), in name order."""
    from companion import types as t
    return tuple(cls for name in sorted(dir(t)) for cls in (getattr(t, name),)
                 if isinstance(cls, type) and dataclasses.is_dataclass(cls) and cls.__module__ == t.__name__)


def sample_builders() -> dict[str, Any]:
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


class _RunScanner(McapScanner):
    """:class:`McapScanner` that decodes the replay inputs and setpoints into a RecordedRun.

    The inputs of one chunk are decoded with one JSON call (orjson when installed).
    """

    def __init__(self, run: RecordedRun, keep: Any, on_chunk: Any = None) -> None:
        super().__init__(run.raw)
        self.run = run
        self.keep = keep                   # topic -> bool: store the raw payload
        self.builders = sample_builders()
        self._loads = fast_loads
        #: called after each chunk with (run, file offset reached); it may take ``run.calls`` and
        #: ``run.setpoints`` away (swap in empty ones): the scanner only appends to them
        self.chunk_callback = on_chunk

    def channel(self, cid: int, topic: str, encoding: str) -> None:
        if cid in self.handlers:
            return
        h = _DECODED.get(topic)
        if h is None:
            h = H_RAW if self.keep(topic) else H_IGNORE
        elif encoding != "json":
            raise ReplayError(f"{self.run.path}: topic {topic} is {encoding!r}-encoded, expected json "
                              "(not a slope-lander companion log?)")
        self.add_channel(cid, topic, h)

    def on_metadata(self, name: str, values: dict[str, str]) -> None:
        self.run.metadata[name] = values

    def on_attachment(self, name: str, media_type: str, data: bytes) -> None:
        self.run.attachments[name] = (media_type, data)

    def on_header(self, library: str) -> None:
        self.run.library = library

    def on_chunk(self, offset: int) -> None:
        if self.chunk_callback is not None:
            self.chunk_callback(self.run, offset)

    def decode(self, h: int, log_time: int, data: bytes) -> None:
        """A replay-input or setpoint message."""
        try:
            d = loads(bytes(data))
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
                if type(d) is dict and NONFINITE_KEY not in d:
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
            if NONFINITE_KEY in d:
                restore_nonfinite(d)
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
            if NONFINITE_KEY in d:
                restore_nonfinite(d)
            g = d.get
            sp = (g("roll_rate_rad_s"), g("pitch_rate_rad_s"), g("yaw_rate_rad_s"), g("thrust_norm"),
                  g("phase"))
            if not all(type(v) is float for v in sp[:4]):
                sp = tuple(as_float(v) for v in sp[:4]) + (sp[4],)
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
    sc = _RunScanner(run, keep, on_chunk)
    complete = False
    error: str | None = None
    try:
        with open(p, "rb") as f:
            buf = f.read()
    except OSError as exc:
        raise ReplayError(f"cannot read log file {p}: {exc.strerror or exc}") from None
    if not buf.startswith(MAGIC):
        raise ReplayError(f"{p} is not an MCAP file (bad magic bytes)")
    sc.summary_channels(buf)
    try:
        with quiet_gc():
            off, complete = sc.records(buf, len(MAGIC), len(buf), top=True)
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
