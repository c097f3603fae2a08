"""Re-drive a fresh :class:`~companion.core.FlightCore` with the calls of a recorded log.

:func:`replay` rebuilds the configuration from the log (:mod:`~companion.recording.replay_config`),
creates a new core and re-issues, in log order, every recorded ``/core/sample``, ``/core/command``
and ``/core/tick`` call. Each tick's setpoint is compared with the recorded ``/control/setpoint``
of the same ``t_ns`` (:mod:`~companion.recording.compare`). With no overrides a lockstep run
replays bit-identically (``max_setpoint_abs_diff == 0.0``); with overrides it is a what-if run on
the same inputs. The replay is open loop: the recorded vehicle motion is fed in, so it does not
react to changed setpoints.

This module is also the replay's API in one place: it re-exports the reader's and the report's
names (:func:`read_log`, :class:`RecordedRun`, :class:`ReplayReport`, ...).
"""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path
from typing import Any

from companion.recording.compare import (SETPOINT_FIELDS, ReplayReport, compare_setpoints, estimate_dict,
                                         recorded_touchdown, reference_key, touchdown, touchdown_change)
from companion.recording.errors import ReplayError
from companion.recording.log_reader import (CALL_COMMAND, CALL_SAMPLE, CALL_TICK, REPLAY_INPUT_TOPICS,
                                            REPLAY_KEEP_TOPICS, RecordedRun, quiet_gc, read_log,
                                            sample_classes)
from companion.recording.provenance import source_digest
from companion.recording.replay_config import build_config

__all__ = ["ReplayError", "RecordedRun", "ReplayReport", "read_log", "replay", "build_config",
           "reference_key", "recorded_touchdown", "Driver", "Progress", "same_code",
           "before_last_tick", "no_ticks_error", "quiet_gc", "sample_classes", "CALL_SAMPLE",
           "CALL_COMMAND", "CALL_TICK", "REPLAY_INPUT_TOPICS", "REPLAY_KEEP_TOPICS", "SETPOINT_FIELDS",
           "PROGRESS_INTERVAL_S"]

#: seconds between two progress lines of a long replay
PROGRESS_INTERVAL_S = 1.0


class Progress:
    """A rate-limited ``replay: NN.N% (done/total unit)`` line on stderr (``\\r`` on a terminal)."""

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


class Driver:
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

    def feed(self, calls: list[tuple[int, int, Any]], prog: Progress | None = None) -> None:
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
        """Compare with the recorded setpoints (``{t_ns: [(4 values, phase), ...]}``) and the
        recorded touchdown; the report, complete."""
        rep, core = self.rep, self.core
        compare_setpoints(rep, self.tick_t, self.tick_sp, self.tick_phase, recorded)
        rep.final_phase = core.phase.value
        rep.fault = core.fault
        if self.tick_t:
            rep.flight_s = (self.tick_t[-1] - self.tick_t[0]) * 1e-9
        # predicted touchdown, replayed and recorded
        if self.last_landing is not None:
            t_ns, res = self.last_landing
            rep.replayed_touchdown = touchdown(t_ns, estimate_dict(res.estimate), res.diag,
                                               core.t0_s, core.tf_s)
        else:
            rep.replayed_touchdown = touchdown(None, None, None, core.t0_s, core.tf_s)
        rep.recorded_touchdown = recorded_td
        rep.touchdown_change = touchdown_change(rep.replayed_touchdown, rep.recorded_touchdown)
        return rep


def before_last_tick(calls: list[tuple[int, int, Any]]) -> list[tuple[int, int, Any]]:
    """The calls before the last tick (a truncated log: that tick's outputs may be cut off mid-way,
    so it is not replayed)."""
    last = max(i for i, c in enumerate(calls) if c[0] == CALL_TICK)
    return calls[:last]


def no_ticks_error(run: RecordedRun) -> ReplayError:
    """The error of a log without a tick to replay (names the topics it has)."""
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
    drv = Driver(run, config_overrides, config_file)
    calls = before_last_tick(run.calls) if run.truncated else run.calls
    rep = drv.rep
    rep.truncated, rep.notice, rep.bad_samples = run.truncated, run.notice, run.bad_samples
    rep.recorder_dropped, rep.same_code = run.recorder_dropped, same_code(run)
    prog = Progress(len(calls), progress)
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
    return source_digest() == rec

