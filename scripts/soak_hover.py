"""Real-time OFFBOARD hover soak: memory (RSS) and CPU of the companion and of the SITL over time.

Starts ``python -m sitl --start hover`` on ``--instance``, runs :class:`companion.mission.Mission`
in this process with ``mission.settle_s = --hover-s`` (the vehicle hovers in OFFBOARD that long,
then lands), samples RSS and CPU of both processes with psutil every ``--every-s`` seconds and
optionally takes tracemalloc snapshots inside the companion at ``--snap-at`` seconds into the
hover, comparing the first with the last (top growers by traceback).

No MCAP recorder unless ``--log FILE`` (then the recorder runs as ``companion fly --log`` runs it).

Example (11 min, RSS only; on a shared machine the 0.1 s stale-telemetry failsafe trips on
scheduling hiccups during a long soak, hence the override)::

    /tmp/venv/bin/python scripts/soak_hover.py --hover-s 660 --instance 5 --warmup-s 300 \
        --set failsafe.stale_telemetry_s=0.5 --out /tmp/soak_a.json

Example (tracemalloc with 1 frame, started 10 s into the hover, snapshots at 60, 270, 320 s;
tracemalloc roughly doubles the companion's CPU and a snapshot stalls the loop for ~0.2 s,
which tilts the vehicle past the 15 deg tracking failsafe, hence the overrides)::

    /tmp/venv/bin/python scripts/soak_hover.py --hover-s 330 --instance 9 --tracemalloc --frames 1 \
        --snap-at 60,270,320 --set failsafe.stale_telemetry_s=1.5 \
        --set failsafe.max_attitude_error_deg=60 --set failsafe.max_height_error_m=2 \
        --sitl-param COM_OF_LOSS_T=1.0 --out /tmp/soak_b.json

Only the companion process and the SITL are sampled (a landing-plan worker process, if the
mission starts one, is not).

The growth rate is a least-squares slope of RSS over the samples after ``--warmup-s`` (MB/min).
"""

from __future__ import annotations

import argparse
import asyncio
import gc
import json
import linecache
import os
import pathlib
import subprocess
import sys
import time
import tracemalloc
from collections import Counter
from typing import Any

ROOT = pathlib.Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import psutil  # noqa: E402

import firmware_params  # noqa: E402

MB = 1024 * 1024


def slope_mb_per_min(samples: list[dict[str, float]], key: str, after_s: float) -> float | None:
    pts = [(s["t_s"], s[key]) for s in samples if s["t_s"] >= after_s and s.get(key) is not None]
    if len(pts) < 3:
        return None
    n = len(pts)
    mt = sum(t for t, _ in pts) / n
    mv = sum(v for _, v in pts) / n
    den = sum((t - mt) ** 2 for t, _ in pts)
    if den == 0:
        return None
    return sum((t - mt) * (v - mv) for t, v in pts) / den * 60.0


def _type_counts() -> Counter:
    return Counter(type(o).__name__ for o in gc.get_objects())


def _fmt_stat(st: Any, frames: int) -> dict[str, Any]:
    tb = []
    for fr in list(st.traceback)[-frames:]:
        line = linecache.getline(fr.filename, fr.lineno).strip()
        tb.append(f"{fr.filename}:{fr.lineno}: {line}")
    return {"size_diff_kb": round(st.size_diff / 1024, 1), "size_kb": round(st.size / 1024, 1),
            "count_diff": st.count_diff, "traceback": tb}


