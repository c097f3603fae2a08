"""Recording and replay costs.

Figures
-------
replay_rtf            flight seconds per wall second of ``parallel_replay.replay_log`` (end to end,
                      as ``companion replay`` does it: a forked process reads the log while the core
                      replays the calls it streams; ``replay_parallel_read`` = 1 if it forked in
                      every repeat, 0 if it fell back to one process); median of 5. The log
                      is the lockstep SITL demo with a 53 s settle (``replay_demo_log`` = 1; a 60 s
                      flight of 250 Hz ticks, ~700 telemetry samples/s, every MAVLink message) or,
                      without the demo, a synthetic 60 s flight written through Mission's logging
                      methods.
replay_sequential_rtf the same with ``read_log`` then ``replay`` in one process (no overlap).
replay_core_rtf       the same, ``replay`` only (reading excluded).
replay_read_s         seconds to read the log; ``replay_flight_s``: its flight (tick) seconds.
replay_replay_s       seconds of ``replay``: FlightCore construction + the call loop + the comparison.
replay_bare_core_s    seconds of the FlightCore alone on the same calls (construction + on_sample /
                      command / tick, nothing else): the part of the replay that is not ours.
replay_read_share     read / (read + replay): the decoding's share of ``companion replay``.
replay_real_controller 1 if the real ``companion.controller.pipeline.Controller`` ran, 0 if the
                      stand-in (the controller was not importable).
record_overhead_us    p99 of the control tick's duration with McapRecorder minus with NullRecorder:
                      a 250 Hz ``run_fixed_rate`` loop on the monotonic clock, each tick ~100 µs
                      of FlightCore-like work + the 10 log calls a Mission tick makes; blocks of
                      1 s alternate between the two recorders in one run (so machine noise hits
                      both); median over 6 pairs. ``/loop/timing`` is logged after the tick, as
                      Mission does (it wakes the writer, which then encodes in the idle gap).
record_lateness_overhead_us  the same for the tick's start lateness p99 (GIL hand-back of the
                      writer thread shows up here, not in the tick duration).
record_log_call_us    mean cost of one ``log()`` call with a 16-field dict (bursts of 10 calls).
"""

from __future__ import annotations

import asyncio
import dataclasses
import json
import math
import statistics
import sys
import tempfile
import time
import types
from pathlib import Path

import numpy as np

GROUP = "recording"


# ----------------------------------------------------------------------------- stand-in controller
class _StubPlan:
    def __init__(self, tf_s: float, t0_s: float = 0.0, h0: float = 0.0) -> None:
        self.tf_s, self.t0_s, self.h0 = tf_s, t0_s, h0


class _StubController:
    """Used only when the real controller cannot be imported (it is written concurrently)."""

    touchdown_height_m = 0.1

    def __init__(self, cfg, slope, gear=None):
        self.slope_roll, self.t0, self.h0, self.i = slope.roll_rad, None, 0.0, 0.0

    def plan(self, est, t_s):
        lp = self.compute_plan(self.plan_request(est, t_s))
        self.install_plan(lp)
        return lp

    def plan_request(self, est, t_s):          # the core's split plan API (request/compute/install)
        return (est.height_m, t_s)

    def compute_plan(self, req):
        return _StubPlan(req[1] + 4.0, req[1], req[0])

    def install_plan(self, lp):
        self.t0, self.h0 = lp.t0_s, lp.h0

    def step(self, est, t_s):
        from companion.types import RateThrustSetpoint
        s = 0.0 if self.t0 is None else _smooth((t_s - self.t0) / 4.0)
        ref_h = est.height_m if self.t0 is None else self.h0 * (1 - s)
        ref_r = self.slope_roll * s
        self.i += (ref_h - est.height_m) * 0.004
        return (RateThrustSetpoint(4.0 * (ref_r - est.roll_rad), 0.0, 0.0,
                                   0.5 + 2.0 * (ref_h - est.height_m) + self.i),
                _StubDiag((ref_h, ref_r, 0.0, 0.0)))


class _StubDiag:
    def __init__(self, y_ref):
        self.y_ref = y_ref

    def as_dict(self):
        return {"y_ref_height": self.y_ref[0], "y_ref_roll": self.y_ref[1], "y_ref_pitch": 0.0}


