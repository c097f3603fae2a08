"""Campaign outputs: the per-run CSV (Parquet optional), the summary (JSON + Markdown), the PNG plots."""

from __future__ import annotations

import csv
import dataclasses
import math
from collections import Counter
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from harness.campaign.envelope import CONDITIONS, Envelope
from harness.campaign.stats import (
    clopper_pearson_interval,
    edge_analysis,
    failure_drivers,
    paired_comparison,
    percentiles,
    success_grid,
    wilson_interval,
    wilson_lower_bound,
)
from harness.campaign.success import DEFAULT_CRITERIA, RUN_FAILURES, Failure, SuccessCriteria

ID_COLUMNS = ("campaign_seed", "index", "variant", "rc", "sim_seed", "status", "success", "failures",
              "severity", "reason")
CONDITION_COLUMNS = tuple(CONDITIONS) + ("friction_angle_deg",)
METRIC_COLUMNS = (
    "touchdown_attitude_error_rad", "touchdown_roll_error_rad", "touchdown_pitch_error_rad",
    "normal_speed_mps", "tangential_speed_mps", "slid_m", "leg_spread_m", "landing_point_error_m",
    "landing_point_error_final_m", "touchdown_time_s", "t0_s", "tf_s", "touchdown_time_error_s",
    "all_legs_contact_time_s", "all_legs_delay_s", "legs_in_contact_end", "tipped", "on_patch", "settled",
    "landed_ok", "mission_ok", "mission_reason", "px4_landed", "armed", "failsafe", "roll_rmse_rad",
    "height_rmse_m", "height_error_at_tf_m", "roll_error_at_tf_rad", "loop_ticks", "loop_missed_ticks",
    "estimator_rejected", "kick_t_s", "sim_s", "wall_s", "rtf", "run_wall_s", "worker", "zombie",
)
TAIL_COLUMNS = ("replay",)
# signed errors: their percentiles are taken of the absolute value (summary key "abs_<name>")
SIGNED_METRICS = ("touchdown_roll_error_rad", "touchdown_pitch_error_rad", "height_error_at_tf_m",
                  "roll_error_at_tf_rad", "touchdown_time_error_s")
NOT_METRICS = set(ID_COLUMNS) | set(CONDITION_COLUMNS) | set(TAIL_COLUMNS) | {
    "worker", "zombie", "mission_reason", "tipped", "on_patch", "settled", "landed_ok", "mission_ok",
    "px4_landed", "armed", "failsafe", "t0_s", "tf_s", "touchdown_time_s", "all_legs_contact_time_s",
    "kick_t_s"}


def columns_of(rows: Sequence[Mapping[str, Any]]) -> list[str]:
    """The CSV columns: identification, conditions, metrics in a fixed order, then any other key
    (sorted), then the replay command."""
    fixed = list(ID_COLUMNS) + list(CONDITION_COLUMNS) + list(METRIC_COLUMNS)
    seen = set(fixed) | set(TAIL_COLUMNS)
    extra = sorted({k for r in rows for k in r} - seen)
    return fixed + extra + list(TAIL_COLUMNS)


def _cell(v: Any) -> Any:
    if v is None:
        return ""
    if isinstance(v, float) and not math.isfinite(v):
        return "nan" if v != v else ("inf" if v > 0 else "-inf")
    if isinstance(v, float):
        return repr(float(v))   # round-trips exactly (float(): numpy 2 scalars repr as np.float64(...))
    return v


def write_csv(rows: Sequence[Mapping[str, Any]], path: str | Path) -> list[str]:
    """One row per run, every column of :func:`columns_of`; floats written with ``repr`` (exact)."""
    cols = columns_of(rows)
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=cols, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({c: _cell(r.get(c)) for c in cols})
    return cols


