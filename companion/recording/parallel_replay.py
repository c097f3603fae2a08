"""``companion replay`` end to end: the log read on one core while the flight core replays on the other.

:func:`replay_log` is :func:`~companion.recording.log_reader.read_log` followed by
:func:`~companion.recording.replay.replay`, with the reading (decompression, index walk, JSON
decoding) moved to a forked child process that streams the recorded calls to the parent chunk by
chunk. The parent re-drives the FlightCore as the calls arrive, so the reading is hidden behind
the replay instead of coming before it. The result is the same report (the same calls reach the
same core in the same order; tested against the sequential path).

Framing: a pipe of ``u32 length + marshal`` frames (marshal: the standard library's fastest
encoding of tuples of floats and ints, bit-exact, NaN payloads included). A sample travels as
``(t_ns, class index, field values)`` and is rebuilt with its dataclass constructor; a tick as a
bare int. Frames:

* ``("c", calls, setpoint items, metadata or None, file offset)`` — after each chunk;
* ``("end", info)`` — what :class:`RecordedRun` holds besides calls and setpoints, plus the
  recorded touchdown and drop count (computed in the child, which has the kept topics);
* ``("error", message)`` — the reader failed (missing, empty or foreign file...): a
  :class:`ReplayError` in the parent with that message.

The calls after the last tick seen so far are held back until the next tick arrives, so a
crash-truncated log is replayed up to the tick before its last one, as the sequential path does.
Without ``os.fork``, with other threads running (forking them is unsafe), or for a small file the
sequential path runs.
"""

from __future__ import annotations

import dataclasses
import gc
import marshal
import math
import operator
import os
import signal
import struct
import threading
import time
from pathlib import Path
from typing import Any, Iterable

from companion.recording.compare import ReplayReport, recorded_touchdown
from companion.recording.errors import ReplayError
from companion.recording.log_reader import (CALL_COMMAND, CALL_SAMPLE, CALL_TICK, REPLAY_KEEP_TOPICS,
                                            RecordedRun, quiet_gc, read_log, sample_classes)
from companion.recording.replay import Driver, Progress, before_last_tick, no_ticks_error, replay, same_code

__all__ = ["replay_log", "PARALLEL_MIN_BYTES"]

#: smaller logs are read and replayed in one process (a fork costs more than it hides)
PARALLEL_MIN_BYTES = 1 << 20
_LEN = struct.Struct("<I")
_F_SETPIPE_SZ = 1031           # fcntl command (Linux): a 1 MiB pipe, fewer wake-ups per frame


def _merge_setpoints(dst: dict[int, list[tuple]], items: Iterable[tuple[int, list[tuple]]]) -> None:
    """Add ``(t_ns, [setpoint, ...])`` items to ``dst`` (a deadline seen again extends its list)."""
    for t, lst in items:
        have = dst.get(t)
        if have is None:
            dst[t] = lst
        else:
            have.extend(lst)


def replay_log(path: str | Path, config_overrides: dict[str, Any] | None = None, *,
               config_file: str | Path | None = None, progress: bool = False,
               keep_topics: Iterable[str] = ("/recorder/stats",),
               parallel: bool | None = None) -> tuple[RecordedRun, ReplayReport]:
    """Read ``path`` and replay it (see :func:`~companion.recording.replay.replay`), overlapped.

    Parameters
    ----------
    path : str or Path
    config_overrides, config_file, progress
        As for :func:`~companion.recording.replay.replay`.
    keep_topics : iterable of str
        Non-input topics the returned run keeps (:meth:`RecordedRun.messages`).
    parallel : bool, optional
        Ask for (True) or forbid (False) the forked reader; default: for logs of at least
        :data:`PARALLEL_MIN_BYTES`. Without ``os.fork`` or with other threads alive it reads in
        this process anyway (``report.parallel_read`` says which).

    Returns
    -------
    (RecordedRun, ReplayReport)
        ``report.wall_s`` is the whole read + replay here (module imports before it excluded).

    Raises
    ------
    ReplayError, ConfigError
        As :func:`read_log` and :func:`replay` raise them.
    """
    p = Path(path)
    keep = tuple(keep_topics)
    try:
        size = p.stat().st_size if p.is_file() else 0
    except OSError:
        size = 0
    if size == 0:
        parallel = False                      # (missing, a directory, empty: read_log says which)
    elif parallel is None:
        parallel = size >= PARALLEL_MIN_BYTES
    if parallel and (not hasattr(os, "fork") or threading.active_count() > 1):
        parallel = False
    try:
        import companion.controller.pipeline  # noqa: F401,PLC0415 (~0.6 s of imports: not the replay's time)
    except ImportError:
        pass                                  # (building the core then says so, as a ReplayError)
    wall0 = time.perf_counter()
    if parallel:
        run, rep = _forked(p, size, keep, config_overrides, config_file, progress)
    else:
        run = read_log(p, keep_topics=tuple(dict.fromkeys(keep + REPLAY_KEEP_TOPICS)))
        rep = replay(run, config_overrides, config_file=config_file, progress=progress)
    rep.wall_s = time.perf_counter() - wall0
    rep.rtf = rep.flight_s / rep.wall_s if rep.wall_s > 0 else math.inf
    return run, rep