def _smooth(x: float) -> float:
    x = min(1.0, max(0.0, x))
    return x * x * (3 - 2 * x)


def _real_controller_available() -> bool:
    try:
        import companion.controller.pipeline  # noqa: F401
    except Exception:  # noqa: BLE001
        return False
    return True


def _install_stub() -> None:
    mod = types.ModuleType("companion.controller.pipeline")
    mod.Controller = _StubController
    sys.modules["companion.controller.pipeline"] = mod


# ----------------------------------------------------------------------------- synthetic flight
class _DummyLink:
    status = None

    def send_rates(self, sp, t_boot_ms):
        pass


def write_flight(path: Path, hold_s: float = 55.0, landing_s: float = 4.0, after_s: float = 1.0) -> None:
    """A 60 s flight logged through the Mission's own logging methods (lossless recorder)."""
    from companion.clock import ManualClock
    from companion.config import AppConfig, MissionConfig, to_dict
    from companion.estimation.estimator import euler_to_dcm, slope_normal_ned
    from companion.mission import Mission
    from companion.recording.mcap_recorder import McapRecorder
    from companion.types import AttitudeSample, DistanceSample, LocalPositionSample

    cfg = dataclasses.replace(AppConfig(), mission=MissionConfig(landing_duration_s=landing_s))
    rng = np.random.default_rng(0)
    clock = ManualClock(0)
    with McapRecorder(path, block_when_full=True) as rec:
        m = Mission(cfg, _DummyLink(), clock, recorder=rec)
        rec.metadata("config_json", {"config": json.dumps(to_dict(cfg)), "rc_enabled": "true"})
        sr = math.radians(cfg.slope.roll_deg)
        n = slope_normal_ned(sr, 0.0)
        mount = cfg.estimator.rangefinder_pos_frd_m
        period = cfg.loop.period_ns
        k = 0
        while k * period <= (hold_s + landing_s + after_s) * 1e9:
            t_ns = k * period
            t = t_ns * 1e-9
            s = _smooth((t - hold_s) / landing_s)
            h = max(0.1, 1.0 * (1 - s)) + 0.002 * rng.standard_normal()
            roll, pitch, yaw = sr * s + 0.002 * rng.standard_normal(), 0.0, 0.05
            p = (0.0, 0.0, -h)
            R = euler_to_dcm(roll, pitch, yaw)
            o = [p[i] + sum(R[i][j] * mount[j] for j in range(3)) for i in range(3)]
            d = -sum(n[i] * o[i] for i in range(3)) / sum(n[i] * R[i][2] for i in range(3))
            tb = 100.0 + t
            clock.advance_to(t_ns)
            smp = [AttitudeSample(tb, roll, pitch, yaw, 0.0, 0.0, 0.0)]
            if k % 2 == 0:
                smp.append(LocalPositionSample(tb, p, (0.0, 0.0, 0.0)))
            if k % 5 == 0:
                smp.append(DistanceSample(tb, d, 0.02, 8.0))
            for x in smp:
                rec.log_mavlink("in", type(x).__name__, {"time_boot_ms": int(tb * 1e3), "v": [0.1, 0.2]},
                                b"\xfd" * 30, t_ns)
                m._on_sample(x, t_ns)
            if k == 10:
                m._command("hold")
            if t >= hold_s and m.core.t0_s is None and m.core.phase.value == "hold":
                m._command("land")
            m._tick(t_ns)
            m._on_timing(t_ns, t_ns + 20_000, t_ns + 150_000, 0)
            k += 1


def write_demo_flight(path: Path, settle_s: float = 53.0) -> bool:
    """The lockstep SITL demo (real MAVLink, controller, estimator) with a 53 s settle: a 60 s
    flight of control ticks at ~700 telemetry samples/s. False if the demo is not available."""
    try:
        from companion.config import load_config
        from harness.lockstep import DemoOptions, run_lockstep
        from companion.recording.mcap_recorder import McapRecorder
    except ImportError:
        return False
    cfg = load_config(None, {"mission.settle_s": settle_s})
    with McapRecorder(path, block_when_full=True) as rec:
        asyncio.run(run_lockstep(cfg, DemoOptions(max_sim_s=settle_s + 50.0), recorder=rec))
    return True