def write_parquet(rows: Sequence[Mapping[str, Any]], path: str | Path) -> bool:
    """Parquet copy of the CSV when pyarrow is installed; returns whether it was written."""
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        return False
    cols = columns_of(rows)
    data = {c: [r.get(c) for r in rows] for c in cols}
    for c, vals in data.items():   # mixed types (e.g. None and float) -> strings where needed
        kinds = {type(v) for v in vals if v is not None}
        if len(kinds) > 1 and not kinds <= {int, float}:
            data[c] = [None if v is None else str(v) for v in vals]
    pq.write_table(pa.table(data), path)
    return True


# --------------------------------------------------------------------------- summary
def metric_names(rows: Sequence[Mapping[str, Any]]) -> list[str]:
    names = [c for c in columns_of(rows) if c not in NOT_METRICS]
    out = []
    for n in names:
        if any(isinstance(r.get(n), (int, float)) and not isinstance(r.get(n), bool) for r in rows):
            out.append(n)
    return out


def metric_percentiles(rows: Sequence[Mapping[str, Any]]) -> dict[str, dict[str, float | int]]:
    out = {}
    for m in metric_names(rows):
        vals = [r.get(m) for r in rows]
        if m in SIGNED_METRICS:
            out[f"abs_{m}"] = percentiles(abs(v) for v in vals if isinstance(v, (int, float)) and v is not None)
        else:
            out[m] = percentiles(vals)
    return out


GO_AROUNDS_KEY = "go_arounds"   # row metric: go-arounds flown before the final touchdown (absent: none)


def go_arounds_of(row: Mapping[str, Any]) -> int:
    """The run's go-around count (the mission's ``go_arounds`` metric; 0 when it has none)."""
    v = row.get(GO_AROUNDS_KEY)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        return 0
    return int(v)


def first_attempt_success(row: Mapping[str, Any]) -> bool:
    """A success without a go-around: the first approach landed (same success definition)."""
    return bool(row.get("success")) and go_arounds_of(row) == 0


def rate_block(rows: Sequence[Mapping[str, Any]], confidence: float) -> dict[str, Any]:
    """Success rate, its intervals and one-sided Wilson lower bound; first-attempt success likewise."""
    n = len(rows)
    k = sum(1 for r in rows if r.get("success"))
    lo, hi = wilson_interval(k, n, confidence)
    cp = clopper_pearson_interval(k, n, confidence)
    k1 = sum(1 for r in rows if first_attempt_success(r))
    lo1, hi1 = wilson_interval(k1, n, confidence)
    return {"runs": n, "successes": k, "success_rate": k / n if n else math.nan,
            "success_ci_low": lo, "success_ci_high": hi, "ci_method": "wilson", "confidence": confidence,
            "clopper_pearson_low": cp[0], "clopper_pearson_high": cp[1],
            # one-sided: the rate is at least this with probability `confidence`
            "success_wilson_lower_bound": wilson_lower_bound(k, n, confidence),
            "first_attempt_successes": k1, "first_attempt_success_rate": k1 / n if n else math.nan,
            "first_attempt_ci_low": lo1, "first_attempt_ci_high": hi1,
            "first_attempt_wilson_lower_bound": wilson_lower_bound(k1, n, confidence),
            "runs_with_go_around": sum(1 for r in rows if go_arounds_of(r) > 0),
            "go_arounds_total": sum(go_arounds_of(r) for r in rows)}


# the edge report: (x condition, x bin width, y condition, y bin width), in the condition's units
EDGE_MAPS = (("slope_inclination_deg", 5.0, "latency_ms", 10.0),
             ("slope_inclination_deg", 5.0, "friction_mu", 0.1))


def _axis_edges(lo: float, hi: float, step: float) -> list[float]:
    n = max(1, math.ceil((hi - lo) / step - 1e-9))
    return [lo + step * i for i in range(n + 1)]


