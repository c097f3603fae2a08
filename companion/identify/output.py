"""Writing what identify found: the vehicle file (a normal companion config) and the report.

``vehicle.toml`` holds the tables of the ``--config`` file it started from (if any) with the
identified keys replaced, each with a comment giving its uncertainty and the fit it comes from,
and an ``[identify.result]`` table (uncertainties, fit quality, what PX4 said) that the config
loader accepts and ``companion fly`` ignores. A refused identification writes no vehicle file
(the CLI exits 1 with the reason); the report is written either way.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path
from typing import Any

import numpy as np

from companion.config import _toml_value, set_dotted
from companion.identify.analyse import AXES, IdentifyResult, Signals, signals
from companion.identify.fit import model_response
from companion.identify.procedure import FlightData

_BARE = re.compile(r"^[A-Za-z0-9_-]+$")

#: where each identified key comes from (a comment in vehicle.toml)
SOURCES = {
    "controller.latency_s": "TIMESYNC round trip (up + down link), median",
    "controller.vehicle.hover_thrust_norm": "g / thrust gain (IMU -acc_z per unit collective, hover + steps)",
    "controller.vehicle.rate_tau_s": "rate doublets: lag (2 zeta/wn of the second order where chosen, else first order after the link; roll, pitch, yaw)",
    "controller.lateral.rate_tau_s": "rate doublets: first-order lag after a dead time (pitch, roll)",
    "controller.lateral.rate_delay_s": "rate doublets: dead time beyond the link latency (roll/pitch mean)",
    "controller.lateral.thrust_delay_s": "collective steps: dead time beyond the link + thrust lag",
    "touchdown.thrust_lag_s": "link latency + thrust dead time + 2 thrust lags",
    "touchdown.range_std_m": "rangefinder noise (at rest on the ground, else in the hover)",
    "estimator.kf_height_std_m": "LOCAL_POSITION_NED z noise in the hover (white part)",
    "estimator.kf_vel_std_m_s": "LOCAL_POSITION_NED vz noise in the hover (white part)",
    "controller.lateral.obs_pos_std_m": "LOCAL_POSITION_NED x/y noise in the hover (white part)",
    "controller.lateral.obs_vel_std_m_s": "LOCAL_POSITION_NED vx/vy noise in the hover (white part)",
    "controller.lateral.obs_sample_s": "LOCAL_POSITION_NED sample period as received",
    "controller.lateral.drag_1_s": "accelerometer body x/y vs body velocity over the flight (horizontal drag per mass)",
    "gear.height_m": "rangefinder at rest + its mount's body z: the CoM height at touchdown",
}


def _key(k: str) -> str:
    return k if _BARE.match(k) else json.dumps(k)


def _val(v: Any) -> str:
    if isinstance(v, (np.floating, np.integer)):
        v = v.item()
    if isinstance(v, float) and math.isfinite(v):
        return repr(round(v, 6)) if abs(v) >= 1e-4 else repr(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_val(x) for x in v) + "]"
    return _toml_value(v)


def _scalars(d: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in d.items() if not isinstance(v, dict) and v is not None
            and not (isinstance(v, float) and not math.isfinite(v))}


def to_toml_text(data: dict[str, Any], comments: dict[str, str] | None = None, header: str = "") -> str:
    """Nested dict -> TOML text; ``comments`` dotted key -> a comment line above the key."""
    comments = comments or {}
    out = [header] if header else []

    def emit(table: dict[str, Any], path: list[str]) -> None:
        sc = _scalars(table)
        if sc and path:
            out.append(f"[{'.'.join(_key(p) for p in path)}]")
        for k, v in sc.items():
            c = comments.get(".".join([*path, k]))
            if c:
                out.append(f"# {c}")
            out.append(f"{_key(k)} = {_val(v)}")
        if sc:
            out.append("")
        for k, v in table.items():
            if isinstance(v, dict):
                emit(v, [*path, k])

    emit(data, [])
    return "\n".join(out)


def result_table(res: IdentifyResult) -> dict[str, Any]:
    """The ``[identify.result]`` table."""
    fits = {name: {"model": f.model, "r2": f.r2, "rmse": f.rmse, "tau_s": f.tau_s, "delay_s": f.delay_s,
                   "gain": f.gain, **({"wn_rad_s": f.wn_rad_s, "zeta": f.zeta} if f.model == "second_order" else {})}
            for name, f in res.fits.items()}
    std = {k: v for k, v in res.std.items() if not (isinstance(v, float) and not math.isfinite(v))}
    measured = {k: v for k, v in res.measured.items() if isinstance(v, (int, float, str))}
    for k, v in res.measured.items():
        if isinstance(v, dict) and all(isinstance(x, (int, float)) for x in v.values()):
            measured[k] = v
    out: dict[str, Any] = {"refused": not res.ok, "std": std, "fit": fits, "measured": measured}
    if res.timesync is not None:
        out["timesync"] = res.timesync.as_dict()
    return out


def vehicle_toml(res: IdentifyResult, base: dict[str, Any] | None = None) -> str:
    """The vehicle file's text: ``base`` (a config dict) with the identified values set."""
    data: dict[str, Any] = json.loads(json.dumps(base or {}))
    for key, v in res.values.items():
        set_dotted(data, key, v)
    ident = data.setdefault("identify", {})
    ident["result"] = result_table(res)
    comments = {}
    for key in res.values:
        s = res.std.get(key)
        unc = (f" ± {_val(s)}" if isinstance(s, (list, float)) and not (isinstance(s, float) and not math.isfinite(s))
               else "")
        comments[key] = f"identified{unc}: {SOURCES.get(key, '')}"
    header = ("# Written by `companion identify`: a companion configuration (companion fly --config THIS).\n"
              "# Identified keys carry their one-sigma uncertainty; [identify.result] has the fits.\n")
    return to_toml_text(data, comments, header)