def _bare_core(run) -> float:
    """Seconds of the FlightCore alone on the recorded calls (what the replay cannot make faster)."""
    from companion.core import FlightCore
    from companion.recording.replay import CALL_COMMAND, CALL_SAMPLE, build_config, quiet_gc
    cfg, rc, _ = build_config(run)
    t0 = time.perf_counter()
    with quiet_gc():                        # as the replay runs it
        core = FlightCore(cfg, rc_enabled=rc)
        on_sample, tick, command = core.on_sample, core.tick, core.command
        for code, t_ns, payload in run.calls:
            if code == CALL_SAMPLE:
                on_sample(payload, t_ns)
            elif code == CALL_COMMAND:
                try:
                    command(payload[0], t_ns, **payload[1])
                except (RuntimeError, ValueError, TypeError):
                    pass
            else:
                tick(t_ns)
    return time.perf_counter() - t0


def bench_replay(repeats: int = 5) -> dict[str, float]:
    from companion.recording.parallel_replay import replay_log
    from companion.recording.replay import REPLAY_KEEP_TOPICS, read_log, replay
    real = _real_controller_available()
    if not real:
        _install_stub()
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "flight.mcap"
        try:
            demo = real and write_demo_flight(p)
        except Exception:  # noqa: BLE001 (the demo is being written concurrently: fall back)
            demo = False
        if not demo:
            write_flight(p)
        rtf, seq_rtf, core_rtf, read_s, replay_s, bare_s, forked = [], [], [], [], [], [], []
        for _ in range(repeats):
            # end to end, as `companion replay` does it: the log read by a forked process while
            # the core replays (parallel_replay.replay_log)
            t0 = time.perf_counter()
            _, rep = replay_log(p)
            t1 = time.perf_counter()
            rtf.append(rep.flight_s / (t1 - t0))
            forked.append(float(rep.parallel_read))
            if not rep.identical:
                raise RuntimeError(f"replay not bit-identical (max diff {rep.max_setpoint_abs_diff})")
            # the same, one after the other in one process (the split of the work)
            t0 = time.perf_counter()
            run = read_log(p, keep_topics=REPLAY_KEEP_TOPICS)
            t1 = time.perf_counter()
            rep = replay(run)
            t2 = time.perf_counter()
            seq_rtf.append(rep.flight_s / (t2 - t0))
            core_rtf.append(rep.flight_s / (t2 - t1))
            read_s.append(t1 - t0)
            replay_s.append(t2 - t1)
            if not rep.identical:
                raise RuntimeError(f"replay not bit-identical (max diff {rep.max_setpoint_abs_diff})")
            bare_s.append(_bare_core(run))
    r, c = statistics.median(read_s), statistics.median(replay_s)
    return {"replay_rtf": statistics.median(rtf), "replay_parallel_read": min(forked),
            "replay_sequential_rtf": statistics.median(seq_rtf), "replay_core_rtf": statistics.median(core_rtf),
            "replay_read_s": r, "replay_replay_s": c, "replay_bare_core_s": statistics.median(bare_s),
            "replay_read_share": r / (r + c), "replay_flight_s": rep.flight_s,
            "replay_real_controller": float(real), "replay_demo_log": float(demo)}


# ----------------------------------------------------------------------------- record overhead
_EST = {"t_boot_s": 1.0, "height_m": 1.0, "vz_up_m_s": 0.1, "roll_rad": 0.1, "pitch_rad": 0.0,
        "yaw_rad": 0.3, "p_rad_s": 0.0, "q_rad_s": 0.0, "r_rad_s": 0.0, "north_m": 1.0, "east_m": 2.0,
        "down_m": -1.0, "vn_m_s": 0.0, "ve_m_s": 0.0, "vd_m_s": 0.0, "valid": True}
_DIAG = {f"d{i}": 0.1 * i for i in range(20)}
_SAMPLE = {"kind": "AttitudeSample", "t_boot_s": 1.0, "roll_rad": 0.1, "pitch_rad": 0.0, "yaw_rad": 0.3,
           "rollspeed_rad_s": 0.0, "pitchspeed_rad_s": 0.0, "yawspeed_rad_s": 0.0}
_MAV = {"mavpackettype": "ATTITUDE", "time_boot_ms": 1, "roll": 0.1, "pitch": 0.0, "yaw": 0.3,
        "rollspeed": 0.0, "pitchspeed": 0.0, "yawspeed": 0.0}