def _forked(p: Path, size: int, keep: tuple[str, ...], config_overrides: dict[str, Any] | None,
            config_file: str | Path | None, progress: bool) -> tuple[RecordedRun, ReplayReport]:
    """The reader forked, the replay here (see the module docstring)."""
    rfd, wfd = os.pipe()
    try:
        import fcntl
        fcntl.fcntl(wfd, _F_SETPIPE_SZ, 1 << 20)
    except (ImportError, OSError):
        pass
    pid = os.fork()
    if pid == 0:                                        # the reader
        code = 1
        try:
            os.close(rfd)
            signal.signal(signal.SIGINT, signal.SIG_DFL)   # Ctrl-C ends both at once
            _reader(p, keep, wfd)
            code = 0
        finally:
            os._exit(code)
    os.close(wfd)
    try:
        with quiet_gc():
            run, rep = _drive(p, size, os.fdopen(rfd, "rb", buffering=1 << 20), config_overrides,
                              config_file, progress)
    finally:
        try:
            os.kill(pid, signal.SIGKILL)                # done or failed: the reader has nothing left to say
        except ProcessLookupError:
            pass
        os.waitpid(pid, 0)
    rep.parallel_read = True
    return run, rep


# ----------------------------------------------------------------------------- child: read + send
class _Sender:
    def __init__(self, fd: int, keep: tuple[str, ...]) -> None:
        self.fd = fd
        self.keep = keep
        self.index = {cls: i for i, cls in enumerate(sample_classes())}
        self.getters: dict[type, Any] = {}
        self.all_sp: dict[int, list[tuple]] = {}
        self.land: list[tuple[int, int, Any]] = []     # the first "land" command (recorded touchdown)
        self.n_meta = 0

    def send(self, obj: Any) -> None:
        data = marshal.dumps(obj)
        view = memoryview(_LEN.pack(len(data)) + data)
        while view:
            view = view[os.write(self.fd, view):]

    def chunk(self, run: RecordedRun, offset: int) -> None:
        calls, run.calls = run.calls, []
        sps, run.setpoints = run.setpoints, {}
        _merge_setpoints(self.all_sp, sps.items())
        out: list[Any] = []
        add = out.append
        index, getters = self.index, self.getters
        for code, t, payload in calls:
            if code == CALL_TICK:
                add(t)
            elif code == CALL_SAMPLE:
                cls = type(payload)
                g = getters.get(cls)
                if g is None:
                    names = [f.name for f in dataclasses.fields(cls) if f.init]
                    g = getters[cls] = (index[cls], operator.attrgetter(*names) if len(names) > 1 else
                                        (lambda o, n=names[0]: (getattr(o, n),)))
                add((t, g[0], g[1](payload)))
            else:
                if not self.land and payload[0] == "land":
                    self.land.append((code, t, payload))
                add((t, -1, payload))
        meta = None
        if len(run.metadata) != self.n_meta:
            meta, self.n_meta = run.metadata, len(run.metadata)
        self.send(("c", out, list(sps.items()), meta, offset))

    def end(self, run: RecordedRun) -> None:
        self.chunk(run, -1)                              # top-level messages after the last chunk
        run.setpoints, run.calls = self.all_sp, self.land
        info = {"truncated": run.truncated, "notice": run.notice, "t_first_ns": run.t_first_ns,
                "t_last_ns": run.t_last_ns, "bad_samples": run.bad_samples, "library": run.library,
                "topic_counts": run.topic_counts, "metadata": run.metadata,
                "attachments": run.attachments, "recorder_dropped": run.recorder_dropped,
                "recorded_touchdown": recorded_touchdown(run),
                "raw": {t: run.raw[t] for t in self.keep if t in run.raw}}
        self.send(("end", info))


