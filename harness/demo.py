"""``companion demo``: land on the in-process SITL in lockstep and print the landing's figures.

A sub-command of the ``companion`` CLI contributed by the harness (its parser is in
:mod:`harness.cli`): the product's CLI has no SITL, so the command that flies it lives here. Each variant is one
:class:`~harness.lockstep.LockstepRun` (``--compare``: RC on and RC off, the latter with the
tracking-error failsafe relaxed so it can show how far off it lands); ``--seeds N`` prints the
means over N seeds, ``--campaign-run SEED:INDEX`` re-flies one campaign landing bit for bit.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import json
import sys
from typing import Any

from companion.cli import EXIT_FAILSAFE, EXIT_OK, load_cfg, open_live, open_recorder
from companion.config import parse_override
from companion.errors import ConfigError
from mavcommon.signing import apply_lockstep_signing, load_key_file
from harness.campaign import code_changed_since, demo_options_for, load_envelope, parse_campaign_run
from harness.lockstep import DEFAULT_PARAMS_FILE, DemoOptions, LockstepRun, run_lockstep, run_seeds
from harness.metrics import demo_table, json_safe, summarize


def run_demo(args: argparse.Namespace) -> int:
    """``companion demo``: one lockstep landing per variant (``--compare``: RC on and off), or the
    means over ``--seeds``, or one campaign landing (``--campaign-run``); returns the exit code."""
    if args.campaign_run:
        return _demo_campaign_run(args)
    cfg = _load_cfg(args)
    variants = [("RC on", True), ("RC off", False)] if args.compare else [
        ("RC off" if args.no_rc else "RC on", not args.no_rc)]
    if args.seeds:
        return _demo_seeds(args, cfg, variants)
    live = open_live(args)
    try:
        return _demo_variants(args, cfg, variants, live)
    finally:
        if live is not None:
            live.stop()


def _vehicle(args: argparse.Namespace):
    """The ``--vehicle`` file (a path or a shipped example's name), or None."""
    spec = getattr(args, "vehicle", None)
    if not spec:
        return None
    from sitl.vehicle_file import load_vehicle
    try:
        return load_vehicle(spec)
    except ValueError as exc:       # names the file and the key
        raise ConfigError(str(exc)) from None


def _load_cfg(args: argparse.Namespace, extra: dict[str, Any] | None = None, vf: Any = None):
    """:func:`companion.cli.load_cfg` with the spec-sheet values of ``vf`` (default: the
    ``--vehicle`` file) under ``--config`` and ``--set`` (:mod:`harness.vehicles`)."""
    vf = vf if vf is not None else _vehicle(args)
    if vf is None:
        return load_cfg(args, extra)
    from harness.vehicles import layered_overrides
    later = dict(parse_override(x) for x in args.set)
    later.update(extra or {})
    return load_cfg(args, layered_overrides(vf, args.config, later))


def _options(args: argparse.Namespace, cfg, rc: bool) -> DemoOptions:
    return DemoOptions(slope_roll_deg=cfg.slope.roll_deg, slope_pitch_deg=cfg.slope.pitch_deg,
                       height_m=args.height, seed=args.seed, rc=rc, mismatch=args.mismatch,
                       wind_m_s=args.wind, gust_m_s=args.gust, latency_ms=args.latency_ms,
                       start=args.start, vehicle=_vehicle(args),
                       telemetry_latency_ms=args.telemetry_latency_ms)


def _demo_variants(args: argparse.Namespace, cfg, variants, live: Any) -> int:
    rows = []
    logs: list[str] = []
    all_ok = True
    for i, (name, rc) in enumerate(variants):
        opts = _options(args, cfg, rc)
        log_path = args.log
        if log_path and len(variants) > 1 and i > 0:
            log_path = log_path.replace(".mcap", "") + "_norc.mcap"
        if log_path:
            logs.append(f"{log_path} ({name})" if len(variants) > 1 else log_path)
        run_cfg = _variant_cfg(args, cfg, rc)
        rec = open_recorder(log_path, run_cfg, lockstep=True, live=live, metadata={
            "command": "demo", "seed": opts.seed, "slope_roll_deg": opts.slope_roll_deg,
            "slope_pitch_deg": opts.slope_pitch_deg, "height_m": opts.height_m,
            "mismatch": opts.mismatch, "wind_m_s": opts.wind_m_s, "gust_m_s": opts.gust_m_s,
            "latency_ms": opts.latency_ms, "rc_enabled": rc, "start": opts.start,
            **({} if opts.telemetry_latency_ms == 0.0 else {"telemetry_latency_ms": opts.telemetry_latency_ms}),
            "vehicle": "paper airframe (m 1.6 kg, l 0.28 m)" if opts.vehicle is None else
            f"{opts.vehicle.name} ({opts.vehicle.source}): {opts.vehicle.description}"},
            params_files=[str(DEFAULT_PARAMS_FILE)])
        try:
            if args.signing_key:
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
    vf = _vehicle(args)
    print(f"slope-lander demo: {cfg.slope.roll_deg:g}° roll / {cfg.slope.pitch_deg:g}° pitch slope, "
          f"from {args.height:g} m, seed {args.seed}, mismatch {args.mismatch}, wind {args.wind:g} m/s"
          + (f", vehicle {vf.name}" if vf is not None else ""))
    print(demo_table(rows))
    for log_line in logs:                     # one line per log written (--compare writes two)
        print(f"log: {log_line}")
    if args.json:
        _print_rows_json(rows)
    return EXIT_OK if all_ok else EXIT_FAILSAFE


def _demo_campaign_run(args: argparse.Namespace) -> int:
    """Re-fly one campaign landing from (campaign seed, run index): same conditions, same result."""
    if getattr(args, "vehicle", None):
        raise ConfigError("--vehicle: a campaign run flies its envelope's [run] vehicle; leave --vehicle out")
    seed, index = parse_campaign_run(args.campaign_run)
    warn = code_changed_since(load_envelope(args.envelope))
    if warn:
        print(f"warning: {warn}", file=sys.stderr)
    overrides, spec = demo_options_for(seed, index, args.envelope, rc=not args.no_rc)
    cfg = _load_cfg(args, overrides, spec.vehicle)
    live = open_live(args)
    rec = open_recorder(args.log, cfg, lockstep=True, live=live,
                         metadata={"command": "demo --campaign-run", "campaign_run": args.campaign_run})
    try:
        res = asyncio.run(spec.run(cfg, rec))
    finally:
        rec.close()
        if live is not None:
            live.stop()
    print(f"slope-lander demo: campaign run {args.campaign_run}")
    print(demo_table([("run", res.metrics)]))
    if args.json:
        print(json.dumps(json_safe(res.metrics)))
    return EXIT_OK if res.mission.ok else EXIT_FAILSAFE


def _variant_cfg(args: argparse.Namespace, cfg, rc: bool):
    if rc:
        return cfg
    # the comparison wants to see how far off the paper's LQT lands without the RC, so the
    # tracking-error failsafe (which would abort it mid-descent) is relaxed for that run
    return _load_cfg(args, {"failsafe.max_height_error_m": 5.0, "failsafe.max_attitude_error_deg": 90.0})


def _demo_seeds(args: argparse.Namespace, cfg, variants) -> int:
    rows = []
    for name, rc in variants:
        opts = dataclasses.replace(_options(args, cfg, rc), start="hover")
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
    print(demo_table(rows))
    if len(rows) == 2:
        a, b = rows[0][1], rows[1][1]
        for k, label in (("touchdown_roll_error_rad", "touchdown roll error"),
                         ("height_error_at_tf_m", "height error at tf"), ("roll_rmse_rad", "roll RMSE")):
            if a.get(k) and b.get(k):
                print(f"{label}: RC off / RC on = {b[k] / a[k]:.1f}x")
    if args.json:
        _print_rows_json(rows)
    return EXIT_OK


def _print_rows_json(rows: list) -> None:
    """``--json``: the first variant's figures, the RC-off variant (``--compare``) under ``no_rc``."""
    out = dict(rows[0][1])
    if len(rows) > 1:
        out["no_rc"] = rows[1][1]
    print(json.dumps(json_safe(out)))
