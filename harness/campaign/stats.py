"""Campaign statistics: binomial confidence intervals, percentiles, paired comparisons, edge finding.

Pure functions on plain numbers and row dicts (no I/O).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np
from scipy import stats as _st

PERCENTILES = (50, 95, 99)


def _check_kn(k: int, n: int, confidence: float) -> None:
    if not (isinstance(k, (int, np.integer)) and isinstance(n, (int, np.integer)) and 0 <= k <= n):
        raise ValueError(f"expected integers 0 <= k <= n, got k={k!r}, n={n!r}")
    if not (0.0 < confidence < 1.0):
        raise ValueError(f"confidence: expected in (0, 1), got {confidence!r}")


def wilson_interval(k: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion ``k / n``; ``(0, 1)`` for ``n = 0``.

    ``(p + z^2/2n -+ z sqrt(p(1-p)/n + z^2/4n^2)) / (1 + z^2/n)``, ``z`` the two-sided normal quantile.

    Raises
    ------
    ValueError
        Not ``0 <= k <= n`` integers, or ``confidence`` outside (0, 1).
    """
    _check_kn(k, n, confidence)
    if n == 0:
        return 0.0, 1.0
    z = float(_st.norm.ppf(0.5 + confidence / 2.0))
    p = k / n
    den = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    lo, hi = centre - half, centre + half
    # exact ends at k = 0 / k = n (the formula gives them up to rounding)
    return (0.0 if k == 0 else max(0.0, lo)), (1.0 if k == n else min(1.0, hi))


def wilson_lower_bound(k: int, n: int, confidence: float = 0.95) -> float:
    """One-sided Wilson score lower bound: the true rate is at least this with probability
    ``confidence`` (the lower end of the two-sided interval at ``2 confidence - 1``, i.e. ``z =
    Phi^-1(confidence)``, 1.645 at 95 %); 0 for ``n = 0``. The issue's target reads "Wilson lower
    bound >= 99 %" on this figure.

    Raises
    ------
    ValueError
        As :func:`wilson_interval`; ``confidence`` must be in (0.5, 1).
    """
    if not (0.5 < confidence < 1.0):
        raise ValueError(f"confidence: expected in (0.5, 1), got {confidence!r}")
    return wilson_interval(k, n, 2.0 * confidence - 1.0)[0]


def success_grid(rows: Sequence[Mapping[str, Any]], x_key: str, x_edges: Sequence[float],
                 y_key: str, y_edges: Sequence[float]) -> dict[str, Any]:
    """Success counts of ``rows`` over a 2-D grid of two conditions (an edge map).

    Cell ``[i][j]`` holds the rows with ``x_edges[i] <= row[x_key] < x_edges[i + 1]`` and the same
    for y along ``j`` (the last cell of each axis includes its upper edge); rows outside the grid,
    or without both values, are left out.

    Returns
    -------
    dict
        ``{"x": x_key, "y": y_key, "x_edges", "y_edges", "n": [[..]], "successes": [[..]],
        "success_rate": [[..]] (NaN in empty cells), "runs_outside": int}``; the lists are indexed
        ``[x bin][y bin]``.

    Raises
    ------
    ValueError
        Fewer than 2 edges on an axis, or edges not strictly increasing.
    """
    xe, ye = np.asarray(x_edges, dtype=float), np.asarray(y_edges, dtype=float)
    for key, e in ((x_key, xe), (y_key, ye)):
        if e.ndim != 1 or e.size < 2 or not np.all(np.diff(e) > 0):
            raise ValueError(f"edges of {key}: expected >= 2 strictly increasing values, got {e.tolist()}")
    nx, ny = xe.size - 1, ye.size - 1
    n = np.zeros((nx, ny), dtype=int)
    k = np.zeros((nx, ny), dtype=int)
    outside = 0

    def cell(e: np.ndarray, v: float) -> int:
        if not (e[0] <= v <= e[-1]):
            return -1
        return min(int(np.searchsorted(e, v, side="right")) - 1, e.size - 2)

    for r in rows:
        x, y = r.get(x_key), r.get(y_key)
        if not (_is_num(x) and _is_num(y)) or not (math.isfinite(x) and math.isfinite(y)):
            outside += 1
            continue
        i, j = cell(xe, float(x)), cell(ye, float(y))
        if i < 0 or j < 0:
            outside += 1
            continue
        n[i, j] += 1
        k[i, j] += bool(r.get("success"))
    rate = np.where(n > 0, k / np.maximum(n, 1), math.nan)
    return {"x": x_key, "y": y_key, "x_edges": xe.tolist(), "y_edges": ye.tolist(), "n": n.tolist(),
            "successes": k.tolist(), "success_rate": rate.tolist(), "runs_outside": outside}


