"""companion: land a PX4 quadrotor on a slope (LQT + robust compensator) from a companion computer.

Subcommands:
  fly       connect to PX4 and land (``--takeover`` from a hover, or take off first)
  identify  fly a short excitation in OFFBOARD, fit the vehicle and the link, write a config file
  demo      land on the built-in SITL in lockstep through real MAVLink bytes; prints a result table
  replay    re-run estimator and controller on a recorded MCAP log and compare setpoints
  report    figures and a Markdown summary from an MCAP log
  params    check / apply a firmware_params .params file over MAVLink
  config    print the default configuration (TOML)
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import os
import sys
from importlib.metadata import entry_points
from typing import Any, Callable

from companion.errors import CompanionError
from companion.signals import stop_on_signals

log = logging.getLogger("companion")

EXIT_OK, EXIT_FAILSAFE, EXIT_USAGE = 0, 1, 2

#: Entry-point group of extra sub-commands: each entry point is a ``register(subparsers)`` callable
#: that adds its parsers and sets ``handler`` (``args -> exit code``) or, for a command that parses
#: its own arguments, ``argv_handler`` (``argv after the command -> exit code``) as their defaults.
#: The test harness registers ``demo`` and ``campaign`` this way, so the product imports none of it.
COMMANDS_GROUP = "slope_lander.commands"

#: The harness's commands, named only to say what is missing in an install without the harness.
HARNESS_COMMANDS = ("demo", "campaign")


def add_common_config(p: argparse.ArgumentParser) -> None:
    """The options every flying sub-command takes (config, overrides, slope, log, live view)."""
    p.add_argument("--config", metavar="FILE", help="TOML configuration file")
    p.add_argument("--set", metavar="KEY=VALUE", action="append", default=[],
                   help="override one config value, e.g. --set controller.rc_f_roll=30 (repeatable)")
    p.add_argument("--slope-roll-deg", type=float, help="slope roll inclination (deg); overrides slope.roll_deg")
    p.add_argument("--slope-pitch-deg", type=float, help="slope pitch inclination (deg); overrides slope.pitch_deg")
    p.add_argument("--log", metavar="FILE", help="write an MCAP log of the run to FILE")
    p.add_argument("--foxglove", metavar="[HOST:]PORT",
                   help="live view: serve the log's channels to the Foxglove app over WebSocket "
                        "(e.g. 8765 on 127.0.0.1, or 0.0.0.0:8765; 0 = a free port); needs foxglove-sdk")
    p.add_argument("--log-level", default="WARNING", choices=["DEBUG", "INFO", "WARNING", "ERROR"])


def add_slope_source(p: argparse.ArgumentParser) -> None:
    """``--slope given|auto`` (``slope.source``) for the commands that land."""
    p.add_argument("--slope", choices=["given", "auto"],
                   help="given: land on --slope-roll-deg/--slope-pitch-deg; auto: survey the surface with the "
                        "rangefinder(s) first and land on the estimate (the given angles become the prior and "
                        "its bound, survey.prior_bound_deg); overrides slope.source")


def load_cfg(args: argparse.Namespace, extra: dict[str, Any] | None = None):
    """The configuration from :func:`add_common_config`'s options, then ``extra`` overrides."""
    from companion.config import load_config, parse_override
    overrides = dict(parse_override(s) for s in args.set)
    if args.slope_roll_deg is not None:
        overrides["slope.roll_deg"] = args.slope_roll_deg
    if args.slope_pitch_deg is not None:
        overrides["slope.pitch_deg"] = args.slope_pitch_deg
    if getattr(args, "no_lateral", False):
        overrides["controller.lateral_enabled"] = False
    if getattr(args, "slope", None) is not None:
        overrides["slope.source"] = args.slope
    overrides.update(extra or {})
    return load_config(args.config, overrides)


def build_parser() -> argparse.ArgumentParser:
    """The ``companion`` parser, with the sub-commands of the installed plugins (see :data:`COMMANDS_GROUP`)."""
    return _build_parser()[0]