async def soak(args: argparse.Namespace) -> dict[str, Any]:
    from companion.clock import MonotonicClock
    from companion.config import load_config
    from companion.link.factory import open_link
    from companion.mission import Mission, param_preflight

    port = 14540 + args.instance
    overrides: dict[str, Any] = {"mission.settle_s": args.hover_s, "link.url": f"udpin://0.0.0.0:{port}",
                                 "link.backend": args.backend}
    for kv in args.set:
        k, _, v = kv.partition("=")
        overrides[k.strip()] = json.loads(v) if v.strip()[:1] in "-0123456789[{tf\"" else v
    cfg = load_config(None, overrides)
    clock = MonotonicClock()
    kw: dict[str, Any] = {"sysid": cfg.link.sysid, "compid": cfg.link.compid}
    if args.bench_rates:
        from harness.lockstep import stream_rates
        kw["stream_rates"] = stream_rates(cfg)
    if args.signing_key:
        from mavcommon.signing import signing_from_file
        kw["signing"] = signing_from_file(args.signing_key, backend=args.backend)
    rec = None
    if args.log:
        from companion.cli import open_recorder
        rec = open_recorder(args.log, cfg, metadata={"command": "soak"})
    link = open_link(cfg.link.url, backend=args.backend, clock=clock, **kw)
    mission = Mission(cfg, link, clock, **({"recorder": rec} if rec is not None else {}))
    if not args.skip_param_check:
        mission.preflight_hook = param_preflight

    me = psutil.Process()
    sitl_proc = psutil.Process(args._sitl_pid) if args._sitl_pid else None
    samples: list[dict[str, float]] = []
    snaps: list[tuple[float, Any, Counter]] = []
    snap_at = sorted(float(x) for x in args.snap_at.split(",")) if args.snap_at else []
    hover_t0: list[float | None] = [None]

    async def sampler() -> None:
        t0 = time.monotonic()
        me.cpu_percent(None)
        if sitl_proc is not None:
            sitl_proc.cpu_percent(None)
        k = 0
        while True:
            await asyncio.sleep(max(0.0, t0 + k * args.every_s - time.monotonic()))
            k += 1
            t = time.monotonic() - t0
            if hover_t0[0] is None and mission.state == "settle":
                hover_t0[0] = t
            s: dict[str, Any] = {"t_s": round(t, 1), "state": mission.state,
                                 "rss_mb": me.memory_info().rss / MB,
                                 "cpu_pct": me.cpu_percent(None)}
            if sitl_proc is not None:
                try:
                    s["sitl_rss_mb"] = sitl_proc.memory_info().rss / MB
                    s["sitl_cpu_pct"] = sitl_proc.cpu_percent(None)
                except psutil.Error:
                    s["sitl_rss_mb"] = None
            if tracemalloc.is_tracing():
                s["traced_mb"] = tracemalloc.get_traced_memory()[0] / MB
            ls = getattr(link, "stats", None)
            if isinstance(ls, dict):
                s["rx_frames"] = ls.get("rx_frames")
            samples.append(s)
            if not args.quiet:
                print(json.dumps({k2: (round(v, 2) if isinstance(v, float) else v) for k2, v in s.items()}),
                      flush=True)
            ht = hover_t0[0]
            if args.tracemalloc and not tracemalloc.is_tracing() and ht is not None \
                    and t - ht >= args.trace_start_s:
                tracemalloc.start(args.frames)
                print(f"tracemalloc on at hover+{t - ht:.0f} s", flush=True)
            while snap_at and ht is not None and t - ht >= snap_at[0]:
                at = snap_at.pop(0)
                w0 = time.perf_counter()
                if args.type_counts:          # gc.get_objects() stalls the loop ~0.3 s
                    gc.collect()
                snaps.append((at, tracemalloc.take_snapshot() if tracemalloc.is_tracing() else None,
                              _type_counts() if args.type_counts else Counter()))
                print(f"snapshot at hover+{at:.0f} s took {time.perf_counter() - w0:.3f} s", flush=True)

    task = asyncio.get_running_loop().create_task(sampler())
    try:
        res = await mission.run(takeover=True)
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        await link.close()
        if rec is not None:
            rec.close()
    out: dict[str, Any] = {"ok": res.ok, "reason": res.reason, "ticks": res.loop.ticks,
                           "missed": res.loop.missed, "hover_s": args.hover_s,
                           "hover_start_s": hover_t0[0], "samples": samples,
                           "link_stats": getattr(link, "stats", None)}
    ht = hover_t0[0] or 0.0
    for key in ("rss_mb", "sitl_rss_mb", "traced_mb"):
        out[f"{key}_slope_mb_per_min"] = slope_mb_per_min(
            [s for s in samples if s["state"] == "settle"], key, ht + args.warmup_s)
    hov = [s for s in samples if s["state"] == "settle"]
    if hov:
        out["cpu_pct_mean_hover"] = sum(s["cpu_pct"] for s in hov) / len(hov)
        sc = [s["sitl_cpu_pct"] for s in hov if s.get("sitl_cpu_pct") is not None]
        out["sitl_cpu_pct_mean_hover"] = sum(sc) / len(sc) if sc else None
    if len(snaps) >= 2:
        (a_t, a, a_c), (b_t, b, b_c) = snaps[0], snaps[-1]
        out["snap_window_s"] = [a_t, b_t]
        diff_types = {k: b_c[k] - a_c.get(k, 0) for k in b_c}
        out["object_count_growth"] = dict(sorted(((k, v) for k, v in diff_types.items() if v),
                                                 key=lambda kv: -kv[1])[:25])
        flt = [tracemalloc.Filter(False, tracemalloc.__file__), tracemalloc.Filter(False, "<frozen *>")]
        if a is not None and b is not None:
            a, b = a.filter_traces(flt), b.filter_traces(flt)
            out["top_growth_traceback"] = [_fmt_stat(st, args.frames)
                                           for st in b.compare_to(a, "traceback")[:args.top]]
            out["top_growth_lineno"] = [_fmt_stat(st, 1) for st in b.compare_to(a, "lineno")[:args.top]]
        if len(snaps) >= 3 and snaps[-2][1] is not None:     # the last window only (steady state)
            (c_t, c, _), b = snaps[-2], snaps[-1][1].filter_traces(flt)
            out["last_window_s"] = [c_t, b_t]
            out["top_growth_lineno_last_window"] = [
                _fmt_stat(st, 1) for st in b.compare_to(c.filter_traces(flt), "lineno")[:args.top]]
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--hover-s", type=float, default=600.0, help="OFFBOARD hover (mission.settle_s)")
    ap.add_argument("--instance", type=int, default=5)
    ap.add_argument("--backend", default="pymavlink", choices=("pymavlink", "mavsdk"))
    ap.add_argument("--every-s", type=float, default=10.0)
    ap.add_argument("--warmup-s", type=float, default=60.0, help="hover seconds excluded from the slope")
    ap.add_argument("--tracemalloc", action="store_true")
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--trace-start-s", type=float, default=5.0,
                    help="hover seconds before tracemalloc starts (it slows the loop ~2x)")
    ap.add_argument("--top", type=int, default=15)
    ap.add_argument("--type-counts", action="store_true",
                    help="also count live objects by type at each snapshot (stalls the loop)")
    ap.add_argument("--snap-at", default="", help="comma-separated hover seconds for snapshots")
    ap.add_argument("--bench-rates", action="store_true", help="stream rates of benchmarks (default: CLI's)")
    ap.add_argument("--signing-key", default=None)
    ap.add_argument("--log", default=None, help="MCAP log (off by default)")
    ap.add_argument("--skip-param-check", action="store_true")
    ap.add_argument("--no-sitl", action="store_true", help="a SITL is already running on --instance")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="config override, e.g. failsafe.stale_telemetry_s=0.5 (a shared machine's "
                         "scheduling hiccups trip the 0.1 s default during a long soak)")
    ap.add_argument("--sitl-param", action="append", default=[], metavar="NAME=VALUE",
                    help="passed to the SITL as --param, e.g. COM_OF_LOSS_T=3")
    ap.add_argument("--out", default=None)
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args(argv)
    sitl = None
    args._sitl_pid = None
    if not args.no_sitl:
        cmd = [sys.executable, "-m", "sitl", "--start", "hover", "--height", "1", "--slope-roll-deg", "10",
               "--instance", str(args.instance), "--no-gcs", "--duration", str(args.hover_s + 120),
               "--params", str(firmware_params.path(firmware_params.ALL_PARAMS))]
        if args.signing_key:
            cmd += ["--signing-key", args.signing_key]
        for kv in args.sitl_param:
            cmd += ["--param", kv]
        sitl = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        args._sitl_pid = sitl.pid
        time.sleep(1.5)
    try:
        out = asyncio.run(soak(args))
    finally:
        if sitl is not None:
            sitl.terminate()
            try:
                sitl.wait(timeout=10)
            except subprocess.TimeoutExpired:
                sitl.kill()
                sitl.wait()
    summary = {k: v for k, v in out.items() if k not in ("samples", "top_growth_traceback", "top_growth_lineno",
                                                         "top_growth_lineno_last_window", "link_stats")}
    print(json.dumps(summary, indent=1, default=str))
    for key in ("top_growth_lineno", "top_growth_lineno_last_window"):
        if out.get(key):
            print(f"{key}:")
            for st in out[key]:
                print(f"  {st['size_diff_kb']:+9.1f} kB {st['count_diff']:+7d}  {st['traceback'][-1]}")
    if args.out:
        pathlib.Path(args.out).write_text(json.dumps(out, indent=1, default=str))
    return 0 if out["ok"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
