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
import json
import math
import sys
from typing import Any

from companion.errors import CompanionError
from companion.recording.compare import SETPOINT_FIELDS, ReplayReport
from companion.recording.log_reader import RecordedRun, read_log
from companion.recording.parallel_replay import replay_log
from companion.recording.report import make_report

__all__ = ["main_replay", "main_report"]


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
    """``companion report LOG.mcap --out DIR [--ulog PX4.ulg]``: PNG figures + summary.md (+ px4.json)."""
    ap = _Parser(prog="companion report", description="Figures and a Markdown summary from an MCAP log.")
    ap.add_argument("log_file", metavar="LOG.mcap")
    ap.add_argument("--out", metavar="DIR", required=True, help="output directory (created)")
    ap.add_argument("--no-replay", action="store_true", help="do not replay the log for the summary")
    ap.add_argument("--ulog", metavar="PX4.ulg", help="PX4's ULog of the same flight: aligned to the "
                    "companion's clock, its figures and px4_* metrics added (px4.json)")
    try:
        args = ap.parse_args(argv)
        extra = None
        if args.ulog:
            from companion.recording.report_px4 import px4_section
            from companion.recording.ulog_align import load_ulog
            extra = px4_section(load_ulog(args.ulog))
        run = read_log(args.log_file, include_link=extra is not None)
        if run.notice:
            print(f"companion report: {run.notice}", file=sys.stderr)
        paths = make_report(run, args.out, do_replay=not args.no_replay, extra=extra)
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