def _build_parser() -> tuple[argparse.ArgumentParser, dict[str, argparse.ArgumentParser]]:
    """The parser and its sub-command parsers by name."""
    ap = argparse.ArgumentParser(prog="companion", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)

    fly = sub.add_parser("fly", help="connect to PX4 and land on the slope",
                         description="Connect to PX4, take over (or take off), land on the slope with "
                                     "LQT+RC in OFFBOARD (body rates + thrust), wait for disarm. Exit 0 "
                                     "after a landing and disarm, 1 with the reason otherwise.")
    fly.add_argument("--connect", metavar="URL", help="MAVSDK-style URL: serial:///dev/ttyAMA0:921600, "
                     "udpin://0.0.0.0:14540, udpout://host:port, tcpout://host:port (default from config)")
    fly.add_argument("--backend", choices=["pymavlink", "mavsdk"], help="link backend (default pymavlink)")
    fly.add_argument("--takeover", action="store_true",
                     help="the vehicle is already hovering above the slope: take over from there")
    fly.add_argument("--no-rc", action="store_true", help="disable the robust compensator (paper comparison)")
    fly.add_argument("--no-lateral", action="store_true",
                     help="the paper's height+attitude-only controller (no horizontal position channels)")
    fly.add_argument("--skip-param-check", action="store_true",
                     help="do not check the PX4 parameters the controller relies on (not for real flights)")
    add_slope_source(fly)
    fly.add_argument("--signing-key", metavar="FILE",
                     help="MAVLink 2 signing: FILE holds the 32-byte secret as 64 hex digits (mode 600); "
                          "sign everything sent, drop unsigned / wrongly signed / replayed input")
    add_common_config(fly)

    idf = sub.add_parser("identify", help="identify the vehicle and the link in flight; write a config file",
                         description="On the ground (rangefinder at rest), take off (or --takeover), then in "
                                     "OFFBOARD: hover, collective steps, rate doublets per axis, TIMESYNC; "
                                     "hand back to Hold; fit hover thrust, thrust and rate-loop lags, latency, "
                                     "noise and rest height; write them as a companion config. Exit 0 written, "
                                     "1 stopped or a fit refused (nothing written), 2 usage/config error.")
    idf.add_argument("--connect", metavar="URL", help="MAVSDK-style URL (default from config)")
    idf.add_argument("--out", metavar="vehicle.toml", required=True, help="the config file to write")
    idf.add_argument("--takeover", action="store_true",
                     help="the vehicle is already hovering: start from there (no ground measurement)")
    idf.add_argument("--report", metavar="DIR", help="write summary.json, summary.md and fit plots (PNG) to DIR")
    idf.add_argument("--skip-param-check", action="store_true",
                     help="do not check PX4's offboard-loss / forwarding parameters (not for real flights)")
    add_common_config(idf)
    for register in command_plugins():     # the harness's demo and campaign, when installed
        register(sub)

    rp = sub.add_parser("replay", help="re-run estimator and controller on a recorded MCAP log")
    rp.add_argument("log_file", metavar="LOG.mcap")
    rp.add_argument("--config", metavar="FILE")
    rp.add_argument("--set", metavar="KEY=VALUE", action="append", default=[])
    rp.add_argument("--json", action="store_true")
    rp.add_argument("--no-progress", action="store_true", help="no progress line on stderr")

    rep = sub.add_parser("report", help="figures and a Markdown summary from an MCAP log")
    rep.add_argument("log_file", metavar="LOG.mcap")
    rep.add_argument("--out", metavar="DIR", required=True)
    rep.add_argument("--no-replay", action="store_true")
    rep.add_argument("--ulog", metavar="PX4.ulg")

    pa = sub.add_parser("params", help="check or apply a PX4 .params file over MAVLink")
    pa.add_argument("action", choices=["check", "apply"])
    pa.add_argument("files", nargs="+", metavar="FILE")
    pa.add_argument("--connect", metavar="URL", required=True)
    pa.add_argument("--backend", choices=["pymavlink", "mavsdk"], default="pymavlink")

    cf = sub.add_parser("config", help="configuration helpers")
    cf.add_argument("--print-default", action="store_true", help="print the default configuration as TOML")
    cf.add_argument("--check", metavar="FILE", help="validate a configuration file")
    return ap, sub.choices


