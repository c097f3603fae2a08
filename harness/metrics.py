"""The landing figures: computed from a lockstep run, averaged over seeds, printed as the demo's table.

:func:`compute_metrics` judges a landing from the SITL's ground truth and the per-tick trace
(``--json`` keys of ``companion demo``); :func:`summarize` averages them over runs;
:func:`demo_table` is the table ``companion demo`` and ``companion campaign --replay`` print.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from companion.mission import MissionResult


def compute_metrics(mres: MissionResult, truth: dict[str, Any], tr: dict[str, np.ndarray],
                    sim_s: float, wall_s: float,
                    true_normal_ned: tuple[float, float, float] | None = None) -> dict[str, Any]:
    """The landing's figures from the mission result, the SITL's ground truth ``truth`` and the
    per-tick trace ``tr`` (tracking errors over the planned window ``[t0, tf]``). With a slope
    survey (``slope.source = "auto"``) also the estimate and, given the SITL's plane normal
    ``true_normal_ned``, its error (``slope_estimate_error_rad``); without one these keys are absent."""
    nan = float("nan")
    m: dict[str, Any] = {
        "landed_ok": bool(truth.get("landed_ok", False)) and mres.ok,
        "mission_ok": mres.ok, "mission_reason": mres.reason,
        "touchdown_time_s": truth.get("touchdown_time_s"),
        "touchdown_attitude_error_rad": truth.get("attitude_error_rad"),
        "touchdown_roll_error_rad": truth.get("roll_error_rad"),
        "touchdown_pitch_error_rad": truth.get("pitch_error_rad"),
        "normal_speed_mps": truth.get("normal_speed_mps"),
        "tangential_speed_mps": truth.get("tangential_speed_mps"),
        "landing_point_error_m": truth.get("landing_point_error_m"),
        "leg_spread_m": truth.get("leg_spread_m"),
        "slid_m": truth.get("slid_m"), "tipped": truth.get("tipped"),
        "t0_s": mres.t0_s, "tf_s": mres.tf_s,
        "touchdown_time_error_s": (truth["touchdown_time_s"] - mres.tf_s
                                   if truth.get("touchdown_time_s") is not None and mres.tf_s is not None
                                   else None),
        "sim_s": sim_s, "wall_s": wall_s, "rtf": sim_s / wall_s if wall_s > 0 else nan,
        "loop_ticks": mres.loop.ticks, "loop_missed_ticks": mres.loop.missed,
        "estimator_rejected": sum(mres.rejected.values()),
        "latency_estimate_ms": None if mres.latency_estimate_s is None else float(mres.latency_estimate_s) * 1e3,
        "latency_used_ms": None if mres.latency_used_s is None else float(mres.latency_used_s) * 1e3,
        # go-arounds before the final touchdown or hand-over (the campaign's first-attempt success
        # reads "go_arounds"); the reasons joined by " | " (a CSV cell)
        "go_arounds": mres.go_arounds, "go_around_reasons": " | ".join(mres.go_around_reasons),
    }
    t = tr.get("t", np.zeros(0))
    if mres.t0_s is not None and mres.tf_s is not None and t.size:
        w = (t >= mres.t0_s) & (t <= mres.tf_s)
        if w.any():
            m["roll_rmse_rad"] = float(np.sqrt(np.nanmean((tr["roll"][w] - tr["ref_roll"][w]) ** 2)))
            m["height_rmse_m"] = float(np.sqrt(np.nanmean((tr["height"][w] - tr["ref_height"][w]) ** 2)))
        k = int(np.searchsorted(t, mres.tf_s))
        k = min(max(k - 1, 0), t.size - 1)
        m["height_error_at_tf_m"] = float(tr["height"][k] - tr["ref_height"][k])
        m["roll_error_at_tf_rad"] = float(tr["roll"][k] - tr["ref_roll"][k])
    for key in ("roll_rmse_rad", "height_rmse_m", "height_error_at_tf_m"):
        m.setdefault(key, nan)
    if mres.slope_estimate is not None:
        m.update(slope_estimate_metrics(mres.slope_estimate, true_normal_ned))
    return m


def slope_estimate_metrics(se: dict[str, Any], true_normal_ned: tuple[float, float, float] | None) -> dict[str, Any]:
    """``slope_estimate_*`` figures of a survey: the estimate (deg), its 1-sigma uncertainty, the
    verdict, the survey's duration, and the angle to the true normal (``None`` without a fit)."""
    n = [float(v) for v in se.get("normal_ned", (math.nan,) * 3)]
    err = None
    if true_normal_ned is not None and all(math.isfinite(v) for v in n):
        t = np.asarray(true_normal_ned, dtype=float)
        c = float(np.dot(n, t) / (np.linalg.norm(n) * np.linalg.norm(t)))
        err = math.acos(max(-1.0, min(1.0, c)))
    deg = math.degrees
    return {"slope_estimate_error_rad": err,
            "slope_estimate_roll_deg": deg(se.get("roll_rad", math.nan)),
            "slope_estimate_pitch_deg": deg(se.get("pitch_rad", math.nan)),
            "slope_estimate_std_rad": se.get("normal_std_mrad", math.nan) * 1e-3,
            "slope_estimate_ok": bool(se.get("ok", False)),
            "slope_estimate_reason": se.get("refused_reason", ""),
            "slope_estimate_n_valid": se.get("n_valid", 0),
            "survey_s": se.get("survey_s", math.nan)}


