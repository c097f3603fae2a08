"""Companion loop figures (issue 4).

- ``demo_rtf``: simulated seconds per wall second of ``companion demo`` (lockstep, real MAVLink
  bytes, the whole mission), median of 3.
- Real time over UDP against a separately started ``sitl`` process on this machine, 250 Hz for
  ``SLOPE_BENCH_RT_S`` seconds (default 60) of OFFBOARD hover followed by the landing:
  ``loop_jitter_p99_ms`` (tick start - deadline), ``loop_missed_ticks``, ``tick_p99_us``
  (estimate + control + encode + send), and the same with the MAVSDK backend (``mavsdk_`` prefix).
  These run the loop as deployed: ``loop.realtime_priority`` = ``SLOPE_BENCH_RT_PRIO`` (default 50,
  SCHED_FIFO; needs root or CAP_SYS_NICE, else a warning and normal priority — the figure
  ``loop_realtime_priority`` says which was in force). ``normal_prio_*``: the pymavlink figures at
  normal priority, for comparison (what a loaded companion computer does to an unprivileged loop).
  ``*machine_stalls_gt4ms`` / ``*machine_stall_max_ms``: gaps seen meanwhile by benchmarks/stall_probe.py
  (a FIFO process that only sleeps); ``*loop_missed_in_machine_stalls``: missed ticks inside one.
"""

from __future__ import annotations

import asyncio
import json
import os
import pathlib
import statistics
import subprocess
import sys
import time

import numpy as np

import firmware_params

GROUP = "companion"
ROOT = pathlib.Path(__file__).resolve().parent.parent


def _demo_rtf() -> float:
    from companion.config import load_config
    from harness.lockstep import DemoOptions, run_lockstep
    vals = []
    for seed in range(3):
        res = asyncio.run(run_lockstep(load_config(None, {}), DemoOptions(seed=seed)))
        vals.append(res.metrics["sim_s"] / res.metrics["wall_s"])
    return statistics.median(vals)


async def _realtime(backend: str, port: int, hover_s: float, prio: int) -> dict[str, float]:
    from companion.clock import MonotonicClock
    from companion.config import load_config
    from harness.lockstep import stream_rates
    from companion.link.factory import open_link
    from companion.mission import Mission

    cfg = load_config(None, {"mission.settle_s": hover_s, "link.url": f"udpin://0.0.0.0:{port}",
                             "link.backend": backend, "loop.realtime_priority": prio})
    clock = MonotonicClock()
    kw = {"stream_rates": stream_rates(cfg)}
    link = open_link(cfg.link.url, backend=backend, clock=clock, **kw)
    mission = Mission(cfg, link, clock)
    in_force = {"prio": 0}
    orig_tick = mission._tick

    def tick(t_ns: int) -> bool:      # which policy the loop really ran at (it falls back with a warning)
        if not in_force["prio"]:
            in_force["prio"] = os.sched_getparam(0).sched_priority if os.sched_getscheduler(0) == os.SCHED_FIFO else -1
        return orig_tick(t_ns)

    mission._tick = tick
    missed_at: list[int] = []
    orig_timing = mission._on_timing

    seen = [0]

    def on_timing(deadline: int, start: int, end: int, missed: int) -> None:   # when ticks were missed
        if missed > seen[0]:
            missed_at.extend([end] * (missed - seen[0]))
            seen[0] = missed
        orig_timing(deadline, start, end, missed)

    mission._on_timing = on_timing
    try:
        res = await mission.run(takeover=True)
    finally:
        await link.close()
    late = np.array(res.loop.lateness_ns, dtype=float)
    dur = np.array(res.loop.duration_ns, dtype=float)
    return {"ok": float(res.ok), "jitter_p99_ms": float(np.percentile(late, 99) / 1e6),
            "missed": float(res.loop.missed), "tick_p99_us": float(np.percentile(dur, 99) / 1e3),
            "tick_median_us": float(np.median(dur) / 1e3), "ticks": float(res.loop.ticks),
            "prio": float(max(in_force["prio"], 0)), "reason": res.reason, "missed_at": missed_at}


def _with_sitl(backend: str, instance: int, hover_s: float, prio: int = 0) -> dict[str, float]:
    sitl = subprocess.Popen(
        [sys.executable, "-m", "sitl", "--start", "hover", "--height", "1", "--slope-roll-deg", "10",
         "--instance", str(instance), "--no-gcs", "--duration", str(hover_s + 40),
         "--params", str(firmware_params.path(firmware_params.ALL_PARAMS))],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    # the stall probe runs beside the loop: a missed tick within 5 ms after a probe gap longer than
    # one period is the machine's (neither process ran), not the loop's
    probe = subprocess.Popen([sys.executable, str(ROOT / "benchmarks" / "stall_probe.py"), "--seconds",
                              str(hover_s + 30), "--gap-ms", "4", "--prio", str(max(prio, 0))],
                             stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        time.sleep(1.0)
        r = asyncio.run(_realtime(backend, 14540 + instance, hover_s, prio))
    finally:
        sitl.terminate()
        sitl.wait(timeout=10)
    probe.terminate()
    out = probe.communicate(timeout=10)[0]
    gaps: list = []
    try:
        gaps = json.loads(out.strip().splitlines()[-1])["gap_list"] if out.strip() else []
    except (ValueError, KeyError, IndexError):
        gaps = []
    missed_at = r.pop("missed_at")
    # a tick that ended at t missed a deadline in (t - 8 ms, t]: the machine's if a probe gap overlaps it
    explained = sum(1 for t in missed_at
                    if any(g_end - g_len <= t and g_end >= t - 8_000_000 for g_end, g_len in gaps))
    r["missed_in_machine_stalls"] = float(explained)
    r["machine_stalls"] = float(len(gaps))
    r["machine_stall_max_ms"] = max((g[1] / 1e6 for g in gaps), default=0.0)
    return r


def run() -> dict[str, float]:
    hover_s = float(os.environ.get("SLOPE_BENCH_RT_S", "60"))
    prio = int(os.environ.get("SLOPE_BENCH_RT_PRIO", "50"))
    out: dict[str, float] = {"demo_rtf": _demo_rtf()}
    for prefix, backend, inst, p in (("", "pymavlink", 7, prio), ("mavsdk_", "mavsdk", 8, prio),
                                     ("normal_prio_", "pymavlink", 9, 0)):
        r = _with_sitl(backend, inst, hover_s, p)
        if not r["ok"]:
            print(f"{backend}: mission did not land: {r['reason']}", file=sys.stderr)
        out[f"{prefix}loop_jitter_p99_ms"] = r["jitter_p99_ms"]
        out[f"{prefix}loop_missed_ticks"] = r["missed"]
        out[f"{prefix}tick_p99_us"] = r["tick_p99_us"]
        out[f"{prefix}tick_median_us"] = r["tick_median_us"]
        out[f"{prefix}loop_ticks"] = r["ticks"]
        out[f"{prefix}landed"] = r["ok"]
        out[f"{prefix}loop_missed_in_machine_stalls"] = r["missed_in_machine_stalls"]
        out[f"{prefix}machine_stalls_gt4ms"] = r["machine_stalls"]
        out[f"{prefix}machine_stall_max_ms"] = r["machine_stall_max_ms"]
        if prefix == "":
            out["loop_realtime_priority"] = r["prio"]
    return out
