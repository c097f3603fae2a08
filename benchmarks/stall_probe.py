"""Machine stall probe: how long this machine stops running a process that asks to run.

A process (SCHED_FIFO 50 when permitted, as the control loop runs) sleeps 0.5 ms in a loop and
records every wake-up that comes more than ``--gap-ms`` after the previous one, with its
CLOCK_MONOTONIC time (the same clock in every process on Linux, so gaps can be matched with the
control loop's missed ticks). A gap here is time the kernel or the hypervisor did not give back:
no code of ours can meet a deadline inside it. Prints one JSON object.

    python benchmarks/stall_probe.py --seconds 60
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import time


def probe(seconds: float, gap_ms: float = 3.0, prio: int = 50) -> dict:
    policy = "normal"
    if prio > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
            policy = f"fifo{prio}"
        except (OSError, AttributeError):
            pass
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))    # report what was seen, then exit
    gap_ns = int(gap_ms * 1e6)
    gaps: list[tuple[int, int]] = []          # (end ns, length ns)
    start = prev = time.monotonic_ns()
    end = start + int(seconds * 1e9)
    wakeups = 0
    while prev < end and not stop:
        time.sleep(0.0005)
        now = time.monotonic_ns()
        if now - prev > gap_ns:
            gaps.append((now, now - prev))
        prev = now
        wakeups += 1
    lens = sorted(g[1] / 1e6 for g in gaps)
    seconds = (prev - start) / 1e9
    return {"seconds": seconds, "policy": policy, "wakeups": wakeups, "gap_ms": gap_ms,
            "gaps": len(gaps), "gaps_per_min": len(gaps) / seconds * 60.0,
            "max_gap_ms": lens[-1] if lens else 0.0, "gap_list": gaps}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--gap-ms", type=float, default=3.0)
    ap.add_argument("--prio", type=int, default=50)
    a = ap.parse_args()
    print(json.dumps(probe(a.seconds, a.gap_ms, a.prio)))


if __name__ == "__main__":
    main()