def command_plugins() -> list[Callable[[Any], None]]:
    """The ``register`` callables of the installed :data:`COMMANDS_GROUP` entry points (none
    without the harness); an entry point whose module is missing is skipped."""
    out = []
    for ep in entry_points(group=COMMANDS_GROUP):
        try:
            out.append(ep.load())
        except ModuleNotFoundError as exc:   # metadata left behind by an uninstalled package
            log.debug("sub-command plugin %s skipped: %s", ep.value, exc)
    return out


# ---------------------------------------------------------------------------- fly
async def _fly(args: argparse.Namespace) -> int:
    from companion.clock import MonotonicClock
    from companion.link.budget import budget_for_config
    from companion.link.factory import open_link
    from companion.mission import Mission, param_preflight

    extra: dict[str, Any] = {}
    if args.connect:
        extra["link.url"] = args.connect
    if args.backend:
        extra["link.backend"] = args.backend
    cfg = load_cfg(args, extra)
    clock = MonotonicClock()
    signing_kw: dict[str, Any] = {}
    if args.signing_key:
        from mavcommon.signing import signing_from_file
        signing_kw["signing"] = signing_from_file(args.signing_key, require=cfg.link.require_signing,
                                                  backend=cfg.link.backend)
        if cfg.link.backend == "pymavlink":
            signing_kw["lock_peer"] = cfg.link.lock_peer
    budget = budget_for_config(cfg, signed="signing" in signing_kw)
    if not budget.ok:
        print(f"companion fly: link budget: {budget.reason}", file=sys.stderr)
        return EXIT_USAGE
    print(budget.summary(), file=sys.stderr)
    live = open_live(args)
    rec = open_recorder(args.log, cfg, live=live, metadata={
        "command": "fly", "url": cfg.link.url, "backend": cfg.link.backend,
        "slope_roll_deg": cfg.slope.roll_deg, "slope_pitch_deg": cfg.slope.pitch_deg,
        "takeover": args.takeover, "rc_enabled": not args.no_rc})
    rec.metadata("link_budget", {"summary": budget.summary(), "json": json.dumps(budget.to_dict())})
    link = open_link(cfg.link.url, backend=cfg.link.backend, clock=clock,
                     sysid=cfg.link.sysid, compid=cfg.link.compid, stream_rates=budget.stream_rates,
                     heartbeat_timeout_s=cfg.link.heartbeat_timeout_s, **signing_kw)
    stop = asyncio.Event()
    mission = Mission(cfg, link, clock, recorder=rec, rc_enabled=not args.no_rc, stop=stop)
    stop_on_signals(stop)
    try:
        if not args.skip_param_check:
            mission.preflight_hook = param_preflight
        res = await mission.run(takeover=args.takeover)
    except asyncio.CancelledError:
        print("stopped now (second Ctrl-C)", file=sys.stderr)
        return EXIT_FAILSAFE
    finally:
        await link.close()
        rec.close()
        if live is not None:
            live.stop()
    if res.ok:
        print(f"landed and disarmed (loop: {res.loop.ticks} ticks, {res.loop.missed} missed)")
        return EXIT_OK
    print(f"companion fly: {res.reason}", file=sys.stderr)
    return EXIT_FAILSAFE


def open_live(args: argparse.Namespace) -> Any:
    """The ``--foxglove`` live view (a running server), or None. LiveViewError: one-line reason."""
    spec = getattr(args, "foxglove", None)
    if spec is None:
        return None
    from companion.recording.foxglove_live import open_live
    live = open_live(spec)
    print(f"foxglove live view: {live.url} (Foxglove app: Open connection -> Foxglove WebSocket)",
          file=sys.stderr)
    return live


