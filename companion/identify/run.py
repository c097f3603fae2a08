"""``companion identify``: connect, fly the identification, fit, write the vehicle file and the report.

Exit codes as ``companion fly``: 0 written, 1 flight stopped or a fit refused (one line with the
reason; no vehicle file is written, the report is), 2 usage or configuration error.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import sys
from pathlib import Path
from typing import Any

from companion.config import AppConfig, read_toml_file
from companion.identify.analyse import IdentifyResult, analyse
from companion.identify.output import vehicle_toml, write_report
from companion.identify.procedure import FlightData
from companion.signals import stop_on_signals

EXIT_OK, EXIT_FAILSAFE, EXIT_USAGE = 0, 1, 2


def identify_config(cfg: AppConfig) -> AppConfig:
    """``cfg`` with the link's IMU and attitude stream rates raised to ``[identify]``'s."""
    ic = cfg.identify
    return dataclasses.replace(cfg, link=dataclasses.replace(
        cfg.link, imu_hz=max(cfg.link.imu_hz, ic.imu_hz), attitude_hz=max(cfg.link.attitude_hz, ic.attitude_hz)))


def finish(cfg: AppConfig, data: FlightData, out: str | None, report_dir: str | None,
           base_config: str | None) -> tuple[int, IdentifyResult, str]:
    """Analyse, write the report and (accepted only) the vehicle file: (exit code, result, message)."""
    res = analyse(data, cfg.identify, cfg.estimator.rangefinder_pos_frd_m[2])
    if report_dir:
        write_report(report_dir, data, res)
    if not res.ok:
        return EXIT_FAILSAFE, res, "refused: " + "; ".join(res.refused) + "; no vehicle file written"
    if out:
        base = read_toml_file(base_config) if base_config else None
        text = vehicle_toml(res, base)
        Path(out).write_text(text)
    return EXIT_OK, res, f"identified in {data.air_time_s():.1f} s of OFFBOARD" + (f": wrote {out}" if out else "")


async def identify_main(args: argparse.Namespace, cfg: AppConfig, open_recorder: Any) -> int:
    """The ``identify`` sub-command; ``open_recorder`` is ``companion.cli.open_recorder`` (passed
    in: this module does not import the CLI)."""
    from companion.clock import MonotonicClock
    from companion.identify.procedure import IdentifyMission, identify_preflight
    from companion.link.budget import budget_for_config
    from companion.link.factory import open_link

    cfg = identify_config(cfg)
    if cfg.link.backend != "pymavlink":
        print("companion identify: needs the pymavlink backend (TIMESYNC)", file=sys.stderr)
        return EXIT_USAGE
    budget = budget_for_config(cfg)
    if not budget.ok:
        print(f"companion identify: link budget: {budget.reason}", file=sys.stderr)
        return EXIT_USAGE
    clock = MonotonicClock()
    rec = open_recorder(args.log, cfg, metadata={"command": "identify", "url": cfg.link.url,
                                                 "takeover": args.takeover})
    link = open_link(cfg.link.url, backend="pymavlink", clock=clock, sysid=cfg.link.sysid,
                     compid=cfg.link.compid, stream_rates=budget.stream_rates,
                     heartbeat_timeout_s=cfg.link.heartbeat_timeout_s)
    stop = asyncio.Event()
    mission = IdentifyMission(cfg, link, clock, recorder=rec, stop=stop)
    if not args.skip_param_check:
        mission.preflight_hook = identify_preflight
    stop_on_signals(stop)
    try:
        mres = await mission.run(takeover=args.takeover)
    except asyncio.CancelledError:
        print("stopped now (second Ctrl-C)", file=sys.stderr)
        return EXIT_FAILSAFE
    finally:
        await link.close()
        rec.close()
    if not mres.ok and not mission.data.stopped:
        mission.data.stopped = mres.reason
    code, res, msg = finish(cfg, mission.data, args.out, args.report, args.config)
    print(("companion identify: " if code else "") + msg, file=sys.stderr if code else sys.stdout)
    if code == EXIT_OK:
        _print_summary(res)
    return code


def _print_summary(res: IdentifyResult) -> None:
    for k, v in res.values.items():
        s: Any = res.std.get(k)
        print(f"  {k} = {v}" + (f"  (± {s})" if s is not None else ""))
