"""Companion resource bounds in real time: a long OFFBOARD hover against ``sitl`` over UDP.

    python benchmarks/bench_link.py --minutes 8                  # memory / CPU over a long hover
    python benchmarks/bench_link.py --minutes 2 --flood 20000    # + 20k forged frames/s at our port
    python benchmarks/bench_link.py --minutes 0.5 --sign         # MAVLink signing on both ends

The companion runs in this process (so its queues can be inspected), the SITL as a subprocess.
The mission is the real one except that its OFFBOARD settle hover lasts ``--minutes`` (then a
user abort hands the vehicle to Hold). Every ``--every`` seconds one line: RSS, CPU % of one core
(this process), Python heap objects, the sizes of every queue the companion keeps, setpoints sent
per second, control-loop misses and lateness, and (with ``--flood``) frames received / dropped by
the signing check / dropped by the kernel. Ends with a fit of RSS vs time (MB/hour) and the
extrapolation to 1 h and 8 h -- an extrapolation, not a measurement.
"""

from __future__ import annotations

import argparse
import asyncio
import gc
import json
import os
import resource
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def rss_mb() -> float:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def udp_drops(port: int) -> int | None:
    """Kernel receive-queue drops of the UDP socket bound to ``port`` (/proc/net/udp)."""
    try:
        with open("/proc/net/udp") as fh:
            next(fh)
            for line in fh:
                f = line.split()
                if int(f[1].split(":")[1], 16) == port:
                    return int(f[-1])
    except (OSError, ValueError, IndexError):
        return None
    return None


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def flood(port: int, rate_hz: float, stop: threading.Event, key_bytes: bytes | None, counter: list) -> None:
    """Forged telemetry at ``rate_hz`` to the companion's port, from another socket (the attacker)."""
    from mavcommon.codec import MavlinkCodec
    from mavcommon.signing import SigningKey, SigningState
    sg = SigningState(SigningKey(key_bytes)) if key_bytes else None   # a *wrong* key
    c = MavlinkCodec(1, 1, signing=sg)
    frames = [c.encode(c.mav.attitude_encode(i, 0.5, 0.3, 0.0, 0.0, 0.0, 0.0)) for i in range(256)]
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    batch = max(1, int(rate_hz / 1000))
    t_next = time.perf_counter()
    i = 0
    while not stop.is_set():
        for _ in range(batch):
            try:
                s.sendto(frames[i & 255], ("127.0.0.1", port))
                counter[0] += 1
            except OSError:
                pass
            i += 1
        t_next += batch / rate_hz
        d = t_next - time.perf_counter()
        if d > 0:
            time.sleep(d)
    s.close()