def open_recorder(path: str | None, cfg, *, lockstep: bool = False, live: Any = None,
                   metadata: dict[str, Any] | None = None, params_files: list[str] | None = None) -> Any:
    """An MCAP recorder (or a null one without ``--log`` and ``--foxglove``), with the run's
    metadata, the params files as attachments, and the text log forwarded to ``/log``. With a
    ``live`` view (see :func:`open_live`) the same channels also go to the Foxglove app; without
    ``path`` only there.

    In lockstep nothing waits on the wall clock, so the recorder blocks instead of dropping when
    its queue is full (a demo log is complete), and it encodes inline instead of in a writer
    thread (the thread only costs GIL hand-overs there).
    """
    from companion.recording.base import NullRecorder
    if not path and live is None:
        return NullRecorder()
    from companion.recording.log_handler import McapLogHandler
    from companion.recording.mcap_recorder import McapRecorder
    rec = McapRecorder(path or None, block_when_full=lockstep, threaded=not lockstep, live=live,
                       run_metadata={k: str(v) for k, v in (metadata or {}).items()})
    for f in params_files or []:
        try:
            with open(f, "rb") as fh:
                data = fh.read()
        except OSError:
            continue
        rec.attach(os.path.basename(f), "text/plain", data)
    handler = McapLogHandler(rec)
    logging.getLogger().addHandler(handler)
    orig_close = rec.close

    def close() -> None:
        logging.getLogger().removeHandler(handler)
        orig_close()
    rec.close = close  # type: ignore[method-assign]
    return rec


# ------------------------------------------------------------------------- params
async def _params(args: argparse.Namespace) -> int:
    from companion.clock import MonotonicClock
    from companion.link.factory import open_link
    from companion.params_tool import apply_params, check_params, format_diff_table
    from companion.px4params import load_params_files

    entries = list(load_params_files(args.files).values())
    link = open_link(args.connect, backend=args.backend, clock=MonotonicClock())
    try:
        await link.start(timeout_s=20.0)
        diffs = await (check_params(link, entries) if args.action == "check" else apply_params(link, entries))
    finally:
        await link.close()
    print(format_diff_table(diffs))
    return EXIT_OK if all(d.ok for d in diffs) else EXIT_FAILSAFE


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    # the LQT plan's small matrix work is slower with a BLAS thread pool on a 2-4 core companion
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    ap, commands = _build_parser()
    if argv and argv[0] in HARNESS_COMMANDS and argv[0] not in commands:
        print(f"companion {argv[0]}: the test harness is not installed (it comes with the slope-lander "
              "source: pip install -e .)", file=sys.stderr)
        return EXIT_USAGE
    argv_handler = commands[argv[0]].get_default("argv_handler") if argv and argv[0] in commands else None
    if argv_handler is not None:
        return argv_handler(argv[1:])
    args = ap.parse_args(argv)
    logging.basicConfig(level=getattr(args, "log_level", "WARNING"),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        if args.cmd == "fly":
            return asyncio.run(_fly(args))
        if args.cmd == "identify":
            from companion.identify.run import identify_main
            extra = {"link.url": args.connect} if args.connect else {}
            return asyncio.run(identify_main(args, load_cfg(args, extra), open_recorder))
        handler = getattr(args, "handler", None)
        if handler is not None:             # a plugin's sub-command
            return handler(args)
        if args.cmd == "replay":
            from companion.recording.replay_cli import main_replay
            return main_replay(argv[1:])
        if args.cmd == "report":
            from companion.recording.replay_cli import main_report
            return main_report(argv[1:])
        if args.cmd == "params":
            return asyncio.run(_params(args))
        if args.cmd == "config":
            from companion.config import AppConfig, load_config, to_toml
            if args.check:
                load_config(args.check)
                print(f"{args.check}: ok")
                return EXIT_OK
            print(to_toml(AppConfig()))
            return EXIT_OK
    except CompanionError as exc:
        print(f"companion {args.cmd}: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        return EXIT_FAILSAFE
    return EXIT_USAGE


if __name__ == "__main__":
    raise SystemExit(main())
