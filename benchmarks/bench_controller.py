"""Speed of the landing controller (companion.controller), CPython, one core.

``controller_step_median_us`` / ``controller_step_p99_us``: one ``Controller.step`` (observer + LQT
law + RC + actuation + diagnostics) during a planned landing, 4 channels, 250 Hz defaults, 10 ms
latency; per repeat the median / 99th percentile over 1000 ticks (the whole 4 s horizon plus the
tail), then the median over repeats.
``lqt_sweep_ms``: the LQT backward sweep for a 4 s horizon at 250 Hz for the 4 decoupled 2-state
channels (``lqt.sweep`` x 4, stationary laws precomputed as in ``Controller.plan``), median over
repeats.
``controller_plan_ms``: all of ``Controller.plan`` (reference with the leg-clearance check + the
4 sweeps), median over repeats.
"""

from __future__ import annotations

import math
import statistics
import time

import numpy as np

from companion.controller.config import CHANNELS, default_config
from companion.controller.lqt import sweep
from companion.controller.pipeline import Controller
from companion.controller.reference import GearGeometry, Slope
from companion.types import StateEstimate

GROUP = "controller"
REPEATS = 7
TICKS = 1100


def _estimates(n: int) -> list[StateEstimate]:
    out = []
    for k in range(n):
        t = k * 0.004
        out.append(StateEstimate(t, 1.0 - 0.2 * t + 0.001 * math.sin(7 * t), -0.2, 0.04 * t, 0.002 * math.sin(t),
                                 0.01 * math.sin(0.5 * t), (0.04, 0.001, 0.0005), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)))
    return out


def run() -> dict[str, float]:
    cfg = default_config()
    ests = _estimates(TICKS + 1)
    med, p99, plan_ms, sweep_ms = [], [], [], []
    perf = time.perf_counter_ns
    for _ in range(REPEATS):
        ctrl = Controller(cfg, Slope(math.radians(10.0)), GearGeometry.symmetric(0.2, 0.15))
        ctrl.step(ests[0], 0.0)
        t0 = time.perf_counter()
        ctrl.plan(ests[0], 0.0)
        plan_ms.append((time.perf_counter() - t0) * 1e3)
        step = ctrl.step
        ts = np.empty(TICKS)
        for k in range(1, TICKS + 1):
            e = ests[k]
            t = k * 0.004
            a = perf()
            step(e, t)
            ts[k - 1] = perf() - a
        ts /= 1e3
        med.append(float(np.median(ts)))
        p99.append(float(np.percentile(ts, 99)))
        # sweep alone, same inputs as plan()
        n = int(round(cfg.duration_s / cfg.dt_s))
        yref = ctrl.current_plan.reference.evaluate(cfg.dt_s * np.arange(n + 1))[0]
        t0 = time.perf_counter()
        for i, ch in enumerate(CHANNELS):
            cc = cfg.channel(ch)
            sweep(ctrl.discrete[ch], cc.q1, cc.s1, cc.r, yref[:, i], 0.0, stationary=ctrl.stationary[ch])
        sweep_ms.append((time.perf_counter() - t0) * 1e3)
    return {
        "controller_step_median_us": statistics.median(med),
        "controller_step_p99_us": statistics.median(p99),
        "lqt_sweep_ms": statistics.median(sweep_ms),
        "controller_plan_ms": statistics.median(plan_ms),
    }


if __name__ == "__main__":
    print(run())