_A = np.eye(12) * 0.99 + 0.001


def _work() -> float:
    """~100 µs of controller-like Python + numpy work."""
    x = np.ones(12)
    for _ in range(10):
        x = _A @ x
    s = 0.0
    for i in range(250):
        s += math.sin(i * 0.01) * 1.0001
    return float(x[0]) + s


def _make_tick(rec):
    def tick(t_ns: int) -> bool:
        rec.log("/core/sample", t_ns, _SAMPLE)
        rec.log_mavlink("in", "ATTITUDE", _MAV, b"\xfd" * 40, t_ns)
        rec.log("/core/sample", t_ns, _SAMPLE)
        rec.log_mavlink("in", "LOCAL_POSITION_NED", _MAV, b"\xfd" * 40, t_ns)
        rec.log("/core/tick", t_ns, {"t_ns": t_ns})
        _work()
        rec.log("/control/setpoint", t_ns, {"roll_rate_rad_s": 0.1, "pitch_rate_rad_s": 0.0,
                                            "yaw_rate_rad_s": 0.0, "thrust_norm": 0.5, "phase": "hold"})
        rec.log_mavlink("out", "SET_ATTITUDE_TARGET", _MAV, b"\xfd" * 50, t_ns)
        rec.log("/estimate", t_ns, _EST)
        rec.log("/control/diag", t_ns, _DIAG)
        return True
    return tick


def _make_on_timing(rec):
    def on_timing(deadline: int, start: int, end: int, missed: int) -> None:   # as Mission does
        rec.log("/loop/timing", end, {"deadline_ns": deadline, "start_ns": start, "end_ns": end,
                                      "missed": missed, "lateness_us": (start - deadline) / 1e3,
                                      "compute_us": (end - start) / 1e3})
    return on_timing


async def _block(rec, seconds: float) -> tuple[float, float]:
    from companion.clock import MonotonicClock
    from companion.loop import LoopStats, run_fixed_rate
    clock = MonotonicClock()
    stats = LoopStats()
    n_ticks = int(seconds * 250)
    inner = _make_tick(rec)
    count = 0

    def tick(t_ns: int) -> bool:
        nonlocal count
        inner(t_ns)
        count += 1
        return count < n_ticks

    await run_fixed_rate(clock, 4_000_000, tick, stats=stats, on_timing=_make_on_timing(rec))
    dur = np.asarray(list(stats.duration_ns)[10:], dtype=float) / 1e3      # (a deque: a ring)
    late = np.asarray(list(stats.lateness_ns)[10:], dtype=float) / 1e3
    return float(np.percentile(dur, 99)), float(np.percentile(late, 99))


def bench_record_overhead(pairs: int = 6, block_s: float = 1.0) -> dict[str, float]:
    from companion.recording.base import NullRecorder
    from companion.recording.mcap_recorder import McapRecorder
    d_dur, d_late = [], []
    with tempfile.TemporaryDirectory() as d:
        with McapRecorder(Path(d) / "overhead.mcap") as rec:
            null = NullRecorder()
            asyncio.run(_block(rec, 0.5))                       # warm up (schemas, channels)
            for i in range(pairs):
                order = (null, rec) if i % 2 == 0 else (rec, null)
                res = {}
                for r in order:
                    res[id(r)] = asyncio.run(_block(r, block_s))
                d_dur.append(res[id(rec)][0] - res[id(null)][0])
                d_late.append(res[id(rec)][1] - res[id(null)][1])
            fields = {f"f{i}": float(i) for i in range(16)}
            spent = 0.0
            for b in range(1000):                 # bursts of 10 calls, as in a tick
                t0 = time.perf_counter()
                for i in range(10):
                    rec.log("/bench/call", b, fields)
                spent += time.perf_counter() - t0
                time.sleep(0.0005)
            call_us = spent / 10_000 * 1e6
            dropped = rec.stats.dropped
    return {"record_overhead_us": statistics.median(d_dur),
            "record_lateness_overhead_us": statistics.median(d_late),
            "record_log_call_us": call_us, "record_dropped_in_bench": float(dropped)}


def run() -> dict[str, float]:
    out = bench_record_overhead()
    out.update(bench_replay())
    return out


if __name__ == "__main__":
    print(json.dumps(run()))