def clopper_pearson_interval(k: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Clopper-Pearson ("exact") interval: Beta quantiles, ``(0, 1)`` for ``n = 0``.

    Raises
    ------
    ValueError
        As :func:`wilson_interval`.
    """
    _check_kn(k, n, confidence)
    if n == 0:
        return 0.0, 1.0
    a = 1.0 - confidence
    lo = 0.0 if k == 0 else float(_st.beta.ppf(a / 2, k, n - k + 1))
    hi = 1.0 if k == n else float(_st.beta.ppf(1 - a / 2, k + 1, n - k))
    return lo, hi


def percentiles(values: Iterable[Any], qs: Sequence[float] = PERCENTILES) -> dict[str, float | int]:
    """``{"n": finite count, "p50": .., "p95": .., "p99": .., "max": ..}`` over the finite values
    (linear interpolation, numpy's default); NaN figures when there are none."""
    arr = np.array([float(v) for v in values if _is_num(v)], dtype=float)
    arr = arr[np.isfinite(arr)]
    out: dict[str, float | int] = {"n": int(arr.size)}
    for q in qs:
        out[f"p{q:g}"] = float(np.percentile(arr, q)) if arr.size else math.nan
    out["max"] = float(arr.max()) if arr.size else math.nan
    return out


def _is_num(v: Any) -> bool:
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool)


def mcnemar_exact_p(b: int, c: int) -> float:
    """Two-sided exact McNemar p-value for the discordant pair counts ``b`` (A ok, B not) and ``c``
    (B ok, A not): ``min(1, 2 P[X <= min(b, c)])``, ``X ~ Bin(b + c, 1/2)``; 1.0 with no discordant pair."""
    n = b + c
    if n == 0:
        return 1.0
    return float(min(1.0, 2.0 * _st.binom.cdf(min(b, c), n, 0.5)))


def paired_comparison(base: Mapping[int, Mapping[str, Any]], other: Mapping[int, Mapping[str, Any]],
                      metrics: Sequence[str]) -> dict[str, Any]:
    """Compare two variants run on the same (seed, index) pairs (common random numbers).

    ``base`` / ``other``: index -> row. Returns the pair count, the discordant counts
    (``base_only`` ok in base only, ``other_only``), the exact McNemar p-value, the success-rate
    difference (other - base) and, per metric, the median and p95 of the paired differences.
    """
    idx = sorted(set(base) & set(other))
    b = sum(1 for i in idx if base[i].get("success") and not other[i].get("success"))
    c = sum(1 for i in idx if other[i].get("success") and not base[i].get("success"))
    n = len(idx)
    out: dict[str, Any] = {
        "pairs": n, "base_only": b, "other_only": c, "mcnemar_p": mcnemar_exact_p(b, c),
        "success_rate_diff": ((sum(bool(other[i].get("success")) for i in idx)
                               - sum(bool(base[i].get("success")) for i in idx)) / n) if n else math.nan,
        "metric_diff": {},
    }
    for m in metrics:
        d = []
        for i in idx:
            x, y = base[i].get(m), other[i].get(m)
            if _is_num(x) and _is_num(y) and math.isfinite(x) and math.isfinite(y):
                d.append(float(y) - float(x))
        arr = np.asarray(d)
        out["metric_diff"][m] = {"n": int(arr.size),
                                 "median": float(np.median(arr)) if arr.size else math.nan,
                                 "p95_abs": float(np.percentile(np.abs(arr), 95)) if arr.size else math.nan}
    return out


def _codes(row: Mapping[str, Any]) -> set[str]:
    return set(filter(None, str(row.get("failures") or "").split(";")))


def edge_analysis(rows: Sequence[Mapping[str, Any]], ranges: Sequence[tuple[str, float, float]],
                  bins: int = 4, confidence: float = 0.95) -> list[dict[str, Any]]:
    """Where in the envelope the failures are: per condition, the success rate in ``bins`` equal-width
    bins of its range, and the spread between the best and the worst bin.

    Returns one entry per sampled (non-fixed) condition, sorted by ``spread`` (largest first):
    ``{"condition", "bins": [{"lo", "hi", "n", "success_rate", "ci_low", "ci_high",
    "failure_rates": {code: fraction}}], "spread", "worst_bin", "failure_median", "all_median"}``.
    """
    all_codes = sorted(set().union(*(_codes(r) for r in rows))) if rows else []
    out = []
    for name, lo, hi in ranges:
        if lo == hi:
            continue
        edges = np.linspace(lo, hi, bins + 1)
        vals = np.array([float(v) if _is_num(v := r.get(name)) else math.nan for r in rows])
        if rows and not np.isfinite(vals).any():
            continue   # a column the rows do not have (e.g. an older campaign's CSV)
        ok = np.array([bool(r.get("success")) for r in rows])
        b_out = []
        for j in range(bins):
            sel = (vals >= edges[j]) & ((vals < edges[j + 1]) if j < bins - 1 else (vals <= edges[j + 1]))
            n = int(sel.sum())
            k = int(ok[sel].sum())
            ci = wilson_interval(k, n, confidence)
            in_bin = [r for r, s_ in zip(rows, sel) if s_]
            rates = {c: (sum(1 for r in in_bin if c in _codes(r)) / n if n else math.nan) for c in all_codes}
            b_out.append({"lo": float(edges[j]), "hi": float(edges[j + 1]), "n": n,
                          "success_rate": k / n if n else math.nan, "ci_low": ci[0], "ci_high": ci[1],
                          "failure_rates": rates})
        rates = [b["success_rate"] for b in b_out if b["n"] > 0]
        spread = (max(rates) - min(rates)) if rates else math.nan
        worst = min((b for b in b_out if b["n"] > 0), key=lambda b: b["success_rate"], default=None)
        fail_vals = vals[~ok & np.isfinite(vals)]
        out.append({"condition": name, "bins": b_out, "spread": spread,
                    "worst_bin": [worst["lo"], worst["hi"]] if worst else None,
                    "failure_median": float(np.median(fail_vals)) if fail_vals.size else math.nan,
                    "all_median": float(np.nanmedian(vals)) if vals.size else math.nan})
    out.sort(key=lambda e: -e["spread"] if math.isfinite(e["spread"]) else math.inf)
    return out


def failure_drivers(edge: Sequence[Mapping[str, Any]], top: int = 10, min_bin_runs: int = 5) -> list[dict[str, Any]]:
    """The (condition, failure) pairs whose failure rate changes most across the condition's range:
    from :func:`edge_analysis`'s bins with at least ``min_bin_runs`` runs, the spread max - min of
    the rate of that failure code. Informative even when (almost) every run fails.

    Returns up to ``top`` entries ``{"condition", "failure", "rates": [per bin], "spread",
    "rises_with": bool}`` (``rises_with``: the rate is higher in the last bin than in the first).
    """
    out = []
    for e in edge:
        bins = [b for b in e["bins"] if b["n"] >= min_bin_runs]
        if len(bins) < 2:
            continue
        for code in bins[0].get("failure_rates", {}):
            rates = [b["failure_rates"][code] for b in bins]
            out.append({"condition": e["condition"], "failure": code,
                        "bins": [[b["lo"], b["hi"]] for b in bins], "rates": rates,
                        "spread": max(rates) - min(rates), "rises_with": rates[-1] > rates[0]})
    out.sort(key=lambda d: -d["spread"])
    return out[:top]