# ----------------------------------------------------------------------------- report
def write_report(out_dir: str | Path, d: FlightData, res: IdentifyResult) -> list[Path]:
    """``summary.json``, ``summary.md`` and PNG fit plots in ``out_dir``; the files written."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files = []
    summary = {"accepted": res.ok, "refused": res.refused, "notes": res.notes, "values": res.values,
               "std": res.std, "fits": {k: f.as_dict() for k, f in res.fits.items()},
               "measured": res.measured, "timesync": res.timesync.as_dict() if res.timesync else None,
               "blocks": d.blocks, "px4_params": d.px4_params}
    p = out / "summary.json"
    p.write_text(json.dumps(summary, indent=2, default=float))
    files.append(p)
    lines = ["# companion identify", "", f"**{'accepted' if res.ok else 'REFUSED'}**", ""]
    lines += [f"- refused: {r}" for r in res.refused] + [f"- note: {n}" for n in res.notes]
    lines += ["", "| key | value | ± 1σ |", "|---|---|---|"]
    for k, v in res.values.items():
        lines.append(f"| `{k}` | {_val(v)} | {_val(res.std.get(k, math.nan))} |")
    lines += ["", "| fit | model | τ (s) | dead time (s) | gain | r² |", "|---|---|---|---|---|---|"]
    for k, f in res.fits.items():
        lines.append(f"| {k} | {f.model} | {f.tau_s:.4f} | {f.delay_s:.4f} | {f.gain:.4g} | {f.r2:.4f} |")
    if d.sp:
        lines += _plots(out, d, res, files)
    p = out / "summary.md"
    p.write_text("\n".join(lines) + "\n")
    files.append(p)
    return files


def _plots(out: Path, d: FlightData, res: IdentifyResult, files: list[Path]) -> list[str]:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    sig: Signals = signals(d)
    lines = [""]
    tf = res.fits.get("thrust")
    if tf is not None and "hover" in d.blocks:
        t0 = d.blocks["hover"][0]
        t1 = d.blocks.get("thrust", d.blocks["hover"])[1]
        w = sig.imu[(sig.imu[:, 1] >= t0) & (sig.imu[:, 1] < t1 + 0.3)]
        vd = np.interp(w[:, 1], sig.pos[:, 1], sig.pos[:, 7])
        ym = model_response(sig.sp[:, 0], sig.sp[:, 4], w[:, 1], tf, vd[:, None])
        fig, ax = plt.subplots(2, 1, figsize=(9, 5), sharex=True)
        m = (sig.sp[:, 0] >= t0) & (sig.sp[:, 0] < t1 + 0.3)
        ax[0].step(sig.sp[m, 0] - t0, sig.sp[m, 4], where="post", label="collective sent")
        ax[0].set_ylabel("thrust (norm)")
        ax[1].plot(w[:, 1] - t0, -w[:, 4], ".", ms=2, label="IMU -acc_z")
        ax[1].plot(w[:, 1] - t0, ym, label=f"fit: K {tf.gain:.3f}, τ {tf.tau_s * 1e3:.1f} ms, "
                                           f"delay {tf.delay_s * 1e3:.1f} ms (r² {tf.r2:.3f})")
        ax[1].set_ylabel("m/s²")
        ax[1].set_xlabel("s from the hover start")
        for a in ax:
            a.legend(fontsize=8)
        fig.tight_layout()
        p = out / "thrust_fit.png"
        fig.savefig(p, dpi=90)
        plt.close(fig)
        files.append(p)
        lines.append(f"![thrust]({p.name})")
    fig, axs = plt.subplots(3, 1, figsize=(9, 8))
    for i, name in enumerate(AXES):
        if name not in res.fits or name not in d.blocks:
            continue
        t0, t1 = d.blocks[name]
        w = sig.att[(sig.att[:, 1] >= t0) & (sig.att[:, 1] < t1 + 0.3)]
        a = axs[i]
        m = (sig.sp[:, 0] >= t0) & (sig.sp[:, 0] < t1 + 0.3)
        a.step(sig.sp[m, 0] - t0, sig.sp[m, 1 + i], where="post", lw=0.8, label="rate sent")
        a.plot(w[:, 1] - t0, w[:, 5 + i], ".", ms=2, label="ATTITUDE rate")
        for key, style in ((name, "-"), (f"{name}_so", "--")):
            f = res.fits[key]
            a.plot(w[:, 1] - t0, model_response(sig.sp[:, 0], sig.sp[:, 1 + i], w[:, 1], f), style,
                   label=f"{f.model}: τ {f.tau_s * 1e3:.1f} ms, delay {f.delay_s * 1e3:.1f} ms, r² {f.r2:.3f}")
        a.set_ylabel(f"{name} rad/s")
        a.legend(fontsize=7)
    axs[-1].set_xlabel("s from the block start")
    fig.tight_layout()
    p = out / "rate_fits.png"
    fig.savefig(p, dpi=90)
    plt.close(fig)
    files.append(p)
    lines.append(f"![rates]({p.name})")
    if d.timesync:
        ts = np.asarray(d.timesync)
        fig, ax = plt.subplots(figsize=(6, 3))
        ax.hist((ts[:, 2] - ts[:, 0]) * 1e3, bins=30)
        ax.set_xlabel("TIMESYNC round trip (ms)")
        fig.tight_layout()
        p = out / "timesync.png"
        fig.savefig(p, dpi=90)
        plt.close(fig)
        files.append(p)
        lines.append(f"![timesync]({p.name})")
    return lines


__all__ = ["vehicle_toml", "write_report", "to_toml_text", "result_table", "SOURCES"]