def _axis_range(rows: Sequence[Mapping[str, Any]], envelope: Envelope, name: str) -> tuple[float, float] | None:
    """The envelope's range of ``name`` (a drawn condition), or the rows' [0, max] for a derived one
    (the inclination of a roll/pitch envelope); None when it does not vary."""
    drawn = {n: (lo, hi) for n, lo, hi in envelope.ranges}
    if name in drawn:
        lo, hi = drawn[name]
    else:
        vals = [float(r[name]) for r in rows if isinstance(r.get(name), (int, float)) and math.isfinite(r[name])]
        if not vals:
            return None
        lo, hi = 0.0, max(vals)
    return (lo, hi) if hi > lo else None


def edge_maps(rows: Sequence[Mapping[str, Any]], envelope: Envelope,
              maps: Sequence[tuple[str, float, str, float]] = EDGE_MAPS) -> list[dict[str, Any]]:
    """Success grids (:func:`~harness.campaign.stats.success_grid`) over each pair of ``maps`` that
    the envelope varies, with ``"friction_angle_deg"``: [atan(mu low), atan(mu high)] in degrees,
    the inclinations beyond which the feet cannot hold (the physical limit drawn on the map)."""
    mu = _axis_range(rows, envelope, "friction_mu") or (envelope.range_of("friction_mu") if any(
        n == "friction_mu" for n, _, _ in envelope.ranges) else (0.6, 0.6))
    out = []
    for xk, xs, yk, ys in maps:
        xr, yr = _axis_range(rows, envelope, xk), _axis_range(rows, envelope, yk)
        if xr is None or yr is None:
            continue
        g = success_grid(rows, xk, _axis_edges(*xr, xs), yk, _axis_edges(*yr, ys))
        g["friction_angle_deg"] = [math.degrees(math.atan(m)) for m in mu]
        out.append(g)
    return out


def read_csv(path: str | Path) -> list[dict[str, Any]]:
    """Rows of a campaign's ``runs.csv`` (as :func:`write_csv` wrote them): numbers back to int /
    float, ``True``/``False`` to bool, empty cells to None, the rest kept as text."""
    def value(text: str) -> Any:
        if text == "":
            return None
        if text in ("True", "False"):
            return text == "True"
        for conv in (int, float):
            try:
                return conv(text)
            except ValueError:
                pass
        return text
    with open(path, newline="") as fh:
        return [{k: value(v) for k, v in r.items()} for r in csv.DictReader(fh)]


def failure_counts(rows: Sequence[Mapping[str, Any]]) -> dict[str, int]:
    c: Counter[str] = Counter()
    for r in rows:
        for code in filter(None, str(r.get("failures") or "").split(";")):
            c[code] += 1
    return dict(c.most_common())


def worst_runs(rows: Sequence[Mapping[str, Any]], k: int = 10) -> list[dict[str, Any]]:
    """The ``k`` runs with the highest severity (ties: lowest index first)."""
    ranked = sorted(rows, key=lambda r: (-_f(r.get("severity")), r.get("index", 0), str(r.get("variant"))))
    keep = ("index", "variant", "severity", "failures", "reason", "slope_roll_deg", "slope_pitch_deg",
            "slope_inclination_deg", "slope_azimuth_deg", "friction_mu", "telemetry_latency_ms",
            "mass_factor", "thrust_coeff_factor", "com_offset_m", "wind_speed_m_s", "latency_ms",
            "start_height_m", "yaw_misalignment_deg", "touchdown_attitude_error_rad", "normal_speed_mps",
            "tangential_speed_mps", "slid_m", "replay")
    return [{c: r.get(c) for c in keep} for r in ranked[:k]]


def _f(v: Any) -> float:
    try:
        x = float(v)
    except (TypeError, ValueError):
        return -math.inf
    return -math.inf if x != x else x


