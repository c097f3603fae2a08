"""companion: land a PX4 quadrotor on a slope (LQT + robust compensator) from a companion computer.

Subcommands:
  fly       connect to PX4 and land (``--takeover`` from a hover, or take off first)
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
import math
import os
import signal
import sys
from typing import Any

from companion.errors import CompanionError

log = logging.getLogger("companion")

EXIT_OK, EXIT_FAILSAFE, EXIT_USAGE = 0, 1, 2


def _add_common_config(p: argparse.ArgumentParser) -> None:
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


def _load_cfg(args: argparse.Namespace, extra: dict[str, Any] | None = None):
    from companion.config import load_config, parse_override
    overrides = dict(parse_override(s) for s in args.set)
    if args.slope_roll_deg is not None:
        overrides["slope.roll_deg"] = args.slope_roll_deg
    if args.slope_pitch_deg is not None:
        overrides["slope.pitch_deg"] = args.slope_pitch_deg
    if getattr(args, "no_lateral", False):
        overrides["controller.lateral_enabled"] = False
    overrides.update(extra or {})
    return load_config(args.config, overrides)


def build_parser() -> argparse.ArgumentParser:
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
    fly.add_argument("--signing-key", metavar="FILE",
                     help="MAVLink 2 signing: FILE holds the 32-byte secret as 64 hex digits (mode 600); "
                          "sign everything sent, drop unsigned / wrongly signed / replayed input")
    _add_common_config(fly)

    demo = sub.add_parser("demo", help="land on the built-in SITL in lockstep (the README's first command)")
    demo.add_argument("--seed", type=int, default=0)
    demo.add_argument("--height", type=float, default=1.0, help="start height above the slope (m)")
    demo.add_argument("--start", choices=["hover", "ground"], default="hover",
                      help="hover: take over above the slope (the paper's t0); ground: arm, take off "
                           "and reposition above the landing point with PX4's modes first")
    demo.add_argument("--no-rc", action="store_true", help="disable the robust compensator")
    demo.add_argument("--no-lateral", action="store_true",
                      help="the paper's height+attitude-only controller (no horizontal position channels)")
    demo.add_argument("--compare", action="store_true", help="run with and without RC and compare")
    demo.add_argument("--mismatch", choices=["none", "paper"], default="none",
                      help="paper: true mass +20%%, inertia -15%%, thrust coefficient -10%%, 5 mm CoM offset")
    demo.add_argument("--wind", type=float, default=0.0, help="steady wind speed (m/s)")
    demo.add_argument("--gust", type=float, default=0.0, help="gust standard deviation (m/s)")
    demo.add_argument("--latency-ms", type=float, default=10.0, help="companion -> PX4 link latency")
    demo.add_argument("--json", action="store_true", help="print the figures as one JSON object on the last line")
    demo.add_argument("--campaign-run", metavar="SEED:INDEX",
                      help="replay run INDEX of `companion campaign --seed SEED` bit for bit")
    demo.add_argument("--envelope", metavar="FILE", help="with --campaign-run: the campaign's envelope file")
    demo.add_argument("--seeds", type=int, metavar="N",
                      help="run N seeds (from --seed) per variant and print the mean of every figure "
                           "(|error| means for the signed touchdown errors); no log")
    demo.add_argument("--signing-key", metavar="FILE",
                      help="run the lockstep link MAVLink-2-signed with this key file (64 hex digits, mode 600)")
    _add_common_config(demo)

    rp = sub.add_parser("replay", help="re-run estimator and controller on a recorded MCAP log")
    rp.add_argument("log_file", metavar="LOG.mcap")
    rp.add_argument("--config", metavar="FILE")
    rp.add_argument("--set", metavar="KEY=VALUE", action="append", default=[])
    rp.add_argument("--json", action="store_true")
    rp.add_argument("--no-progress", action="store_true", help="no progress line on stderr")

    rep = sub.add_parser("report", help="figures and a Markdown summary from an MCAP log")
    rep.add_argument("log_file", metavar="LOG.mcap")
    rep.add_argument("--out", metavar="DIR", required=True)

    pa = sub.add_parser("params", help="check or apply a PX4 .params file over MAVLink")
    pa.add_argument("action", choices=["check", "apply"])
    pa.add_argument("files", nargs="+", metavar="FILE")
    pa.add_argument("--connect", metavar="URL", required=True)
    pa.add_argument("--backend", choices=["pymavlink", "mavsdk"], default="pymavlink")

    cp = sub.add_parser("campaign", help="Monte Carlo landing campaign on the lockstep SITL", add_help=False)
    cp.add_argument("rest", nargs=argparse.REMAINDER)

    cf = sub.add_parser("config", help="configuration helpers")
    cf.add_argument("--print-default", action="store_true", help="print the default configuration as TOML")
    cf.add_argument("--check", metavar="FILE", help="validate a configuration file")
    return ap


# ---------------------------------------------------------------------------- fly
async def _fly(args: argparse.Namespace) -> int:
    from companion.clock import MonotonicClock
    from companion.link.factory import open_link
    from companion.mission import Mission, param_preflight

    extra: dict[str, Any] = {}
    if args.connect:
        extra["link.url"] = args.connect
    if args.backend:
        extra["link.backend"] = args.backend
    cfg = _load_cfg(args, extra)
    clock = MonotonicClock()
    signing_kw: dict[str, Any] = {}
    if args.signing_key:
        from companion.link.signing import signing_from_file
        signing_kw["signing"] = signing_from_file(args.signing_key, require=cfg.link.require_signing,
                                                  backend=cfg.link.backend)
        if cfg.link.backend == "pymavlink":
            signing_kw["lock_peer"] = cfg.link.lock_peer
    live = _open_live(args)
    rec = _open_recorder(args.log, cfg, live=live, metadata={
        "command": "fly", "url": cfg.link.url, "backend": cfg.link.backend,
        "slope_roll_deg": cfg.slope.roll_deg, "slope_pitch_deg": cfg.slope.pitch_deg,
        "takeover": args.takeover, "rc_enabled": not args.no_rc})
    link = open_link(cfg.link.url, backend=cfg.link.backend, clock=clock,
                     sysid=cfg.link.sysid, compid=cfg.link.compid, **signing_kw)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    mission = Mission(cfg, link, clock, recorder=rec, rc_enabled=not args.no_rc, stop=stop)
    main_task = asyncio.current_task()
    presses = 0

    def on_sigint() -> None:
        nonlocal presses
        presses += 1
        if presses == 1:
            print("Ctrl-C: handing the vehicle to PX4 and stopping (press again to stop now)", file=sys.stderr)
            stop.set()
        elif main_task is not None:
            main_task.cancel()

    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            loop.add_signal_handler(sig, on_sigint)
        except (NotImplementedError, RuntimeError):
            pass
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


def _print_rows_json(rows: list) -> None:
    """``--json``: the first variant's figures, the RC-off variant (``--compare``) under ``no_rc``."""
    out = dict(rows[0][1])
    if len(rows) > 1:
        out["no_rc"] = rows[1][1]
    print(json.dumps(_json_safe(out)))