def summarize(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Mean of every numeric metric over runs (NaN-aware), plus counts; booleans become rates."""
    keys = [k for k, v in rows[0].items() if isinstance(v, (int, float)) or v is None]
    out: dict[str, Any] = {"runs": len(rows)}
    for k in keys:
        vals = np.array([float(r[k]) if r.get(k) is not None else np.nan for r in rows], dtype=float)
        out[k] = float(np.nanmean(vals)) if np.isfinite(vals).any() else float("nan")
        if k in ("touchdown_roll_error_rad", "touchdown_attitude_error_rad", "height_error_at_tf_m",
                 "touchdown_time_error_s"):
            out[k + "_mean_abs"] = float(np.nanmean(np.abs(vals))) if np.isfinite(vals).any() else float("nan")
    return out


def demo_table(rows: list[tuple[str, dict[str, Any]]]) -> str:
    """The demo's result table: one column per (name, metrics) row, the figures in display units."""
    keys = [("landed_ok", "landed ok", "{}"),
            ("touchdown_attitude_error_rad", "touchdown attitude error vs slope (mrad)", "{:.2f}", 1e3),
            ("touchdown_roll_error_rad", "touchdown roll error (mrad)", "{:.2f}", 1e3),
            ("height_error_at_tf_m", "height error at tf (mm)", "{:.2f}", 1e3),
            ("roll_rmse_rad", "roll RMSE over [t0, tf] (mrad)", "{:.2f}", 1e3),
            ("height_rmse_m", "height RMSE over [t0, tf] (mm)", "{:.2f}", 1e3),
            ("normal_speed_mps", "normal speed at touchdown (m/s)", "{:.3f}"),
            ("tangential_speed_mps", "tangential speed at touchdown (m/s)", "{:.3f}"),
            ("landing_point_error_m", "landing-point error (m)", "{:.3f}"),
            ("touchdown_time_error_s", "touchdown time - tf (ms)", "{:.1f}", 1e3),
            ("touchdown_time_s", "touchdown time (s, sim)", "{:.3f}"),
            ("tf_s", "planned tf (s, sim)", "{:.3f}"),
            ("slope_estimate_roll_deg", "slope estimate roll (deg)", "{:.3f}"),
            ("slope_estimate_pitch_deg", "slope estimate pitch (deg)", "{:.3f}"),
            ("slope_estimate_error_rad", "slope estimate error vs SITL (mrad)", "{:.2f}", 1e3),
            ("slope_estimate_std_rad", "slope estimate 1-sigma (mrad)", "{:.2f}", 1e3),
            ("survey_s", "survey duration (s, sim)", "{:.1f}"),
            ("sim_s", "simulated time (s)", "{:.1f}"),
            ("wall_s", "wall time (s)", "{:.1f}")]
    # the survey's rows only when a run has one (slope.source = "auto")
    keys = [k for k in keys if not k[0].startswith(("slope_estimate", "survey_"))
            or any(k[0] in m for _, m in rows)]
    w0 = max(len(k[1]) for k in keys)
    head = f"{'':<{w0}}  " + "  ".join(f"{name:>12}" for name, _ in rows)
    lines = [head, "-" * len(head)]
    for spec in keys:
        key, label, fmt = spec[0], spec[1], spec[2]
        scale = spec[3] if len(spec) > 3 else None
        cells = []
        for _, m in rows:
            v = m.get(key)
            if v is None or (isinstance(v, float) and not math.isfinite(v)):
                cells.append(f"{'—':>12}")
            else:
                cells.append(f"{fmt.format(v * scale if scale else v):>12}")
        lines.append(f"{label:<{w0}}  " + "  ".join(cells))
    return "\n".join(lines)


def json_safe(v: Any) -> Any:
    """``v`` for ``json.dumps``: non-finite floats as None, numpy scalars as Python ones, tuples as
    lists, keys as strings (nested dicts and lists too)."""
    if isinstance(v, dict):
        return {str(k): json_safe(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [json_safe(x) for x in v]
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if hasattr(v, "item") and not isinstance(v, (str, bytes)):   # numpy scalars
        return json_safe(v.item())
    return v
