"""Figures and a Markdown summary from a recorded MCAP log (``companion report LOG.mcap --out DIR``).

Figures (PNG, matplotlib without pyplot, so no GUI backend and no global state):

- ``roll_tracking.png``   roll (and pitch) estimate vs the landing reference (paper Fig. 3)
- ``height_tracking.png`` height above the slope vs the reference (paper Fig. 4)
- ``trajectory.png``      the landing trajectory: 3-D (north, east, height) + each vs time (Fig. 5)
- ``setpoints.png``       body-rate and thrust setpoints sent to PX4, phases shaded
- ``rc_signals.png``      robust-compensator signals: every ``/control/diag`` field whose name marks
                          it as RC (``rc_*``, ``*dhat*``, ``*delta*``, ``v_*``), one panel per channel
- ``diagnostics.png``     the remaining ``/control/diag`` fields
- ``loop_timing.png``     tick start lateness and compute time (series + histograms)
- ``summary.md``          metrics table, SITL ground truth (``/result``), replay check, timeline

Times are seconds on the log's clock (lockstep runs: simulation time) relative to the first message.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from companion.recording.compare import reference_key
from companion.recording.errors import ReplayError
from companion.recording.log_reader import CALL_COMMAND, RecordedRun
from companion.recording.replay import replay

__all__ = ["make_report", "report_metrics", "ReportSection"]

_PHASE_COLORS = {"hold": "#dddddd", "landing": "#d6e9ff", "cut": "#ffe2cc"}
_CHANNELS = ("height", "roll", "pitch", "yaw")
_RC_PATTERN = re.compile(r"(^rc_|^rc$|dhat|delta|^v_|_v_|^v$|^xi_)")


# ----------------------------------------------------------------------------- data helpers
class _View:
    """Arrays of one run, on a common time origin."""

    def __init__(self, run: RecordedRun) -> None:
        self.run = run
        self.t_origin_ns = run.t_first_ns or 0
        self.t0_s, self.tf_s = self._landing_window()

    def rel(self, t_s: np.ndarray) -> np.ndarray:
        return t_s - self.t_origin_ns * 1e-9

    def series(self, topic: str, name: str) -> tuple[np.ndarray, np.ndarray]:
        t, v = self.run.series(topic, name)
        return self.rel(t), v

    def has(self, topic: str, name: str | None) -> bool:
        return name is not None and self.run.has_topic(topic) and name in self.run.fields(topic)

    def ref(self, channel: str) -> str | None:
        """The ``/control/diag`` field holding the reference of ``channel`` (or None)."""
        if not self.run.has_topic("/control/diag"):
            return None
        return reference_key(self.run.fields("/control/diag"), channel)

    def _landing_window(self) -> tuple[float | None, float | None]:
        t0 = next((c[1] for c in self.run.calls if c[0] == CALL_COMMAND and c[2][0] == "land"), None)
        if t0 is None:
            return None, None
        t0_s = (t0 - self.t_origin_ns) * 1e-9
        try:
            dur = float(json.loads(self.run.metadata["config_json"]["config"])["mission"]["landing_duration_s"])
        except (KeyError, ValueError, TypeError):
            return t0_s, None
        return t0_s, t0_s + dur

    def phase_spans(self) -> list[tuple[str, float, float]]:
        """Contiguous (phase, start, end) from the recorded setpoints."""
        items = sorted((t, sps[-1][-1]) for t, sps in self.run.setpoints.items())
        spans: list[tuple[str, float, float]] = []
        for t_ns, ph in items:
            t = (t_ns - self.t_origin_ns) * 1e-9
            if spans and spans[-1][0] == ph:
                spans[-1] = (ph, spans[-1][1], t)
            else:
                spans.append((str(ph), t, t))
        return spans

    def setpoints(self) -> tuple[np.ndarray, np.ndarray]:
        ts = sorted(self.run.setpoints)
        t = (np.asarray(ts, dtype=float) - self.t_origin_ns) * 1e-9
        v = np.asarray([self.run.setpoints[k][-1][:4] for k in ts], dtype=float).reshape(-1, 4)
        return t, v


def _window(t: np.ndarray, lo: float | None, hi: float | None) -> np.ndarray:
    if lo is None or hi is None:
        return np.zeros(t.shape, dtype=bool)
    return (t >= lo) & (t <= hi)


def _rms(x: np.ndarray) -> float:
    x = x[np.isfinite(x)]
    return float(np.sqrt(np.mean(x * x))) if x.size else math.nan


def _at(t: np.ndarray, v: np.ndarray, when: float | None) -> float:
    """Value of the last finite sample at or before ``when`` (at tf the reference ends)."""
    if when is None or t.size == 0:
        return math.nan
    k = int(np.searchsorted(t, when + 1e-9, side="right"))
    fin = np.flatnonzero(np.isfinite(v[:k]))
    return float(v[fin[-1]]) if fin.size else math.nan


# ----------------------------------------------------------------------------- figures
def _figure(rows: int, cols: int = 1, height_per_row: float = 2.3, width: float = 9.0, **kw: Any):
    from matplotlib.figure import Figure
    fig = Figure(figsize=(width, max(2.8, height_per_row * rows + 0.8)), layout="constrained")
    axes = fig.subplots(rows, cols, squeeze=False, **kw)
    return fig, axes


def _decorate(ax: Any, view: _View, spans: list[tuple[str, float, float]], *, legend: bool = True,
              phase_legend: bool = False) -> None:
    """Phase shading, t0/tf markers, grid, legend (phase entries only where ``phase_legend``)."""
    seen: set[str] = set()
    for ph, a, b in spans:
        color = _PHASE_COLORS.get(ph)
        if color is None or b <= a:
            continue
        ax.axvspan(a, b, color=color, alpha=0.5, lw=0, zorder=0,
                   label=f"phase: {ph}" if phase_legend and ph not in seen else None)
        seen.add(ph)
    for t, name in ((view.t0_s, "t0"), (view.tf_s, "tf")):
        if t is not None:
            ax.axvline(t, color="k", ls=":", lw=0.9)
            ax.annotate(name, (t, 1.0), xycoords=("data", "axes fraction"), xytext=(2, -10),
                        textcoords="offset points", fontsize=8)
    ax.grid(True, alpha=0.3)
    if legend and ax.get_legend_handles_labels()[0]:
        ax.legend(loc="best", fontsize=8)


def _zoom_to_landing(ax: Any, view: _View, t: np.ndarray, margin_s: float = 1.5) -> None:
    if view.t0_s is not None and view.tf_s is not None and t.size:
        ax.set_xlim(max(float(t[0]), view.t0_s - margin_s), min(float(t[-1]), view.tf_s + margin_s))


def _fig_tracking(view: _View, out: Path, spans: list) -> list[Path]:
    made: list[Path] = []
    # roll (+ pitch) -----------------------------------------------------------------------
    chans = [c for c in ("roll", "pitch") if view.has("/estimate", f"{c}_rad")]
    if chans:
        fig, axes = _figure(len(chans) * 2, height_per_row=1.9)
        for i, ch in enumerate(chans):
            t, est = view.series("/estimate", f"{ch}_rad")
            ax, axe = axes[2 * i][0], axes[2 * i + 1][0]
            ax.plot(t, np.degrees(est), lw=1.2, label=f"{ch} estimate")
            rk = view.ref(ch)
            if view.has("/control/diag", rk):
                tr, ref = view.series("/control/diag", rk)
                ax.plot(tr, np.degrees(ref), "--", lw=1.2, label=f"{ch} reference")
                err = np.degrees(np.interp(tr, t, est) - ref) if t.size else ref * np.nan
                axe.plot(tr, err, lw=1.0, color="C3", label=f"{ch} error (estimate − reference)")
            ax.set_ylabel(f"{ch} (deg)")
            axe.set_ylabel("error (deg)")
            _decorate(ax, view, spans, phase_legend=(i == 0))
            _decorate(axe, view, spans)
            _zoom_to_landing(ax, view, t)
            _zoom_to_landing(axe, view, t)
        axes[-1][0].set_xlabel("time (s)")
        fig.suptitle("Attitude tracking during the landing")
        made.append(_save(fig, out / "roll_tracking.png"))
    # height -------------------------------------------------------------------------------
    if view.has("/estimate", "height_m"):
        fig, axes = _figure(2, height_per_row=2.2)
        t, h = view.series("/estimate", "height_m")
        ax, axe = axes[0][0], axes[1][0]
        ax.plot(t, h, lw=1.2, label="height estimate")
        rk = view.ref("height")
        if view.has("/control/diag", rk):
            tr, ref = view.series("/control/diag", rk)
            ax.plot(tr, ref, "--", lw=1.2, label="height reference")
            axe.plot(tr, (np.interp(tr, t, h) - ref) * 1e3, lw=1.0, color="C3",
                     label="height error (estimate − reference)")
        ax.set_ylabel("height above slope (m)")
        axe.set_ylabel("error (mm)")
        axe.set_xlabel("time (s)")
        for a in (ax, axe):
            _decorate(a, view, spans, phase_legend=a is ax)
            _zoom_to_landing(a, view, t)
        fig.suptitle("Height tracking during the landing")
        made.append(_save(fig, out / "height_tracking.png"))
    return made


def _fig_trajectory(view: _View, out: Path, spans: list) -> list[Path]:
    if not all(view.has("/estimate", k) for k in ("north_m", "east_m", "height_m")):
        return []
    from matplotlib.figure import Figure
    t, n = view.series("/estimate", "north_m")
    _, e = view.series("/estimate", "east_m")
    _, h = view.series("/estimate", "height_m")
    fig = Figure(figsize=(13, 6.5), layout="constrained")
    gs = fig.add_gridspec(3, 2, width_ratios=(1.15, 1.0))
    ax3 = fig.add_subplot(gs[:, 0], projection="3d")
    w = _window(t, view.t0_s, view.tf_s)
    pre = t < (view.t0_s if view.t0_s is not None else np.inf)
    post = t > (view.tf_s if view.tf_s is not None else np.inf)
    for mask, label, color in ((pre, "before t0", "0.6"), (w, "landing [t0, tf]", "C0"),
                               (post, "after tf", "C1")):
        if mask.any():
            ax3.plot(n[mask], e[mask], h[mask], color=color, lw=1.5, label=label)
    fin = np.isfinite(n) & np.isfinite(e) & np.isfinite(h)
    if fin.any():       # shadow on the slope surface (height 0) helps to read depth
        ax3.plot(n[fin], e[fin], np.zeros(int(fin.sum())), color="0.8", lw=0.8, label="ground track")
    if w.any():
        k0, k1 = np.flatnonzero(w)[[0, -1]]
        ax3.scatter([n[k0]], [e[k0]], [h[k0]], color="C2", s=30, label="t0", depthshade=False)
        ax3.scatter([n[k1]], [e[k1]], [h[k1]], color="C3", s=30, label="tf", depthshade=False)
    if fin.any():       # equal metres on every axis
        spans3 = [max(float(np.ptp(a[fin])), 0.05) for a in (n, e, h)]
        ax3.set_zlim(0.0, float(np.nanmax(h[fin])) * 1.05)
        spans3[2] = max(spans3[2], float(np.nanmax(h[fin])))
        big = max(spans3)
        ax3.set_box_aspect([max(x, 0.4 * big) for x in spans3])   # near-equal scale, readable
        from matplotlib.ticker import MaxNLocator
        for axis in (ax3.xaxis, ax3.yaxis, ax3.zaxis):
            axis.set_major_locator(MaxNLocator(5))
    ax3.view_init(elev=22, azim=-55)
    ax3.set_xlabel("north (m)")
    ax3.set_ylabel("east (m)")
    ax3.set_zlabel("height (m)")
    ax3.legend(loc="upper left", fontsize=8)
    ax3.set_title("Trajectory (relative to the landing point)")
    for i, (v, label) in enumerate(((n, "north (m)"), (e, "east (m)"), (h, "height (m)"))):
        ax = fig.add_subplot(gs[i, 1])
        ax.plot(t, v, lw=1.1)
        ax.set_ylabel(label)
        _decorate(ax, view, spans, legend=(i == 0), phase_legend=(i == 0))
        if i == 2:
            ax.set_xlabel("time (s)")
    fig.suptitle("Landing trajectory")
    return [_save(fig, out / "trajectory.png")]


def _fig_setpoints(view: _View, out: Path, spans: list) -> list[Path]:
    if not view.run.setpoints:
        return []
    t, v = view.setpoints()
    fig, axes = _figure(4, height_per_row=1.7)
    labels = ("roll rate (deg/s)", "pitch rate (deg/s)", "yaw rate (deg/s)", "thrust (0..1)")
    for j, label in enumerate(labels):
        ax = axes[j][0]
        y = np.degrees(v[:, j]) if j < 3 else v[:, j]
        ax.plot(t, y, lw=0.9, color=f"C{j}")
        ax.set_ylabel(label)
        _decorate(ax, view, spans, legend=(j == 0), phase_legend=(j == 0))
    axes[-1][0].set_xlabel("time (s)")
    fig.suptitle("Setpoints sent to PX4 (SET_ATTITUDE_TARGET, body rates + thrust)")
    return [_save(fig, out / "setpoints.png")]


def _numeric_fields(view: _View, topic: str) -> list[str]:
    msgs = view.run.messages(topic)
    out = []
    for k in view.run.fields(topic):
        if any(isinstance(m.get(k), (int, float)) and not isinstance(m.get(k), bool) for _, m in msgs[:50]) \
                or any(isinstance(m.get(k), (int, float)) for _, m in msgs[-50:]):
            out.append(k)
    return out


def _channel_of(name: str) -> str:
    for ch in _CHANNELS:
        if ch in name:
            return ch
    return "other"


_DIAG_SKIP = {"t_s", "phase", "plan_index", "rc_enabled"}


def _fig_diag(view: _View, out: Path, spans: list) -> list[Path]:
    """RC signals (one panel per channel) and the other controller internals (inputs | states)."""
    if not view.run.has_topic("/control/diag"):
        return []
    refs = {view.ref(ch) for ch in _CHANNELS}
    fields = [f for f in _numeric_fields(view, "/control/diag")
              if f not in _DIAG_SKIP and f not in refs and not f.startswith(("ref_", "y_ref"))]
    rc = [f for f in fields if _RC_PATTERN.search(f)]
    rest = [f for f in fields if f not in rc]
    made = []
    if rc:
        groups: dict[str, list[str]] = {}
        for f in rc:
            groups.setdefault(_channel_of(f), []).append(f)
        order = [c for c in (*_CHANNELS, "other") if c in groups]
        fig, axes = _figure(len(order), height_per_row=1.9)
        for i, ch in enumerate(order):
            ax = axes[i][0]
            for f in groups[ch][:10]:
                ax.plot(*view.series("/control/diag", f), lw=0.9, label=f)
            ax.set_ylabel(ch)
            _decorate(ax, view, spans, phase_legend=(i == 0))
        axes[-1][0].set_xlabel("time (s)")
        fig.suptitle("Robust compensator: output v and disturbance estimate (/control/diag)")
        made.append(_save(fig, out / "rc_signals.png"))
    if rest:
        cells: dict[tuple[str, int], list[str]] = {}
        for f in rest:
            ch = _channel_of(f)
            col = 0 if (ch == "other" or f.startswith("u")) else 1
            cells.setdefault((ch, col), []).append(f)
        rows = [c for c in (*_CHANNELS, "other") if (c, 0) in cells or (c, 1) in cells]
        fig, axes = _figure(len(rows), 2, height_per_row=1.9, width=13)
        for i, ch in enumerate(rows):
            for col in (0, 1):
                ax = axes[i][col]
                names = cells.get((ch, col), [])
                if not names:
                    ax.set_axis_off()
                    continue
                for f in names[:10]:
                    ax.plot(*view.series("/control/diag", f), lw=0.9, label=f)
                ax.set_ylabel(ch)
                _decorate(ax, view, spans, phase_legend=(i == 0 and col == 0))
        axes[0][0].set_title("inputs (LQT u0, commanded, applied) and flags")
        axes[0][1].set_title("observer state and measured outputs")
        for col in (0, 1):
            axes[-1][col].set_xlabel("time (s)")
        fig.suptitle("Controller internals (/control/diag)")
        made.append(_save(fig, out / "diagnostics.png"))
    return made


def _fig_timing(view: _View, out: Path) -> list[Path]:
    if not view.run.has_topic("/loop/timing"):
        return []
    t, late = view.series("/loop/timing", "lateness_us")
    _, comp = view.series("/loop/timing", "compute_us")
    _, missed = view.series("/loop/timing", "missed")
    fig, axes = _figure(2, 2, height_per_row=2.4, width=11, gridspec_kw={"width_ratios": (3, 1)})
    for i, (y, label) in enumerate(((late, "start lateness (µs)"), (comp, "compute time (µs)"))):
        ax, axh = axes[i][0], axes[i][1]
        ax.plot(t, y, lw=0.6, color=f"C{i}")
        ax.set_ylabel(label)
        ax.grid(True, alpha=0.3)
        fin = y[np.isfinite(y)]
        if fin.size:
            p50, p99 = np.percentile(fin, [50, 99])
            ax.axhline(p99, color="k", ls=":", lw=0.8)
            ax.annotate(f"p99 {p99:.0f} µs", (1.0, p99), xycoords=("axes fraction", "data"),
                        xytext=(-70, 3), textcoords="offset points", fontsize=8)
            axh.hist(fin, bins=60, color=f"C{i}")
            axh.set_yscale("log")
            axh.set_xlabel(label)
            axh.set_title(f"p50 {p50:.0f} / p99 {p99:.0f} / max {fin.max():.0f} µs", fontsize=8)
    axes[-1][0].set_xlabel("time (s)")
    n_missed = int(np.nanmax(missed)) if missed.size and np.isfinite(missed).any() else 0
    title = f"Control loop timing ({t.size} ticks, {n_missed} missed slots)"
    both = np.concatenate([late[np.isfinite(late)], comp[np.isfinite(comp)]])
    if both.size and np.all(both == 0):
        title += "\nall zero: the loop ran on a simulated (lockstep) clock, which does not advance during a tick"
    fig.suptitle(title)
    return [_save(fig, out / "loop_timing.png")]


def _save(fig: Any, path: Path) -> Path:
    fig.savefig(path, dpi=110)
    return path


# ----------------------------------------------------------------------------- metrics
def report_metrics(run: RecordedRun) -> dict[str, Any]:
    """Numbers for the summary table (NaN where the log does not have the data)."""
    v = _View(run)
    m: dict[str, Any] = {"duration_s": run.duration_s, "ticks": run.ticks,
                         "setpoints": sum(len(x) for x in run.setpoints.values()),
                         "t0_s": v.t0_s, "tf_s": v.tf_s}
    for ph, a, b in v.phase_spans():
        m[f"phase_{ph}_s"] = m.get(f"phase_{ph}_s", 0.0) + (b - a)
    if v.has("/estimate", "height_m"):
        t, h = v.series("/estimate", "height_m")
        m["height_at_tf_m"] = _at(t, h, v.tf_s)
        if v.has("/control/diag", v.ref("height")):
            tr, ref = v.series("/control/diag", v.ref("height"))
            hi = np.interp(tr, t, h) if t.size else tr * np.nan
            wr = _window(tr, v.t0_s, v.tf_s)
            m["height_rmse_m"] = _rms(hi[wr] - ref[wr])
            m["height_max_abs_error_m"] = float(np.nanmax(np.abs(hi[wr] - ref[wr]))) if wr.any() else math.nan
            m["height_error_at_tf_m"] = _at(tr, hi - ref, v.tf_s)
        if v.has("/estimate", "vz_up_m_s"):
            m["vz_up_at_tf_m_s"] = _at(*v.series("/estimate", "vz_up_m_s"), v.tf_s)
    for ch in ("roll", "pitch"):
        if v.has("/estimate", f"{ch}_rad"):
            t, a = v.series("/estimate", f"{ch}_rad")
            m[f"{ch}_at_tf_deg"] = math.degrees(_at(t, a, v.tf_s))
            if v.has("/control/diag", v.ref(ch)):
                tr, ref = v.series("/control/diag", v.ref(ch))
                ai = np.interp(tr, t, a) if t.size else tr * np.nan
                wr = _window(tr, v.t0_s, v.tf_s)
                m[f"{ch}_rmse_deg"] = math.degrees(_rms(ai[wr] - ref[wr]))
                m[f"{ch}_error_at_tf_deg"] = math.degrees(_at(tr, ai - ref, v.tf_s))
    if run.has_topic("/loop/timing"):
        _, late = run.series("/loop/timing", "lateness_us")
        _, comp = run.series("/loop/timing", "compute_us")
        _, missed = run.series("/loop/timing", "missed")
        for name, arr in (("lateness", late), ("compute", comp)):
            fin = arr[np.isfinite(arr)]
            if fin.size:
                m[f"loop_{name}_p50_us"], m[f"loop_{name}_p99_us"] = (float(x) for x in np.percentile(fin, [50, 99]))
                m[f"loop_{name}_max_us"] = float(fin.max())
        m["loop_missed_slots"] = int(np.nanmax(missed)) if missed.size and np.isfinite(missed).any() else 0
    stats = run.messages("/recorder/stats")
    if stats:
        m["recorder_dropped"] = stats[-1][1].get("dropped")
    elif "recorder_stats" in run.metadata:
        m["recorder_dropped"] = run.metadata["recorder_stats"].get("dropped")
    m["failsafes"] = len(run.messages("/failsafe"))
    return m


_METRIC_LABELS = {
    "duration_s": ("log duration", "s", 1.0), "ticks": ("control ticks", "", 1.0),
    "setpoints": ("setpoints sent", "", 1.0), "t0_s": ("landing start t0", "s", 1.0),
    "tf_s": ("planned touchdown tf", "s", 1.0),
    "height_at_tf_m": ("height estimate at tf", "mm", 1e3),
    "height_error_at_tf_m": ("height error at tf (estimate − reference)", "mm", 1e3),
    "height_rmse_m": ("height RMSE over [t0, tf]", "mm", 1e3),
    "height_max_abs_error_m": ("height max |error| over [t0, tf]", "mm", 1e3),
    "vz_up_at_tf_m_s": ("vertical speed (up) at tf", "m/s", 1.0),
    "roll_at_tf_deg": ("roll at tf", "deg", 1.0), "roll_error_at_tf_deg": ("roll error at tf", "deg", 1.0),
    "roll_rmse_deg": ("roll RMSE over [t0, tf]", "deg", 1.0),
    "pitch_at_tf_deg": ("pitch at tf", "deg", 1.0), "pitch_error_at_tf_deg": ("pitch error at tf", "deg", 1.0),
    "pitch_rmse_deg": ("pitch RMSE over [t0, tf]", "deg", 1.0),
    "loop_lateness_p50_us": ("loop start lateness p50", "µs", 1.0),
    "loop_lateness_p99_us": ("loop start lateness p99", "µs", 1.0),
    "loop_lateness_max_us": ("loop start lateness max", "µs", 1.0),
    "loop_compute_p50_us": ("tick compute time p50", "µs", 1.0),
    "loop_compute_p99_us": ("tick compute time p99", "µs", 1.0),
    "loop_compute_max_us": ("tick compute time max", "µs", 1.0),
    "loop_missed_slots": ("missed loop slots", "", 1.0),
    "recorder_dropped": ("log messages dropped by the recorder", "", 1.0),
    "failsafes": ("failsafe events", "", 1.0),
}


def _cell(v: Any, scale: float = 1.0) -> str:
    if v is None:
        return "—"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            return "—"
        x = v * scale
        return f"{x:.4g}" if abs(x) < 1e5 else f"{x:.0f}"
    s = str(v).replace("|", "\\|").replace("\n", " ")
    return s if len(s) <= 120 else s[:117] + "..."


def _link_budget_section(meta: dict[str, str] | None) -> list[str]:
    """The ``link_budget`` metadata (written by ``companion fly``) as a summary line and a table."""
    if not meta:
        return []
    out = ["", "## Link budget", "", meta.get("summary", "")]
    try:
        rows = json.loads(meta["json"])["rows"]
    except (KeyError, ValueError, TypeError):
        return out
    out += ["", "| direction | message | Hz | frame bytes | bytes/s | note |", "|---|---|---:|---:|---:|---|"]
    for r in rows:
        out.append(f"| {_cell(r.get('dir'))} | {_cell(r.get('name'))} | {_cell(r.get('hz'))} | "
                   f"{_cell(r.get('frame_bytes'))} | {float(r.get('bytes_s', 0)):.0f} | {_cell(r.get('note'))} |")
    return out


def _summary(run: RecordedRun, metrics: dict[str, Any], figures: list[Path],
             replay_line: str | None, labels: dict[str, tuple[str, str, float]] | None = None) -> str:
    out: list[str] = [f"# Flight report: {run.path.name}", ""]
    out.append(f"- log: `{run.path}` ({run.path.stat().st_size / 1e6:.2f} MB, "
               f"{sum(run.topic_counts.values())} messages, {len(run.topic_counts)} topics)")
    if run.notice:
        out.append(f"- **{run.notice}**")
    meta = run.metadata.get("run", {})
    for key, label in (("start_wall_time", "recorded"), ("git_revision", "git revision"),
                       ("git_dirty", "uncommitted changes"), ("seed", "seed"), ("vehicle", "vehicle"),
                       ("version_slope-lander", "slope-lander")):
        if key in meta:
            out.append(f"- {label}: `{meta[key]}`")
    try:
        cfg = json.loads(run.metadata["config_json"]["config"])
        out.append(f"- slope: roll {cfg['slope']['roll_deg']}°, pitch {cfg['slope']['pitch_deg']}°; "
                   f"loop {cfg['loop']['rate_hz']} Hz; landing duration {cfg['mission']['landing_duration_s']} s; "
                   f"RC {'on' if run.rc_enabled else 'off'}")
    except (KeyError, ValueError, TypeError):
        pass
    out += ["", "## Metrics", "", "| metric | value | unit |", "|---|---:|---|"]
    for key, val in metrics.items():
        label, unit, scale = _METRIC_LABELS.get(key) or (labels or {}).get(key) or (key.replace("_", " "), "", 1.0)
        if key.startswith("phase_"):
            label, unit = f"time in phase {key[6:-2]}", "s"
        out.append(f"| {_cell(label)} | {_cell(val, scale)} | {unit} |")
    truth = run.messages("/result")
    truth_meta = {k: v for k, v in run.metadata.items() if "result" in k or "truth" in k}
    if truth or truth_meta:
        out += ["", "## SITL ground truth", "", "| quantity | value |", "|---|---:|"]
        if truth:
            for k, v in truth[-1][1].items():
                out.append(f"| {k} | {_cell(v)} |")
        for name, values in truth_meta.items():
            for k, v in values.items():
                out.append(f"| {name}.{k} | {_cell(v)} |")
    out += _link_budget_section(run.metadata.get("link_budget"))
    if replay_line:
        out += ["", "## Replay check", "", replay_line]
    states = run.messages("/mission/state")
    fails = run.messages("/failsafe")
    if states or fails:
        out += ["", "## Mission timeline", "", "| t (s) | event | details |", "|---:|---|---|"]
        t0 = run.t_first_ns or 0
        events = [(t, d.get("state", "?"), {k: x for k, x in d.items() if k != "state"}) for t, d in states]
        events += [(t, "FAILSAFE", d) for t, d in fails]
        for t, name, info in sorted(events, key=lambda e: e[0]):
            details = ", ".join(f"{k}={_cell(x)}" for k, x in info.items())
            out.append(f"| {(t - t0) * 1e-9:.3f} | {name} | {details} |")
    out += ["", "## Figures", ""]
    for p in figures:
        out.append(f"![{p.stem}]({p.name})")
        out.append("")
    out += ["## Topics", "", "| topic | messages |", "|---|---:|"]
    for tpc in sorted(run.topic_counts):
        out.append(f"| `{tpc}` | {run.topic_counts[tpc]} |")
    return "\n".join(out) + "\n"


@dataclass
class ReportSection:
    """What an extra part of the report adds (``make_report(extra=...)``)."""

    figures: list[Path] = field(default_factory=list)
    metrics: dict[str, Any] = field(default_factory=dict)
    labels: dict[str, tuple[str, str, float]] = field(default_factory=dict)   # key -> label, unit, scale
    files: list[Path] = field(default_factory=list)


def make_report(run: RecordedRun, out_dir: str | Path, *, do_replay: bool = True,
                extra: Callable[[_View, Path, list], ReportSection] | None = None) -> list[Path]:
    """Write the figures and ``summary.md`` into ``out_dir`` (created); returns the paths written.

    ``extra(view, out_dir, phase_spans)`` adds figures, metrics and files (PX4's ULog:
    :func:`companion.recording.report_px4.px4_section`).

    Raises
    ------
    ReplayError
        The log has none of the topics a report is made of.
    OSError
        ``out_dir`` cannot be created or written.
    """
    if not (run.has_topic("/estimate") or run.setpoints or run.has_topic("/loop/timing")):
        raise ReplayError(f"{run.path}: nothing to report (no /estimate, /control/setpoint or "
                          "/loop/timing messages)")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    view = _View(run)
    spans = view.phase_spans()
    figures: list[Path] = []
    figures += _fig_tracking(view, out, spans)
    figures += _fig_trajectory(view, out, spans)
    figures += _fig_setpoints(view, out, spans)
    figures += _fig_diag(view, out, spans)
    figures += _fig_timing(view, out)
    section = extra(view, out, spans) if extra is not None else ReportSection()
    figures += section.figures
    replay_line = None
    if do_replay and run.ticks:
        try:
            rep = replay(run)
            if rep.identical:
                replay_line = (f"Replayed {rep.ticks} ticks at {rep.rtf:.0f}x real time: setpoints "
                               f"bit-identical on all {rep.compared_ticks} compared ticks.")
            else:
                replay_line = (f"Replayed {rep.ticks} ticks: **not identical** — max |setpoint diff| "
                               f"{rep.max_setpoint_abs_diff:.3g}, {rep.differing_ticks} ticks differ, "
                               f"{rep.missing_setpoints} missing / {rep.extra_setpoints} extra setpoints.")
                if rep.same_code is False:
                    replay_line += (" The companion sources changed since the recording "
                                    "(source_sha256 differs), which can explain it.")
        except Exception as exc:  # noqa: BLE001 (the report is still useful without the replay)
            replay_line = f"Replay not possible: {exc}"
    summary = out / "summary.md"
    summary.write_text(_summary(run, {**report_metrics(run), **section.metrics}, figures, replay_line,
                                section.labels))
    return [*figures, summary, *section.files]