def summarize(rows: Sequence[Mapping[str, Any]], envelope: Envelope, *, confidence: float = 0.95,
              worst: int = 10, variants: Sequence[tuple[str, Any]] = (), sweep_key: str | None = None,
              criteria: SuccessCriteria = DEFAULT_CRITERIA, extra: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The campaign summary (JSON-able after :func:`~harness.metrics.json_safe`): pooled success rate and CIs, failure
    counts, percentiles of every metric, the envelope's edge, the worst runs, and per sweep variant
    its own figures plus a paired comparison against the first variant."""
    out: dict[str, Any] = dict(rate_block(rows, confidence))
    out["status_counts"] = dict(Counter(str(r.get("status")) for r in rows).most_common())
    out["failure_counts"] = failure_counts(rows)
    out["success_definition"] = dataclasses.asdict(criteria)
    out["metrics"] = metric_percentiles(rows)
    out["criterion_pass_rates"] = {f.value: 1.0 - out["failure_counts"].get(f.value, 0) / len(rows)
                                   for f in Failure if f not in RUN_FAILURES} if rows else {}
    out["edge"] = edge_analysis(rows, envelope.ranges, confidence=confidence)
    out["failure_drivers"] = failure_drivers(out["edge"])
    out["worst"] = worst_runs(rows, worst)
    out["edge_maps"] = edge_maps(rows, envelope)
    if variants:
        by_var: dict[str, dict[int, Mapping[str, Any]]] = {lab: {} for lab, _ in variants}
        for r in rows:
            by_var.setdefault(str(r.get("variant")), {})[int(r["index"])] = r
        vlist = []
        for lab, value in variants:
            vr = list(by_var.get(lab, {}).values())
            blk = rate_block(vr, confidence)
            blk.update(label=lab, value=value, failure_counts=failure_counts(vr),
                       metrics={m: v for m, v in metric_percentiles(vr).items()
                                if m in ("touchdown_attitude_error_rad", "normal_speed_mps",
                                         "tangential_speed_mps", "slid_m", "height_rmse_m", "roll_rmse_rad")})
            vlist.append(blk)
        out["sweep_key"] = sweep_key
        out["variants"] = vlist
        base_lab = variants[0][0]
        out["comparison"] = [dict(base=base_lab, other=lab, **paired_comparison(
            by_var.get(base_lab, {}), by_var.get(lab, {}),
            ("touchdown_attitude_error_rad", "normal_speed_mps", "tangential_speed_mps", "height_rmse_m")))
            for lab, _ in variants[1:]]
    out["envelope"] = envelope.source
    if extra:
        out.update(extra)
    return out


def _fmt(v: Any, scale: float = 1.0, digits: int = 3) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "—"
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        return f"{v * scale:.{digits}g}"
    return str(v)


def summary_markdown(s: Mapping[str, Any]) -> str:
    """Human-readable summary (also printed by the CLI)."""
    pct = 100.0
    lines = [f"# Landing campaign: {s.get('runs')} runs, seed {s.get('seed')}", ""]
    lines.append(f"- success rate: **{_fmt(s.get('success_rate'), pct, 4)} %** "
                 f"({s.get('successes')}/{s.get('runs')}), {int(100 * s.get('confidence', 0.95))} % CI "
                 f"[{_fmt(s.get('success_ci_low'), pct, 4)}, {_fmt(s.get('success_ci_high'), pct, 4)}] % (Wilson); "
                 f"Clopper-Pearson [{_fmt(s.get('clopper_pearson_low'), pct, 4)}, "
                 f"{_fmt(s.get('clopper_pearson_high'), pct, 4)}] %")
    if s.get("success_wilson_lower_bound") is not None:
        lines.append(f"- success rate at least {_fmt(s.get('success_wilson_lower_bound'), pct, 4)} % "
                     f"(one-sided {int(100 * s.get('confidence', 0.95))} % Wilson lower bound)")
        lines.append(f"- first-attempt success (no go-around): {_fmt(s.get('first_attempt_success_rate'), pct, 4)} % "
                     f"({s.get('first_attempt_successes')}/{s.get('runs')}), lower bound "
                     f"{_fmt(s.get('first_attempt_wilson_lower_bound'), pct, 4)} %; runs with a go-around: "
                     f"{s.get('runs_with_go_around')} ({s.get('go_arounds_total')} go-arounds)")
    lines.append(f"- run status: " + ", ".join(f"{k} {v}" for k, v in s.get("status_counts", {}).items()))
    lines.append(f"- failures (a run can have several): " + (", ".join(
        f"{k} {v}" for k, v in s.get("failure_counts", {}).items()) or "none"))
    if s.get("landings_per_min") is not None:
        lines.append(f"- throughput: {_fmt(s.get('landings_per_min'))} landings/min on {s.get('workers')} "
                     f"workers ({s.get('cluster')}), {_fmt(s.get('wall_s'))} s wall")
    lines.append(f"- envelope: {s.get('envelope')}")
    lines.append("")
    if s.get("variants"):
        lines += [f"## Sweep over `{s.get('sweep_key')}` (same seeds: common random numbers)", "",
                  "| variant | runs | success % | 95 % CI (Wilson) | attitude err p95 (mrad) | tangential speed p95 (m/s) |",
                  "|---|---|---|---|---|---|"]
        for v in s["variants"]:
            m = v.get("metrics", {})
            lines.append(f"| {v['label']} | {v['runs']} | {_fmt(v['success_rate'], pct, 4)} | "
                         f"[{_fmt(v['success_ci_low'], pct, 4)}, {_fmt(v['success_ci_high'], pct, 4)}] | "
                         f"{_fmt(m.get('touchdown_attitude_error_rad', {}).get('p95'), 1e3)} | "
                         f"{_fmt(m.get('tangential_speed_mps', {}).get('p95'))} |")
        lines.append("")
        for c in s.get("comparison", []):
            lines.append(f"- {c['other']} vs {c['base']}: success-rate difference "
                         f"{_fmt(c['success_rate_diff'], pct, 3)} points over {c['pairs']} pairs; discordant "
                         f"pairs {c['base_only']} (only {c['base']} ok) / {c['other_only']} (only {c['other']} ok), "
                         f"exact McNemar p = {_fmt(c['mcnemar_p'])}")
        lines.append("")
    if s.get("criterion_pass_rates"):
        lines += ["## Pass rate of each criterion", "", "| criterion | runs meeting it |", "|---|---|"]
        lines += [f"| {k} | {_fmt(v, pct, 3)} % |" for k, v in s["criterion_pass_rates"].items()]
        lines.append("")
    if s.get("failure_drivers"):
        lines += ["## What drives the failures (failure rate per quarter of the condition's range)", "",
                  "| condition | failure | rate per quarter, low -> high (%) |", "|---|---|---|"]
        for d in s["failure_drivers"]:
            lines.append(f"| {d['condition']} | {d['failure']} | " + " / ".join(_fmt(r, pct, 3) for r in d["rates"]) + " |")
        lines.append("")
    lines += ["## Where it fails (success rate per quarter of each condition's range)", "",
              "| condition | worst quarter | success % per quarter (low -> high) | median: failures / all |",
              "|---|---|---|---|"]
    for e in s.get("edge", [])[:8]:
        wb = e.get("worst_bin") or [math.nan, math.nan]
        lines.append(f"| {e['condition']} | [{_fmt(wb[0])}, {_fmt(wb[1])}] | " + " / ".join(
            _fmt(b["success_rate"], pct, 3) for b in e["bins"]) +
            f" | {_fmt(e['failure_median'])} / {_fmt(e['all_median'])} |")
    for g in s.get("edge_maps", []):
        fa = g.get("friction_angle_deg") or []
        lines += ["", f"## Edge map: success over {g['x']} (rows) x {g['y']} (columns)"
                  + (f"; friction angle atan(mu) {_fmt(min(fa))}-{_fmt(max(fa))}°" if fa else ""), "",
                  f"| {g['x']} \\ {g['y']} | " + " | ".join(
                      f"{_fmt(a)}-{_fmt(b)}" for a, b in zip(g["y_edges"], g["y_edges"][1:])) + " |",
                  "|---|" + "---|" * (len(g["y_edges"]) - 1)]
        for i, (a, b) in enumerate(zip(g["x_edges"], g["x_edges"][1:])):
            lines.append(f"| {_fmt(a)}-{_fmt(b)} | " + " | ".join(
                f"{k}/{n}" if n else "—" for k, n in zip(g["successes"][i], g["n"][i])) + " |")
    lines += ["", "## Metrics (p50 / p95 / p99 / max over the runs that have them)", "",
              "| metric | n | p50 | p95 | p99 | max |", "|---|---|---|---|---|---|"]
    for name, p in s.get("metrics", {}).items():
        lines.append(f"| {name} | {p['n']} | {_fmt(p['p50'])} | {_fmt(p['p95'])} | {_fmt(p['p99'])} | {_fmt(p['max'])} |")
    lines += ["", "## Worst runs", ""]
    for w in s.get("worst", []):
        lines.append(f"- run {w['index']}{' [' + w['variant'] + ']' if w.get('variant') else ''}: severity "
                     f"{_fmt(w['severity'])}, failures `{w['failures'] or '-'}`"
                     f"{' (' + w['reason'] + ')' if w.get('reason') else ''}; slope {_fmt(w['slope_roll_deg'])}°/"
                     f"{_fmt(w['slope_pitch_deg'])}° roll/pitch ({_fmt(w.get('slope_inclination_deg'))}° towards "
                     f"{_fmt(w.get('slope_azimuth_deg'))}°), mu {_fmt(w.get('friction_mu'))}, mass x{_fmt(w['mass_factor'])}, wind "
                     f"{_fmt(w['wind_speed_m_s'])} m/s, latency {_fmt(w['latency_ms'])} ms")
        lines.append(f"  `{w.get('replay')}`")
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------- plots
def write_plots(rows: Sequence[Mapping[str, Any]], out_dir: str | Path, summary: Mapping[str, Any]) -> list[str]:
    """PNG figures (matplotlib Agg): histograms, error vs slope / mass / wind / latency, success per
    condition bin, and the sweep comparison. Returns the file names written."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    out = Path(out_dir)
    written: list[str] = []

    def arr(key: str) -> np.ndarray:
        vals = []
        for r in rows:
            v = r.get(key)
            vals.append(float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else math.nan)
        return np.asarray(vals, dtype=float)

    ok = np.array([bool(r.get("success")) for r in rows], dtype=bool)

    def save(fig, name: str) -> None:
        fig.tight_layout()
        fig.savefig(out / name, dpi=90)
        plt.close(fig)
        written.append(name)

    # histograms
    hist = [("touchdown_attitude_error_rad", 1e3, "attitude error at touchdown (mrad)"),
            ("normal_speed_mps", 1, "normal speed at touchdown (m/s)"),
            ("tangential_speed_mps", 1, "tangential speed at touchdown (m/s)"),
            ("slid_m", 1, "slid after all feet down (m)"),
            ("landing_point_error_m", 1, "landing-point error (m)"),
            ("touchdown_time_error_s", 1, "touchdown time - tf (s)"),
            ("all_legs_delay_s", 1, "first contact -> all four feet (s)"),
            ("height_rmse_m", 1e3, "height RMSE over [t0, tf] (mm)"),
            ("roll_rmse_rad", 1e3, "roll RMSE over [t0, tf] (mrad)")]
    fig, axes = plt.subplots(3, 3, figsize=(12, 9))
    for ax, (key, scale, label) in zip(axes.ravel(), hist):
        x = arr(key) * scale
        fin = np.isfinite(x)
        if fin.any():
            bins = np.histogram_bin_edges(x[fin], bins=min(30, max(5, int(fin.sum() ** 0.5) * 2)))
            ax.hist([x[fin & ok], x[fin & ~ok]], bins=bins, stacked=True, color=["tab:green", "tab:red"],
                    label=["success", "failure"])
        ax.set_xlabel(label)
        ax.set_ylabel("runs")
    if axes[0, 0].get_legend_handles_labels()[0]:
        axes[0, 0].legend(fontsize=8)
    fig.suptitle(f"{len(rows)} landings: success {summary.get('successes')}/{summary.get('runs')}")
    save(fig, "histograms.png")

    att = arr("touchdown_attitude_error_rad") * 1e3
    vt = arr("tangential_speed_mps")

    def scatter_vs(xkey: str, xlabel: str, name: str) -> None:
        x = arr(xkey)
        fig, (a1, a2) = plt.subplots(2, 1, figsize=(7, 7), sharex=True)
        for ax, y, ylabel, ylog in ((a1, att, "attitude error at touchdown (mrad)", True),
                                    (a2, vt, "tangential speed at touchdown (m/s)", False)):
            fin = np.isfinite(y)
            top = np.nanmax(y[fin]) * (1.5 if ylog else 1.1) if fin.any() else 1.0
            ax.scatter(x[fin & ok], y[fin & ok], s=12, c="tab:green", label="success")
            ax.scatter(x[fin & ~ok], y[fin & ~ok], s=12, c="tab:red", label="failure")
            if (~fin).any():
                ax.scatter(x[~fin], np.full((~fin).sum(), top), s=18, marker="x", c="k", label="no touchdown")
            if ylog and fin.any() and np.nanmin(y[fin]) > 0:
                ax.set_yscale("log")
            ax.set_ylabel(ylabel)
        if a1.get_legend_handles_labels()[0]:
            a1.legend(fontsize=8)
        a2.set_xlabel(xlabel)
        save(fig, name)

    scatter_vs("slope_inclination_deg", "slope inclination (deg)", "error_vs_slope.png")
    scatter_vs("mass_factor", "true mass / nominal", "error_vs_mass.png")
    scatter_vs("wind_speed_m_s", "steady wind speed (m/s)", "error_vs_wind.png")
    scatter_vs("latency_ms", "link latency (ms)", "error_vs_latency.png")

    # slope map
    fig, ax = plt.subplots(figsize=(6, 5))
    ax.scatter(arr("slope_roll_deg")[ok], arr("slope_pitch_deg")[ok], s=14, c="tab:green", label="success")
    ax.scatter(arr("slope_roll_deg")[~ok], arr("slope_pitch_deg")[~ok], s=14, c="tab:red", marker="x", label="failure")
    ax.set_xlabel("slope roll (deg)")
    ax.set_ylabel("slope pitch (deg)")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8)
    save(fig, "success_vs_slope_map.png")

    # success per condition bin (the envelope's edge)
    edge = summary.get("edge", [])
    if edge:
        ncol = 4
        nrow = math.ceil(len(edge) / ncol)
        fig, axes = plt.subplots(nrow, ncol, figsize=(3.2 * ncol, 2.4 * nrow), squeeze=False)
        for ax, e in zip(axes.ravel(), edge):
            mids = [(b["lo"] + b["hi"]) / 2 for b in e["bins"]]
            w = (e["bins"][0]["hi"] - e["bins"][0]["lo"]) * 0.9
            rate = [b["success_rate"] if b["n"] else 0.0 for b in e["bins"]]
            err = [[max(0.0, r - b["ci_low"]) for r, b in zip(rate, e["bins"])],
                   [max(0.0, b["ci_high"] - r) for r, b in zip(rate, e["bins"])]]
            ax.bar(mids, rate, width=w, color="tab:blue", yerr=err, capsize=2)
            ax.set_ylim(0, 1.05)
            ax.set_title(e["condition"], fontsize=8)
            ax.tick_params(labelsize=7)
        for ax in axes.ravel()[len(edge):]:
            ax.axis("off")
        fig.suptitle("success rate per quarter of each condition's range (95 % Wilson CI)", fontsize=9)
        save(fig, "success_by_condition.png")

    maps = summary.get("edge_maps", [])
    if maps:
        save(edge_map_figure(rows, maps), "edge_maps.png")

    if summary.get("variants"):
        vs = summary["variants"]
        fig, ax = plt.subplots(figsize=(max(5, 1.2 * len(vs)), 4))
        x = np.arange(len(vs))
        r = np.array([v["success_rate"] for v in vs], dtype=float)
        lo = np.array([v["success_ci_low"] for v in vs], dtype=float)
        hi = np.array([v["success_ci_high"] for v in vs], dtype=float)
        ax.errorbar(x, r, yerr=[r - lo, hi - r], fmt="o", capsize=4)
        ax.set_xticks(x, [str(v["value"]) for v in vs])
        ax.set_xlabel(str(summary.get("sweep_key")))
        ax.set_ylabel("success rate")
        ax.set_ylim(0, 1.05)
        save(fig, "sweep.png")
    return written


