"""Issue 16 table: the landing against link latency 0-40 ms on the lockstep SITL.

Every run is ``companion demo`` (the real companion against the in-process SITL through MAVLink
bytes, :func:`harness.lockstep.run_lockstep`): nominal vehicle, 10° slope, from 1 m; the online
latency estimate on (``latency.enabled``; ``--no-estimate`` turns it off: the delay lines keep
``controller.latency_s``). Grid: latencies x mismatch (none, paper) x seeds.

Usage::

    python benchmarks/bench_latency.py --seeds 5 --latency 0 10 20 30 40 --json out.json

Prints one row per (latency, mismatch): runs landed ok, runs within the issue's table bounds
(attitude error <= 3 mrad, landing point <= 2 cm, normal speed <= 0.3 m/s), the means of the
touchdown figures and the latency the landings flew with; ``--json`` writes every run.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import statistics
import sys
from typing import Any

from companion.config import load_config
from harness.lockstep import DemoOptions, run_lockstep


def within_bounds(m: dict[str, Any]) -> bool:
    """The issue's table: landed ok, attitude <= 3 mrad, landing point <= 2 cm, normal <= 0.3 m/s."""
    return bool(m["landed_ok"]) and abs(m["touchdown_attitude_error_rad"] or 1.0) <= 0.003 and (
        (m["landing_point_error_m"] or 1.0) <= 0.02) and (m["normal_speed_mps"] or 1.0) <= 0.3


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--latency", type=float, nargs="+", default=[0.0, 10.0, 20.0, 30.0, 40.0], help="ms")
    ap.add_argument("--mismatch", nargs="+", default=["none", "paper"], choices=["none", "paper"])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--no-estimate", action="store_true", help="latency.enabled = false")
    ap.add_argument("--json", help="write every run here")
    a = ap.parse_args(argv)
    cfg = load_config(None, {"latency.enabled": not a.no_estimate})
    runs = []
    print("latency mismatch  ok  in-bounds  attitude(mrad)  point(cm)  normal(m/s)  td-tf(ms)  flown with(ms)")
    for lat in a.latency:
        for mm in a.mismatch:
            rows = []
            for seed in range(a.seeds):
                res = asyncio.run(run_lockstep(cfg, DemoOptions(latency_ms=lat, seed=seed, mismatch=mm)))
                m = {k: v for k, v in res.metrics.items() if isinstance(v, (bool, int, float, str)) or v is None}
                m.update(latency_ms=lat, mismatch=mm, seed=seed)
                rows.append(m)
            runs += rows

            def mean(k: str, scale: float, rows=rows) -> str:
                v = [abs(r[k]) * scale for r in rows if r.get(k) is not None]
                return f"{statistics.mean(v):.2f}" if v else "-"
            used = [r["latency_used_ms"] for r in rows if r.get("latency_used_ms") is not None]
            print(f"{lat:7g} {mm:8s} {sum(bool(r['landed_ok']) for r in rows)}/{len(rows)} "
                  f"{sum(within_bounds(r) for r in rows)}/{len(rows)}  {mean('touchdown_attitude_error_rad', 1e3):>14s}"
                  f" {mean('landing_point_error_m', 100):>10s} {mean('normal_speed_mps', 1):>12s}"
                  f" {mean('touchdown_time_error_s', 1e3):>10s}  "
                  f"{(f'{min(used):.1f}-{max(used):.1f}' if used else '-'):>14s}", flush=True)
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(runs, fh)
    return 0


if __name__ == "__main__":
    sys.exit(main())