def _open_live(args: argparse.Namespace) -> Any:
    """The ``--foxglove`` live view (a running server), or None. LiveViewError: one-line reason."""
    spec = getattr(args, "foxglove", None)
    if spec is None:
        return None
    from companion.recording.foxglove_live import open_live
    live = open_live(spec)
    print(f"foxglove live view: {live.url} (Foxglove app: Open connection -> Foxglove WebSocket)",
          file=sys.stderr)
    return live


def _open_recorder(path: str | None, cfg, *, lockstep: bool = False, live: Any = None,
                   metadata: dict[str, Any] | None = None, params_files: list[str] | None = None) -> Any:
    """An MCAP recorder (or a null one without ``--log`` and ``--foxglove``), with the run's
    metadata, the params files as attachments, and the text log forwarded to ``/log``. With a
    ``live`` view (see :func:`_open_live`) the same channels also go to the Foxglove app; without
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


# --------------------------------------------------------------------------- demo
def _demo_table(rows: list[tuple[str, dict[str, Any]]]) -> str:
    keys = [("landed_ok", "landed ok", "{}"),
            ("touchdown_attitude_error_rad", "touchdown attitude error vs slope (mrad)", "{:.2f}", 1e3),
            ("touchdown_roll_error_rad", "touchdown roll error (mrad)", "{:.2f}", 1e3),
            ("height_error_at_tf_m", "height error at tf (mm)", "{:.2f}", 1e3),
            ("roll_rmse_rad", "roll RMSE over [t0, tf] (mrad)", "{:.2f}", 1e3),
            ("height_rmse_m", "height RMSE over [t0, tf] (mm)", "{:.2f}", 1e3),
            ("normal_speed_mps", "normal speed at touchdown (m/s)", "{:.3f}"),
            ("tangential_speed_mps", "tangential speed at touchdown (m/s)", "{:.3f}"),
            ("landing_point_error_m", "landing-point error (m)", "{:.3f}"),
            ("touchdown_time_error_s", "touchdown time - tf (ms)", "{:.1f}", 1e3),
            ("touchdown_time_s", "touchdown time (s, sim)", "{:.3f}"),
            ("tf_s", "planned tf (s, sim)", "{:.3f}"),
            ("sim_s", "simulated time (s)", "{:.1f}"),
            ("wall_s", "wall time (s)", "{:.1f}")]
    w0 = max(len(k[1]) for k in keys)
    head = f"{'':<{w0}}  " + "  ".join(f"{name:>12}" for name, _ in rows)
    lines = [head, "-" * len(head)]
    for spec in keys:
        key, label, fmt = spec[0], spec[1], spec[2]
        scale = spec[3] if len(spec) > 3 else None
        cells = []
        for _, m in rows:
            v = m.get(key)
            if v is None or (isinstance(v, float) and not math.isfinite(v)):
                cells.append(f"{'—':>12}")
            else:
                cells.append(f"{fmt.format(v * scale if scale else v):>12}")
        lines.append(f"{label:<{w0}}  " + "  ".join(cells))
    return "\n".join(lines)


def _demo(args: argparse.Namespace) -> int:
    if args.campaign_run:
        return _demo_campaign_run(args)
    cfg = _load_cfg(args)
    variants = [("RC on", True), ("RC off", False)] if args.compare else [
        ("RC off" if args.no_rc else "RC on", not args.no_rc)]
    if args.seeds:
        return _demo_seeds(args, cfg, variants)
    live = _open_live(args)
    try:
        return _demo_variants(args, cfg, variants, live)
    finally:
        if live is not None:
            live.stop()


def _demo_variants(args: argparse.Namespace, cfg, variants, live: Any) -> int:
    from companion.demo import DemoOptions, run_lockstep

    rows = []
    logs: list[str] = []
    all_ok = True
    for i, (name, rc) in enumerate(variants):
        opts = DemoOptions(slope_roll_deg=cfg.slope.roll_deg, slope_pitch_deg=cfg.slope.pitch_deg,
                           height_m=args.height, seed=args.seed, rc=rc, mismatch=args.mismatch,
                           wind_m_s=args.wind, gust_m_s=args.gust, latency_ms=args.latency_ms,
                           start=args.start)
        log_path = args.log
        if log_path and len(variants) > 1 and i > 0:
            log_path = log_path.replace(".mcap", "") + "_norc.mcap"
        if log_path:
            logs.append(f"{log_path} ({name})" if len(variants) > 1 else log_path)
        run_cfg = _variant_cfg(args, cfg, rc)
        from companion.demo import DEFAULT_PARAMS_FILE
        rec = _open_recorder(log_path, run_cfg, lockstep=True, live=live, metadata={
            "command": "demo", "seed": opts.seed, "slope_roll_deg": opts.slope_roll_deg,
            "slope_pitch_deg": opts.slope_pitch_deg, "height_m": opts.height_m,
            "mismatch": opts.mismatch, "wind_m_s": opts.wind_m_s, "gust_m_s": opts.gust_m_s,
            "latency_ms": opts.latency_ms, "rc_enabled": rc, "start": opts.start,
            "vehicle": "paper airframe (m 1.6 kg, l 0.28 m)"},
            params_files=[str(DEFAULT_PARAMS_FILE)])
        try:
            if args.signing_key:
                from companion.demo import LockstepRun
                from companion.link.signing import apply_lockstep_signing, load_key_file
                lockstep = LockstepRun(run_cfg, opts, rec)
                apply_lockstep_signing(lockstep, load_key_file(args.signing_key),
                                       require=run_cfg.link.require_signing)
                res = asyncio.run(lockstep.run())
            else:
                res = asyncio.run(run_lockstep(run_cfg, opts, recorder=rec))
        finally:
            rec.close()
        rows.append((name, res.metrics))
        all_ok &= res.mission.ok
        if not res.mission.ok:
            print(f"{name}: mission aborted: {res.mission.reason}", file=sys.stderr)
    print(f"slope-lander demo: {cfg.slope.roll_deg:g}° roll / {cfg.slope.pitch_deg:g}° pitch slope, "
          f"from {args.height:g} m, seed {args.seed}, mismatch {args.mismatch}, wind {args.wind:g} m/s")
    print(_demo_table(rows))
    for log_line in logs:                     # one line per log written (--compare writes two)
        print(f"log: {log_line}")
    if args.json:
        _print_rows_json(rows)
    return EXIT_OK if all_ok else EXIT_FAILSAFE


def _demo_campaign_run(args: argparse.Namespace) -> int:
    """Re-fly one campaign landing from (campaign seed, run index): same conditions, same result."""
    from companion.campaign import code_changed_since, demo_options_for, load_envelope, parse_campaign_run
    seed, index = parse_campaign_run(args.campaign_run)
    warn = code_changed_since(load_envelope(args.envelope))
    if warn:
        print(f"warning: {warn}", file=sys.stderr)
    overrides, spec = demo_options_for(seed, index, args.envelope, rc=not args.no_rc)
    cfg = _load_cfg(args, overrides)
    live = _open_live(args)
    rec = _open_recorder(args.log, cfg, lockstep=True, live=live,
                         metadata={"command": "demo --campaign-run", "campaign_run": args.campaign_run})
    try:
        res = asyncio.run(spec.run(cfg, rec))
    finally:
        rec.close()
        if live is not None:
            live.stop()
    print(f"slope-lander demo: campaign run {args.campaign_run}")
    print(_demo_table([("run", res.metrics)]))
    if args.json:
        print(json.dumps(_json_safe(res.metrics)))
    return EXIT_OK if res.mission.ok else EXIT_FAILSAFE


def _variant_cfg(args: argparse.Namespace, cfg, rc: bool):
    if rc:
        return cfg
    # the comparison wants to see how far off the paper's LQT lands without the RC, so the
    # tracking-error failsafe (which would abort it mid-descent) is relaxed for that run
    return _load_cfg(args, {"failsafe.max_height_error_m": 5.0, "failsafe.max_attitude_error_deg": 90.0})


def _demo_seeds(args: argparse.Namespace, cfg, variants) -> int:
    from companion.demo import DemoOptions, run_seeds, summarize

    rows = []
    for name, rc in variants:
        opts = DemoOptions(slope_roll_deg=cfg.slope.roll_deg, slope_pitch_deg=cfg.slope.pitch_deg,
                           height_m=args.height, seed=args.seed, rc=rc, mismatch=args.mismatch,
                           wind_m_s=args.wind, gust_m_s=args.gust, latency_ms=args.latency_ms)
        runs = run_seeds(_variant_cfg(args, cfg, rc), opts, range(args.seed, args.seed + args.seeds))
        summ = summarize(runs)
        for k in ("touchdown_roll_error_rad", "touchdown_attitude_error_rad", "height_error_at_tf_m",
                  "touchdown_time_error_s"):
            summ[k] = summ[k + "_mean_abs"]
        rows.append((name, summ))
    print(f"slope-lander demo: mean over seeds {args.seed}..{args.seed + args.seeds - 1}, "
          f"{cfg.slope.roll_deg:g}° roll / {cfg.slope.pitch_deg:g}° pitch, from {args.height:g} m, "
          f"mismatch {args.mismatch}, wind {args.wind:g} m/s, latency {args.latency_ms:g} ms "
          f"(landed ok = fraction of runs; errors are mean |error|)")
    print(_demo_table(rows))
    if len(rows) == 2:
        a, b = rows[0][1], rows[1][1]
        for k, label in (("touchdown_roll_error_rad", "touchdown roll error"),
                         ("height_error_at_tf_m", "height error at tf"), ("roll_rmse_rad", "roll RMSE")):
            if a.get(k) and b.get(k):
                print(f"{label}: RC off / RC on = {b[k] / a[k]:.1f}x")
    if args.json:
        _print_rows_json(rows)
    return EXIT_OK


def _json_safe(v: Any) -> Any:
    if isinstance(v, dict):
        return {k: _json_safe(x) for k, x in v.items()}
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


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
    if argv[:1] == ["campaign"]:
        # the campaign has its own parser (argparse's REMAINDER would not take leading options)
        from companion.campaign import main_campaign
        return main_campaign(argv[1:])
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=getattr(args, "log_level", "WARNING"),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        if args.cmd == "fly":
            return asyncio.run(_fly(args))
        if args.cmd == "demo":
            return _demo(args)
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