AXIS_LABELS = {"slope_inclination_deg": "slope inclination (deg)", "latency_ms": "latency companion -> PX4 (ms)",
               "friction_mu": "foot friction coefficient mu"}


def edge_map_figure(rows: Sequence[Mapping[str, Any]], maps: Sequence[Mapping[str, Any]]):
    """The edge report (matplotlib figure): per map, the success rate per cell (colour, ``k/n``
    written in it), every run as a dot (green success, red cross failure), and the friction angle
    atan(mu): the curve inclination = atan(mu) on an inclination x friction map, the lines at the
    envelope's lowest (and highest) mu on the others. Beyond it a resting vehicle slides whatever the controller does."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, axes = plt.subplots(1, len(maps), figsize=(6.4 * len(maps), 5.4), squeeze=False)
    for ax, g in zip(axes.ravel(), maps):
        xe, ye = np.asarray(g["x_edges"]), np.asarray(g["y_edges"])
        rate = np.asarray(g["success_rate"], dtype=float)
        mesh = ax.pcolormesh(xe, ye, np.ma.masked_invalid(rate).T, cmap="RdYlGn", vmin=0.0, vmax=1.0,
                             alpha=0.75, shading="flat")
        for i in range(len(xe) - 1):
            for j in range(len(ye) - 1):
                n = g["n"][i][j]
                if n:
                    ax.text(0.5 * (xe[i] + xe[i + 1]), 0.5 * (ye[j] + ye[j + 1]), f"{g['successes'][i][j]}/{n}",
                            ha="center", va="center", fontsize=8, color="k")
        x = np.array([_num(r.get(g["x"])) for r in rows])
        y = np.array([_num(r.get(g["y"])) for r in rows])
        ok = np.array([bool(r.get("success")) for r in rows], dtype=bool)
        ax.scatter(x[ok], y[ok], s=10, c="darkgreen", marker="o", label="success", zorder=3)
        ax.scatter(x[~ok], y[~ok], s=14, c="darkred", marker="x", label="failure", zorder=3)
        fa = g.get("friction_angle_deg") or []
        if g["y"] == "friction_mu" and g["x"] == "slope_inclination_deg":
            mu = np.linspace(ye[0], ye[-1], 100)
            ax.plot(np.degrees(np.arctan(mu)), mu, "k--", lw=2, label="friction angle atan(mu)")
        elif g["x"] == "slope_inclination_deg" and fa:
            lo, hi = min(fa), max(fa)
            ax.axvline(lo, color="k", ls="--", lw=2, label=f"friction angle at the lowest mu ({lo:.1f}°)")
            if hi > lo and hi < xe[-1]:
                ax.axvline(hi, color="k", ls=":", lw=2, label=f"... at the highest mu ({hi:.1f}°)")
        ax.set_xlim(xe[0], xe[-1])
        ax.set_ylim(ye[0], ye[-1])
        ax.set_xlabel(AXIS_LABELS.get(g["x"], g["x"]))
        ax.set_ylabel(AXIS_LABELS.get(g["y"], g["y"]))
        ax.set_title(f"success over {g['x']} x {g['y']}", fontsize=9)
        ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.12), ncol=3, frameon=False)
        fig.colorbar(mesh, ax=ax, label="success rate per cell")
    fig.suptitle(f"edge report: {len(rows)} landings (cells: successes/runs)", fontsize=10)
    return fig


def _num(v: Any) -> float:
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else math.nan