async def main_async(args) -> dict:
    from companion.clock import MonotonicClock
    from companion.config import load_config
    from companion.link.pymavlink_link import PymavlinkLink
    from companion.mission import Mission
    from companion.recording.mcap_recorder import McapRecorder
    import firmware_params
    from mavcommon.signing import SigningKey, SigningState

    L, P = free_port(), free_port()
    tmp = Path(tempfile.mkdtemp(prefix="bench_link_"))
    key = SigningKey(os.urandom(32)) if args.sign else None
    sitl_cmd = [sys.executable, "-m", "sitl", "--no-gcs", "--params",
                str(firmware_params.path(firmware_params.ALL_PARAMS)),
                "--offboard-local-port", str(L), "--offboard-port", str(P),
                "--duration", str(args.minutes * 60 + 120), "--log-level", "WARNING"]
    if key is not None:
        kf = tmp / "key.hex"
        fd = os.open(kf, os.O_WRONLY | os.O_CREAT, 0o600)
        os.write(fd, key.secret.hex().encode())
        os.close(fd)
        sitl_cmd += ["--signing-key", str(kf)]
    sitl = subprocess.Popen(sitl_cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    await asyncio.sleep(1.0)
    # a starved shared machine must not end the measurement: telemetry may be 1 s stale here
    cfg = load_config(None, {"link.url": f"udpin://127.0.0.1:{P}",
                             "failsafe.stale_telemetry_s": args.stale_s})
    clock = MonotonicClock()
    link = PymavlinkLink(cfg.link.url, clock=clock, signing=SigningState(key) if key else None)
    rec = McapRecorder(tmp / "hover.mcap") if args.log else None
    hover_s = args.minutes * 60.0
    samples: list[dict] = []

    from companion.errors import FailsafeError
    import tracemalloc
    snaps: list = []
    if args.tracemalloc:
        tracemalloc.start(4)
        snaps.append(tracemalloc.take_snapshot())   # before connecting

    class LongHover(Mission):
        async def _watch(self, seconds: float) -> None:   # the settle hover lasts hover_s
            settle = self.state == "settle"
            if settle and args.tracemalloc:
                snaps.append(("hover start", tracemalloc.get_traced_memory()[0]))
            await super()._watch(hover_s if settle else seconds)
            if settle:
                if args.tracemalloc:     # (a snapshot blocks the loop: taken after the hover)
                    snaps.append(("hover end", tracemalloc.get_traced_memory()[0]))
                    snaps.append(tracemalloc.take_snapshot())
                raise FailsafeError("hover measurement done")   # -> hand over to Hold

    mission = LongHover(cfg, link, clock, recorder=rec)
    from companion.types import AttitudeSample
    lag = {"offset": None, "max": 0.0}

    def on_sample(sample, t_ns: int) -> None:      # telemetry age: receive time vs PX4 sample time
        if isinstance(sample, AttitudeSample):
            d = t_ns * 1e-9 - sample.t_boot_s
            if lag["offset"] is None or d < lag["offset"]:
                lag["offset"] = d
            lag["max"] = max(lag["max"], d - lag["offset"])
    link.add_sample_listener(on_sample)
    stop_flood = threading.Event()
    flood_count = [0]
    cpu0, wall0 = time.process_time(), time.monotonic()

    async def sampler() -> None:
        nonlocal cpu0, wall0
        last_sp, last_t = 0, time.monotonic()
        flood_started = False
        while True:
            await asyncio.sleep(args.every)
            now = time.monotonic()
            cpu = time.process_time()
            st = link.stats
            ls = mission.stats
            lat = sorted(ls.lateness_ns[-2000:]) if ls.lateness_ns else [0]
            row = {
                "t_s": round(now - wall0, 1), "state": mission.state, "rss_mb": round(rss_mb(), 2),
                "cpu_pct": round(100 * (cpu - cpu0) / (now - last_t), 1),
                "py_objects": len(gc.get_objects()),
                "setpoints_per_s": round((st["setpoints_sent"] - last_sp) / (now - last_t), 1),
                "loop_missed": ls.missed, "late_p99_ms": round(lat[int(0.99 * (len(lat) - 1))] / 1e6, 3),
                "late_max_ms": round(ls.late_start_max_ns / 1e6, 2),
                "q_recorder": len(getattr(rec, "_q", ())) if rec else 0,
                "rec_dropped": rec.stats.dropped if rec else 0,
                "q_codec_pending_b": link.codec.pending_bytes,
                "q_waiters": sum(len(v) for v in link._waiters.values()),
                "q_statustexts": len(link.statustexts), "q_tasks": len(link._tasks),
                "loopstats_lists": len(ls.lateness_ns),
                # LoopStats keeps two lists of ints (<= 200k each): pointers + int objects
                "loopstats_mb": round((sys.getsizeof(ls.lateness_ns) + sys.getsizeof(ls.duration_ns)
                                       + 28 * 2 * len(ls.lateness_ns)) / 1e6, 2),
                "rx_frames": st["rx_frames"], "rejected_signature": st.get("rejected_signature", 0),
                "kernel_drops": udp_drops(P), "flood_sent": flood_count[0],
                "telemetry_age_max_ms": round(lag["max"] * 1e3, 1),
            }
            lag["max"] = 0.0
            samples.append(row)
            print(json.dumps(row), flush=True)
            cpu0, last_t, last_sp = cpu, now, st["setpoints_sent"]
            if args.flood and not flood_started and mission.state == "settle":
                flood_started = True
                threading.Thread(target=flood, args=(P, args.flood, stop_flood,
                                                     os.urandom(32) if args.sign else None, flood_count),
                                 daemon=True).start()

    task = asyncio.ensure_future(sampler())
    try:
        res = await mission.run(takeover=True)
    finally:
        stop_flood.set()
        task.cancel()
        await link.close()
        if rec is not None:
            rec.close()
        sitl.terminate()
        try:
            sitl.wait(10)
        except subprocess.TimeoutExpired:
            sitl.kill()
    if len(snaps) == 4:
        traced = (snaps[2][1] - snaps[1][1]) / 1e6
        out_tm = {"traced_growth_during_hover_mb": traced}
        print(f"tracemalloc: Python heap grew {traced:.2f} MB during the hover")
        top = snaps[3].compare_to(snaps[0], "lineno")[:12]
        print("tracemalloc: largest growth since before connecting")
        for st in top:
            print(f"  {st.size_diff / 1e6:+8.3f} MB  {st.count_diff:+8d} blocks  {st.traceback[0]}")
    hov = [s for s in samples if s["state"] == "settle"]
    out = {"result": res.reason or "ok", "samples": samples, "maxrss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}
    if len(snaps) == 4:
        out.update(out_tm)
    if len(hov) >= 3:
        import numpy as np
        t = np.array([s["t_s"] for s in hov])
        r = np.array([s["rss_mb"] for s in hov])
        half = len(hov) // 2
        slope, _ = np.polyfit(t[half:], r[half:], 1)     # second half: after warm-up
        out.update(rss_first_mb=float(r[0]), rss_last_mb=float(r[-1]),
                   rss_slope_mb_per_h_second_half=float(slope * 3600),
                   extrapolated_rss_1h_mb=float(r[-1] + slope * (3600 - t[-1])),
                   extrapolated_rss_8h_mb=float(r[-1] + slope * (8 * 3600 - t[-1])),
                   cpu_pct_mean=float(np.mean([s["cpu_pct"] for s in hov[1:]])),
                   setpoints_per_s_min=float(min(s["setpoints_per_s"] for s in hov[1:])),
                   py_objects_first=hov[0]["py_objects"], py_objects_last=hov[-1]["py_objects"])
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--minutes", type=float, default=8.0, help="length of the OFFBOARD hover")
    ap.add_argument("--every", type=float, default=10.0, help="seconds between samples")
    ap.add_argument("--flood", type=float, default=0.0, help="forged frames/s at the companion's port")
    ap.add_argument("--sign", action="store_true", help="MAVLink signing on both ends")
    ap.add_argument("--log", action="store_true", help="record an MCAP log (recorder memory included)")
    ap.add_argument("--tracemalloc", action="store_true", help="print the allocation sites that grew")
    ap.add_argument("--stale-s", type=float, default=1.0,
                    help="failsafe.stale_telemetry_s for the run (default 1.0: CPU-starved CI machines)")
    ap.add_argument("--json", metavar="FILE")
    args = ap.parse_args(argv)
    import logging
    logging.basicConfig(level=logging.ERROR)
    out = asyncio.run(main_async(args))
    summary = {k: v for k, v in out.items() if k != "samples"}
    print(json.dumps(summary, indent=2))
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