def _reader(path: Path, keep: tuple[str, ...], fd: int) -> None:
    snd = _Sender(fd, keep)
    gc.disable()                       # (see quiet_gc; this process ends after the read)
    try:
        run = read_log(path, keep_topics=tuple(dict.fromkeys(keep + REPLAY_KEEP_TOPICS)), on_chunk=snd.chunk)
    except ReplayError as exc:
        snd.send(("error", str(exc)))
        return
    except Exception as exc:  # noqa: BLE001 (a reader bug must still reach the parent as a message)
        snd.send(("error", f"{path}: log reader failed: {type(exc).__name__}: {exc}"))
        return
    snd.end(run)


# ----------------------------------------------------------------------------- parent: receive + replay
def _frames(f: Any, path: Path) -> Any:
    while True:
        head = f.read(4)
        if len(head) < 4:
            raise ReplayError(f"{path}: the log reader process ended without a result")
        (n,) = _LEN.unpack(head)
        data = f.read(n)
        if len(data) < n:
            raise ReplayError(f"{path}: the log reader process ended without a result")
        yield marshal.loads(data)


def _drive(path: Path, size: int, f: Any, overrides: dict[str, Any] | None, config_file: str | Path | None,
           progress: bool) -> tuple[RecordedRun, ReplayReport]:
    classes = sample_classes()
    run = RecordedRun(path=path)
    calls = run.calls
    setpoints = run.setpoints
    drv: Driver | None = None
    held: list[tuple[int, int, Any]] = []               # calls from the last tick seen on
    prog = Progress(size, progress, unit="bytes")
    seen_tick = False
    with f:
        for frame in _frames(f, path):
            kind = frame[0]
            if kind == "error":
                raise ReplayError(frame[1])
            if kind == "end":
                info = frame[1]
                break
            _, compact, sps, meta, offset = frame
            if meta is not None:
                run.metadata = meta
            new: list[tuple[int, int, Any]] = []
            add = new.append
            last = -1
            for c in compact:
                if type(c) is int:
                    last = len(new)
                    add((CALL_TICK, c, None))
                else:
                    t, k, v = c
                    add((CALL_SAMPLE, t, classes[k](*v)) if k >= 0 else (CALL_COMMAND, t, v))
            calls.extend(new)
            _merge_setpoints(setpoints, sps)
            if last >= 0:
                seen_tick = True
                if drv is None and "config_json" in run.metadata:    # (else: build it at the end)
                    drv = Driver(run, overrides, config_file)
            if last >= 0 and drv is not None:
                drv.feed(held)
                drv.feed(new[:last])
                held = new[last:]
            else:
                held.extend(new)
            if progress and offset > 0:
                prog.update(offset)
    run.truncated, run.notice = info["truncated"], info["notice"]
    run.t_first_ns, run.t_last_ns = info["t_first_ns"], info["t_last_ns"]
    run.bad_samples, run.library = info["bad_samples"], info["library"]
    run.topic_counts, run.metadata, run.attachments = info["topic_counts"], info["metadata"], info["attachments"]
    run.raw.update(info["raw"])
    if not seen_tick:
        raise no_ticks_error(run)
    if drv is None:
        drv = Driver(run, overrides, config_file)
    drv.feed(before_last_tick(held) if run.truncated else held)
    rep = drv.rep
    rep.truncated, rep.notice, rep.bad_samples = run.truncated, run.notice, run.bad_samples
    rep.recorder_dropped, rep.same_code = info["recorder_dropped"], same_code(run)
    prog.finish()
    drv.finish(setpoints, info["recorded_touchdown"])
    return run, rep
