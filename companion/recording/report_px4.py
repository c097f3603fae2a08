"""The PX4 part of ``companion report LOG.mcap --ulog PX4.ulg``: PX4's ULog on the companion's time axis.

Figures (PNG):

- ``px4_height.png``    height: ours vs PX4's EKF (``dist_bottom``, ``-z`` to its resting value) vs ground truth
- ``px4_attitude.png``  roll, pitch: ours vs PX4's ``vehicle_attitude`` vs ground truth
- ``px4_rates.png``     body rates: our setpoints vs PX4's ``vehicle_rates_setpoint`` vs measured
- ``px4_thrust.png``    thrust: ours vs PX4's ``vehicle_thrust_setpoint`` (``-z``)
- ``px4_status.png``    land detector flags, nav_state and arming_state over time
- ``px4_alignment.png`` the clock alignment: receive − boot time of every pair and the fitted offset

Metrics (``px4_*`` keys, in ``summary.md`` and ``px4.json``): the alignment (``px4_align_*``),
the ULog's attitude against the MCAP's ATTITUDE at the same boot time (a check that the two logs are
of the same flight), the lag of PX4's thrust setpoint behind ours (the other link direction: a check
of the alignment), PX4's land-detector and disarm times, and the ground-truth touchdown.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from companion.recording.errors import ReplayError
from companion.recording.log_reader import CALL_SAMPLE, RecordedRun
from companion.recording.report import ReportSection, _decorate, _figure, _save
from companion.recording.ulog_align import (Alignment, UlogData, alignment_pairs, fit_alignment,
                                            quat_roll_pitch, truth_touchdown)

__all__ = ["align_run", "px4_metrics", "px4_figures", "px4_section"]

_LP, _ATT, _GT_LP, _GT_ATT = ("vehicle_local_position", "vehicle_attitude",
                              "vehicle_local_position_groundtruth", "vehicle_attitude_groundtruth")
_LAND_FLAGS = ("landed", "maybe_landed", "ground_contact", "in_descend", "has_low_throttle", "at_rest")


def align_run(run: RecordedRun, u: UlogData) -> Alignment:
    """The clock alignment of ``run`` (read with its ``/link`` topics) to ``u``.

    Raises ReplayError without boot-time pairs or when the two logs do not overlap in boot time.
    """
    recv, boot, _ = alignment_pairs(run.messages, core_samples(run))
    if recv.size < 2:
        raise ReplayError(f"{run.path}: no PX4 boot time recorded (/link/in/ATTITUDE, ... or "
                          "/estimate.t_boot_s): cannot align the ULog")
    if boot.max() < u.start_s or boot.min() > u.last_s:
        raise ReplayError(f"{u.path}: PX4 boot time {u.start_s:.1f}-{u.last_s:.1f} s does not overlap the "
                          f"MCAP's {boot.min():.1f}-{boot.max():.1f} s (logs of different flights?)")
    return fit_alignment(recv, boot)


def core_samples(run: RecordedRun) -> list[tuple[int, Any]]:
    """``(t_ns, sample)`` of the recorded core inputs (received at ``t_ns``)."""
    return [(c[1], c[2]) for c in run.calls if c[0] == CALL_SAMPLE]


def thrust_lag_s(run: RecordedRun, u: UlogData, al: Alignment, max_lag_s: float = 0.2) -> float | None:
    """How much later PX4's ``vehicle_thrust_setpoint`` shows our thrust setpoints, on the aligned
    clock: the lag (2 ms steps) of the least mean |difference| while we command. It is the other
    direction of the link (companion -> PX4), so a negative lag means the alignment is off."""
    if not (run.setpoints and u.has("vehicle_thrust_setpoint", "xyz[2]")):
        return None
    ks = sorted(run.setpoints)
    ts = np.asarray(ks, dtype=float) * 1e-9
    ours = np.asarray([run.setpoints[k][-1][3] for k in ks], dtype=float)
    tb, v = u.get("vehicle_thrust_setpoint", "xyz[2]")
    tp = al.to_companion(tb)
    lo, hi = max(ts[0], tp[0]) + max_lag_s, min(ts[-1], tp[-1]) - max_lag_s
    if hi - lo < 1.0:
        return None
    grid = np.arange(lo, hi, 0.002)
    ref = np.interp(grid, ts, ours)
    lags = np.arange(-max_lag_s, max_lag_s + 1e-9, 0.002)
    cost = [float(np.nanmean(np.abs(np.interp(grid + lag, tp, -v) - ref))) for lag in lags]
    return float(lags[int(np.argmin(cost))])


def _state_time(run: RecordedRun, *names: str) -> float | None:
    for t_ns, d in run.messages("/mission/state"):
        if d.get("state") in names:
            return t_ns * 1e-9
    return None


def _first_rise(t: np.ndarray, v: np.ndarray, after: float) -> float | None:
    k = np.flatnonzero((t >= after) & (v > 0.5))
    return float(t[k[0]]) if k.size else None


def px4_metrics(run: RecordedRun, u: UlogData, al: Alignment, t_origin_s: float) -> dict[str, Any]:
    """The ``px4_*`` numbers (times: seconds on the report's axis; NaN/None where not in the logs)."""
    m: dict[str, Any] = {f"px4_align_{k}": v for k, v in al.to_dict().items()}
    m["px4_thrust_setpoint_lag_s"] = thrust_lag_s(run, u, al)
    if u.has(_ATT, "q[0]"):
        t, _ = u.get(_ATT, "q[0]")
        roll, _ = quat_roll_pitch(*(u.get(_ATT, f"q[{i}]")[1] for i in range(4)))
        att = run.messages("/link/in/ATTITUDE")
        if att:
            b = np.array([d.get("time_boot_ms", math.nan) for _, d in att], dtype=float) * 1e-3
            r = np.array([d.get("roll", math.nan) for _, d in att], dtype=float)
            w = (b >= t[0]) & (b <= t[-1])
            if w.any():
                m["px4_attitude_match_rms_deg"] = math.degrees(
                    float(np.sqrt(np.nanmean((np.interp(b[w], t, roll) - r[w]) ** 2))))
    t_land_cmd = _state_time(run, "landing")
    t_ref = _state_time(run, "settle", "landing")
    if u.has("vehicle_land_detected", "landed"):
        t, v = u.get("vehicle_land_detected", "landed")
        after = float(al.to_boot(t_land_cmd)) if t_land_cmd is not None else -math.inf
        tb = _first_rise(t, v, after)
        m["px4_landed_t_s"] = None if tb is None else float(al.to_companion(tb)) - t_origin_s
    if u.has("vehicle_status", "arming_state"):
        t, v = u.get("vehicle_status", "arming_state")
        armed = np.flatnonzero(v == 2)
        if armed.size and armed[-1] + 1 < v.size:
            m["px4_disarmed_t_s"] = float(al.to_companion(t[armed[-1] + 1])) - t_origin_s
    if t_ref is not None:
        td = truth_touchdown(u, float(al.to_boot(t_ref)))
        if td is not None:
            t_td = float(al.to_companion(td.t_boot_s))
            m["px4_truth_touchdown_t_s"] = t_td - t_origin_s
            m["px4_truth_touchdown_v_down_m_s"] = td.v_down_m_s
            m["px4_truth_touchdown_tilt_mrad"] = td.tilt_mrad
            m["px4_truth_drift_from_takeover_m"] = td.drift_m
            if t_land_cmd is not None:
                td0 = truth_touchdown(u, float(al.to_boot(t_land_cmd)))
                m["px4_truth_drift_from_t0_m"] = None if td0 is None else td0.drift_m
            ours = _state_time(run, "touchdown")
            if ours is not None:
                m["px4_truth_touchdown_minus_ours_s"] = t_td - ours
    return m


PX4_METRIC_LABELS = {
    "px4_align_offset_first_s": ("clock offset companion − PX4 boot, first window", "ms", 1e3),
    "px4_align_offset_last_s": ("clock offset companion − PX4 boot, last window", "ms", 1e3),
    "px4_align_px4_clock_lag_s": ("PX4 clock fell behind over the flight by", "ms", 1e3),
    "px4_align_uncertainty_s": ("alignment uncertainty (window-minimum jitter + field resolution)", "ms", 1e3),
    "px4_align_latency_p50_s": ("receive latency over the aligned clock p50", "ms", 1e3),
    "px4_align_latency_p99_s": ("receive latency over the aligned clock p99", "ms", 1e3),
    "px4_align_pairs": ("boot-time pairs used", "", 1.0),
    "px4_thrust_setpoint_lag_s": ("PX4's thrust setpoint after ours (aligned clocks; < 0: misaligned)", "ms", 1e3),
    "px4_attitude_match_rms_deg": ("ULog roll vs MCAP ATTITUDE roll at the same boot time (RMS)", "deg", 1.0),
    "px4_landed_t_s": ("PX4 land detector: landed", "s", 1.0),
    "px4_disarmed_t_s": ("PX4 disarmed", "s", 1.0),
    "px4_truth_touchdown_t_s": ("ground truth touchdown", "s", 1.0),
    "px4_truth_touchdown_v_down_m_s": ("ground truth touchdown speed (down)", "m/s", 1.0),
    "px4_truth_touchdown_tilt_mrad": ("ground truth touchdown tilt", "mrad", 1.0),
    "px4_truth_drift_from_takeover_m": ("ground truth drift from the takeover point", "m", 1.0),
    "px4_truth_drift_from_t0_m": ("ground truth drift from the landing start t0", "m", 1.0),
    "px4_truth_touchdown_minus_ours_s": ("ground truth touchdown − our touchdown detection", "ms", 1e3),
}


def write_px4_json(path: Path, metrics: dict[str, Any], u: UlogData) -> Path:
    clean = {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in metrics.items()}
    path.write_text(json.dumps({"ulog": str(u.path), **clean}, indent=1) + "\n")
    return path


# ----------------------------------------------------------------------------- figures
def px4_figures(view: Any, u: UlogData, al: Alignment, out: Path, spans: list) -> list[Path]:
    """The ``px4_*.png`` figures; ``view`` is the report's run view (time axis, our series)."""
    def ct(t_boot: np.ndarray) -> np.ndarray:
        return view.rel(al.to_companion(t_boot))

    def finish(fig: Any, ax: Any, ylabel: str, title: str, name: str) -> Path:   # one-panel figure
        ax.set_ylabel(ylabel)
        ax.set_xlabel("time (s)")
        _decorate(ax, view, spans, phase_legend=True)
        fig.suptitle(title)
        return _save(fig, out / name)

    made: list[Path] = []
    # height -------------------------------------------------------------------------------
    fig, axes = _figure(1, height_per_row=3.2)
    ax = axes[0][0]
    if view.has("/estimate", "height_m"):
        ax.plot(*view.series("/estimate", "height_m"), lw=1.2, label="ours (height estimate)")
    if u.has(_LP, "dist_bottom"):
        t, v = u.get(_LP, "dist_bottom")
        ax.plot(ct(t), v, lw=1.0, label="PX4 EKF dist_bottom")
    if u.has(_LP, "z"):
        t, z = u.get(_LP, "z")
        ax.plot(ct(t), -(z - np.median(z[-20:])), lw=1.0, label="PX4 EKF −z (from its resting value)")
    if u.has(_GT_LP, "z"):
        t, z = u.get(_GT_LP, "z")
        ax.plot(ct(t), -(z - np.median(z[-20:])), "k--", lw=1.0, label="ground truth −z (from rest)")
    made.append(finish(fig, ax, "height (m)", "Height: ours vs PX4 EKF vs ground truth", "px4_height.png"))
    # attitude -----------------------------------------------------------------------------
    fig, axes = _figure(2, height_per_row=2.3)
    sources = [(_ATT, "PX4 vehicle_attitude", "-"), (_GT_ATT, "ground truth", "k--")]
    rp = {name: (u.topics[tp]["t_s"], *quat_roll_pitch(*(u.get(tp, f"q[{i}]")[1] for i in range(4))))
          for tp, name, _ in sources if u.has(tp, "q[0]", "q[1]", "q[2]", "q[3]")}
    for i, ch in enumerate(("roll", "pitch")):
        ax = axes[i][0]
        if view.has("/estimate", f"{ch}_rad"):
            t, v = view.series("/estimate", f"{ch}_rad")
            ax.plot(t, np.degrees(v), lw=1.2, label="ours")
        for tp, name, style in sources:
            if name in rp:
                ax.plot(ct(rp[name][0]), np.degrees(rp[name][1 + i]), style, lw=1.0, label=name)
        ax.set_ylabel(f"{ch} (deg)")
        _decorate(ax, view, spans, phase_legend=(i == 0))
    axes[-1][0].set_xlabel("time (s)")
    fig.suptitle("Attitude: ours vs PX4 vs ground truth")
    made.append(_save(fig, out / "px4_attitude.png"))
    # rates --------------------------------------------------------------------------------
    fig, axes = _figure(3, height_per_row=1.9)
    sp_t, sp = view.setpoints() if view.run.setpoints else (np.zeros(0), np.zeros((0, 4)))
    for j, (ch, rs) in enumerate((("roll", "roll"), ("pitch", "pitch"), ("yaw", "yaw"))):
        ax = axes[j][0]
        if sp_t.size:
            ax.plot(sp_t, np.degrees(sp[:, j]), lw=1.0, label="our setpoint")
        if u.has("vehicle_rates_setpoint", rs):
            t, v = u.get("vehicle_rates_setpoint", rs)
            ax.plot(ct(t), np.degrees(v), lw=0.9, label="PX4 vehicle_rates_setpoint")
        if u.has("vehicle_angular_velocity", f"xyz[{j}]"):
            t, v = u.get("vehicle_angular_velocity", f"xyz[{j}]")
            ax.plot(ct(t), np.degrees(v), lw=0.7, alpha=0.8, label="PX4 measured (vehicle_angular_velocity)")
        ax.set_ylabel(f"{ch} rate (deg/s)")
        _decorate(ax, view, spans, legend=(j == 0), phase_legend=(j == 0))
    axes[-1][0].set_xlabel("time (s)")
    fig.suptitle("Body rates: our setpoints vs PX4's rate setpoint vs measured")
    made.append(_save(fig, out / "px4_rates.png"))
    # thrust -------------------------------------------------------------------------------
    fig, axes = _figure(1, height_per_row=2.8)
    ax = axes[0][0]
    if sp_t.size:
        ax.plot(sp_t, sp[:, 3], lw=1.0, label="our thrust setpoint (0..1)")
    if u.has("vehicle_thrust_setpoint", "xyz[2]"):
        t, v = u.get("vehicle_thrust_setpoint", "xyz[2]")
        ax.plot(ct(t), -v, lw=0.9, label="PX4 vehicle_thrust_setpoint −z")
    made.append(finish(fig, ax, "thrust (normalised)", "Thrust: ours vs PX4's thrust setpoint", "px4_thrust.png"))
    # land detector + nav state ------------------------------------------------------------
    fig, axes = _figure(2, height_per_row=2.3)
    ax = axes[0][0]
    flags = [f for f in _LAND_FLAGS if u.has("vehicle_land_detected", f)]
    for k, f in enumerate(flags):
        t, v = u.get("vehicle_land_detected", f)
        ax.step(ct(t), k * 1.5 + (v > 0.5), where="post", lw=1.2, label=f)
    ax.set_yticks([k * 1.5 + 0.5 for k in range(len(flags))], flags, fontsize=8)
    _decorate(ax, view, spans, legend=False)
    ax.set_title("PX4 land detector (each flag: low = false, high = true)", fontsize=9)
    ax = axes[1][0]
    for name, style in (("nav_state", "-"), ("arming_state", "--")):
        if u.has("vehicle_status", name):
            t, v = u.get("vehicle_status", name)
            ax.step(ct(t), v, style, where="post", lw=1.2, label=name)
    ax.set_ylabel("PX4 vehicle_status")
    ax.set_xlabel("time (s)")
    _decorate(ax, view, spans)
    fig.suptitle("PX4 land detector and mode (nav_state 14 = OFFBOARD, 18 = LAND; arming_state 2 = armed)")
    made.append(_save(fig, out / "px4_status.png"))
    # alignment ----------------------------------------------------------------------------
    recv, boot, used = alignment_pairs(view.run.messages, core_samples(view.run))
    if recv.size:
        fig, axes = _figure(1, height_per_row=3.0)
        ax = axes[0][0]
        ax.plot(boot, (recv - boot - al.offset_first_s) * 1e3, ".", ms=1.5, alpha=0.5,
                label=f"receive − boot time ({recv.size} pairs: {', '.join(k.rsplit('/', 1)[-1] for k in used)})")
        ax.plot(al.knots_boot_s, (al.knots_offset_s - al.offset_first_s) * 1e3, "r-", lw=1.2,
                label=f"offset (lower envelope, ±{al.uncertainty_s * 1e3:.1f} ms)")
        ax.set_xlabel("PX4 boot time (s)")
        ax.set_ylabel(f"− {al.offset_first_s:.3f} s (ms)")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best", fontsize=8)
        fig.suptitle("Clock alignment: companion time − PX4 boot time")
        made.append(_save(fig, out / "px4_alignment.png"))
    return made


def px4_section(u: UlogData) -> Any:
    """``make_report(extra=px4_section(u))``: the run (read with its ``/link`` topics) aligned to
    ``u``; figures, ``px4_*`` metrics and ``px4.json``. ReplayError when the logs cannot be aligned."""
    def section(view: Any, out: Path, spans: list) -> ReportSection:
        al = align_run(view.run, u)
        metrics = px4_metrics(view.run, u, al, view.t_origin_ns * 1e-9)
        return ReportSection(figures=px4_figures(view, u, al, out, spans), metrics=metrics,
                             labels=PX4_METRIC_LABELS, files=[write_px4_json(out / "px4.json", metrics, u)])
    return section
