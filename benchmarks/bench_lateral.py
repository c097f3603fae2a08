"""Issue 7 table: lateral mode vs the paper's height + attitude mode on the lockstep SITL.

Every run is the real companion against the in-process SITL through MAVLink bytes
(:class:`harness.lockstep.LockstepRun`), mismatch "paper" (mass +20 %, inertia -15 %, thrust
coefficient -10 %, 5 mm CoM offset), 10 ms link latency, sensor noise and the paper's xi on, from
1 m. Grid: slopes x wind (0, or 2 m/s from the north with 0.5 m/s gusts) x seeds x mode
(``controller.lateral_enabled`` true / false).

Landing point (``--landing-point``): ``takeover`` is what the core does now (the position sample at
the "hold" command: 1 cm noise per axis in the SITL, plus wherever PX4's loiter has drifted in wind);
``known`` sets ``estimator.landing_point_ned_m = [0, 0]`` (the patch centre, where the SITL measures
the error), i.e. the landing point the mission intends.

``--rewarm-at-offboard`` emulates the proposed mission change (see
:func:`install_rewarm_at_offboard`) for the lateral runs; the paper rows are then run first, as the
system is now.

Usage::

    python benchmarks/bench_lateral.py --seeds 10 --slopes 10 20 --wind 0 2 --json out.json

Prints one row per condition (mean and max over seeds) and, with ``--json``, writes every run.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import statistics
import sys
import time
from typing import Any

from companion.config import load_config
from harness.lockstep import DemoOptions, LockstepRun

GROUP = "lateral"
METRICS = ("landing_point_error_m", "tangential_speed_mps", "touchdown_attitude_error_rad", "normal_speed_mps",
           "leg_spread_m", "height_error_at_tf_m")


def install_rewarm_at_offboard() -> None:
    """Emulate the proposed mission change *in this process*: when OFFBOARD is confirmed (mission
    state "settle") call ``controller.rewarm(estimate)``, so the observers and RCs restart from the
    plant as it is when the companion's setpoints start to be applied (before, PX4 flew it and the
    filters compared it with setpoints it never got; in wind the lateral hold then winds the
    attitude RC up)."""
    from companion import mission

    if getattr(mission.Mission, "_rewarm_patched", False):
        return
    orig = mission.Mission._set_state

    def _set_state(self, state: str, **info: Any) -> None:
        if state == "settle":
            est = self.core.estimator.estimate()
            if est is not None and est.valid and est.is_finite():
                self.core.controller.rewarm(est)
        orig(self, state, **info)

    mission.Mission._set_state = _set_state
    mission.Mission._rewarm_patched = True


def run_one(slope_deg: float, wind: float, seed: int, lateral: bool, landing_point: str = "takeover",
            overrides: dict | None = None) -> dict[str, Any]:
    """One lockstep landing; returns the metrics of :func:`harness.metrics.compute_metrics` + conditions."""
    ov: dict[str, Any] = {"slope.roll_deg": slope_deg, "controller.lateral_enabled": lateral}
    if landing_point == "known":
        ov["estimator.landing_point_ned_m"] = [0.0, 0.0]
    ov.update(overrides or {})
    cfg = load_config(None, ov)
    opts = DemoOptions(slope_roll_deg=slope_deg, seed=seed, mismatch="paper", wind_m_s=wind,
                       gust_m_s=0.5 if wind > 0 else 0.0, max_sim_s=40.0)
    run = LockstepRun(cfg, opts)
    res = asyncio.run(run.run())
    m = {k: res.metrics.get(k) for k in (*METRICS, "touchdown_time_s", "tf_s", "landed_ok", "mission_ok",
                                         "mission_reason", "wall_s")}
    plan = run.mission.core.controller.current_plan
    lat = getattr(plan, "lateral_plan", None) if plan is not None else None
    m.update(slope_deg=slope_deg, wind_m_s=wind, seed=seed, lateral=lateral, landing_point=landing_point,
             td_minus_tf_s=(m["touchdown_time_s"] - m["tf_s"]) if m["touchdown_time_s"] is not None
             and m["tf_s"] is not None else math.nan,
             plan_feasible=None if lat is None else bool(lat.feasible),
             plan_excursion_m=None if lat is None else float(lat.excursion_m),
             plan_peak_accel_rad_s2=None if lat is None else float(lat.peak_accel_rad_s2))
    return m


def _f(v: Any) -> float:
    try:
        x = float(v)
    except (TypeError, ValueError):
        return math.nan
    return x


def summarize(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    out = []
    keys = sorted({(r["slope_deg"], r["wind_m_s"], r["lateral"], r["landing_point"]) for r in rows})
    for key in keys:
        rs = [r for r in rows if (r["slope_deg"], r["wind_m_s"], r["lateral"], r["landing_point"]) == key]
        s: dict[str, Any] = dict(slope_deg=key[0], wind_m_s=key[1], lateral=key[2], landing_point=key[3], n=len(rs))
        for mname in (*METRICS, "td_minus_tf_s"):
            vals = [abs(_f(r[mname])) for r in rs if math.isfinite(_f(r[mname]))]
            s[mname + "_mean"] = statistics.fmean(vals) if vals else math.nan
            s[mname + "_max"] = max(vals) if vals else math.nan
        s["mission_ok"] = sum(bool(r["mission_ok"]) for r in rs) / len(rs)
        out.append(s)
    return out


def format_table(summary: list[dict[str, Any]]) -> str:
    head = ("slope  wind  mode     lp        n | landing pt mm   | along-slope m/s | att mrad      | normal m/s    "
            "| leg spread mm | |td-tf| ms | ok")
    lines = [head, "-" * len(head)]
    for s in summary:
        mode = "lateral" if s["lateral"] else "paper"
        lines.append(
            f"{s['slope_deg']:5.0f} {s['wind_m_s']:5.1f}  {mode:8s} {s['landing_point']:8s} {s['n']:2d} | "
            f"{1e3 * s['landing_point_error_m_mean']:6.1f} {1e3 * s['landing_point_error_m_max']:7.1f} | "
            f"{s['tangential_speed_mps_mean']:6.3f} {s['tangential_speed_mps_max']:7.3f} | "
            f"{1e3 * s['touchdown_attitude_error_rad_mean']:5.2f} {1e3 * s['touchdown_attitude_error_rad_max']:6.2f} | "
            f"{s['normal_speed_mps_mean']:5.3f} {s['normal_speed_mps_max']:6.3f} | "
            f"{1e3 * s['leg_spread_m_mean']:5.1f} {1e3 * s['leg_spread_m_max']:6.1f} | "
            f"{1e3 * s['td_minus_tf_s_mean']:4.0f} {1e3 * s['td_minus_tf_s_max']:4.0f} | {s['mission_ok']:.2f}")
    lines.append("(each cell: mean and max over seeds of the absolute value)")
    return "\n".join(lines)


def run() -> dict[str, float]:
    """Benchmark-runner entry (group "lateral"): two representative landings, lateral mode."""
    out: dict[str, float] = {}
    for slope in (10.0, 20.0):
        m = run_one(slope, 0.0, 0, True)
        out[f"lateral_{slope:.0f}deg_landing_point_mm"] = 1e3 * _f(m["landing_point_error_m"])
        out[f"lateral_{slope:.0f}deg_tangential_mps"] = _f(m["tangential_speed_mps"])
        out[f"lateral_{slope:.0f}deg_attitude_mrad"] = 1e3 * _f(m["touchdown_attitude_error_rad"])
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--slopes", type=float, nargs="+", default=[10.0, 20.0])
    ap.add_argument("--wind", type=float, nargs="+", default=[0.0, 2.0])
    ap.add_argument("--modes", nargs="+", default=["lateral", "paper"], choices=["lateral", "paper"])
    ap.add_argument("--landing-point", nargs="+", default=["takeover"], choices=["takeover", "known"])
    ap.add_argument("--set", metavar="KEY=VALUE", action="append", default=[],
                    help="extra config override (TOML value), e.g. controller.lateral.max_excursion_m=0.6")
    ap.add_argument("--rewarm-at-offboard", action="store_true",
                    help="emulate the proposed mission change (Controller.rewarm when OFFBOARD is confirmed), "
                         "lateral runs only")
    ap.add_argument("--json", metavar="FILE")
    args = ap.parse_args(argv)
    from companion.config import parse_override
    overrides = dict(parse_override(s) for s in args.set)
    rows = []
    t0 = time.perf_counter()
    modes = list(args.modes)
    if args.rewarm_at_offboard and "paper" in modes:   # the paper rows: the system as it is now
        for slope in args.slopes:
            for wind in args.wind:
                for seed in range(args.first_seed, args.first_seed + args.seeds):
                    rows.append(run_one(slope, wind, seed, False, "takeover", overrides))
        modes.remove("paper")
    if args.rewarm_at_offboard:
        install_rewarm_at_offboard()
    for slope in args.slopes:
        for wind in args.wind:
            for mode in modes:
                for lp in args.landing_point if mode == "lateral" else ["takeover"]:
                    for seed in range(args.first_seed, args.first_seed + args.seeds):
                        m = run_one(slope, wind, seed, mode == "lateral", lp, overrides)
                        rows.append(m)
                        print(json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in m.items()}),
                              file=sys.stderr, flush=True)
    summary = summarize(rows)
    print(format_table(summary))
    print(f"{len(rows)} landings, {time.perf_counter() - t0:.0f} s wall")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"rows": rows, "summary": summary, "overrides": overrides}, fh, indent=1, default=str)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
