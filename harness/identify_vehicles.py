"""``companion identify`` on an example vehicle file, then the landing with what it wrote (lockstep).

Issue 16's "landing after identify" on every example vehicle (``sitl/vehicles/*.toml``):

1. :func:`identify_vehicle`: the SITL flies the vehicle file's airframe and PX4 parameters
   (:func:`harness.lockstep.build_sim`, as ``companion demo --vehicle NAME``), from the ground on
   flat ground (so identify measures the rangefinder at rest), link latency ``latency_ms``; the
   companion starts from the hand-written configuration of the same file
   (:func:`harness.vehicles.companion_overrides`: mass, inertia, arm, hover from the thrust sheet,
   gear, rangefinder mount), flies ``companion identify`` and writes ``vehicle.toml`` with
   :func:`companion.identify.run.finish` -- exactly what the CLI does.
2. :func:`truth_of`: what identify should have found, from the vehicle file's truth
   (:mod:`harness.identify_truth`): hover ``m g / T_max``, motor lag, the round-trip latency, the
   CoM height at rest, the rate loop's lag and dead time fitted on the same input identify flew.
3. :func:`land`: a 10° slope, from 1 m, ``mismatch="paper"`` = the *true* plant is the paper's
   robustness case **of the identified vehicle** (:func:`sitl.vehicle.mismatch_paper` of the
   vehicle file's airframe: mass +20 %, inertia -15 %, thrust coefficient -10 %, CoM 5 mm right),
   which identify never saw -- the mismatch is beyond the identified values, as in the paper. The
   configuration is either the hand-written one or ``vehicle.toml`` layered over it (as
   ``companion demo --vehicle NAME --config vehicle.toml`` layers them).
"""

from __future__ import annotations

import asyncio
import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from companion.config import AppConfig, load_config
from companion.identify.analyse import IdentifyResult, analyse
from companion.identify.run import finish
from harness.identify_run import IdentifyRun, run_identify_lockstep
from harness.identify_truth import rate_loop_truth_replay
from harness.lockstep import DEFAULT_PARAMS_FILE, DemoOptions, build_sim, run_lockstep
from harness.vehicles import layered_overrides
from sitl.vehicle_file import VehicleFile, load_vehicle

__all__ = ["VehicleIdentification", "hand_written_config", "identify_vehicle", "land", "landing_table_row", "truth_of",
           "TARGETS"]

#: issue 16's landing targets: attitude error at touchdown (rad), landing point (m), normal speed (m/s)
TARGETS = {"touchdown_attitude_error_rad": 0.003, "landing_point_error_m": 0.02, "normal_speed_mps": 0.3}


@dataclass
class VehicleIdentification:
    """One identification of a vehicle file: the file, the companion's starting configuration, the
    lockstep run, the analysis, and the path of the written ``vehicle.toml`` (None if refused)."""

    vf: VehicleFile
    cfg: AppConfig
    run: IdentifyRun
    result: IdentifyResult
    out: str | None
    message: str


def hand_written_config(vf: VehicleFile, config_path: str | None = None) -> AppConfig:
    """The companion's configuration for ``vf``: its spec-sheet values under ``config_path``."""
    return load_config(config_path, layered_overrides(vf, config_path, {}))


def identify_vehicle(name: str, out_path: str | Path, *, seed: int = 0, latency_ms: float = 10.0,
                     start: str = "ground") -> VehicleIdentification:
    """Identify the vehicle file ``name`` (a shipped example's name or a path) on the lockstep SITL
    and write what it found to ``out_path`` (module docstring, step 1)."""
    vf = load_vehicle(name)
    opts = DemoOptions(slope_roll_deg=0.0, start=start, height_m=1.5, seed=seed, latency_ms=latency_ms,
                       vehicle=vf)
    sim = build_sim(opts)
    cfg = load_config(None, layered_overrides(vf, None, {"slope.roll_deg": 0.0}))
    run = asyncio.run(run_identify_lockstep(cfg, sim, takeover=start == "hover"))
    res = analyse(run.data, cfg.identify, cfg.estimator.rangefinder_pos_frd_m[2])
    code, _, msg = finish(cfg, run.data, str(out_path), None, None)
    return VehicleIdentification(vf, cfg, run, res, None if code else str(out_path), msg)


def truth_of(ident: VehicleIdentification, latency_ms: float) -> dict[str, Any]:
    """The vehicle's truth for what identify fits (module docstring, step 2); rate lags (roll,
    pitch) from :func:`harness.identify_truth.rate_loop_truth_replay` with the file's PX4 params."""
    v = ident.vf.vehicle
    plant = ident.run.sim.plant.cfg
    sp = np.asarray(ident.run.data.sp)
    taus, delays = [], []
    for ax, axis in enumerate(("roll", "pitch")):
        if axis not in ident.run.data.blocks:
            taus.append(float("nan"))
            delays.append(float("nan"))
            continue
        t0, t1 = ident.run.data.blocks[axis]
        m = (sp[:, 0] >= t0 - 1.0) & (sp[:, 0] < t1 + 0.3)
        fit = rate_loop_truth_replay(plant, ax, sp[m, 0], sp[m, 1 + ax], params_file=str(DEFAULT_PARAMS_FILE),
                                     param_overrides=dict(ident.vf.px4_params))
        taus.append(fit.tau_s)
        delays.append(fit.delay_s)
    return {"hover_thrust_norm": v.hover_thrust_norm, "motor_tau_s": v.motor_tau_s,
            "latency_s": latency_ms / 1e3, "rest_height_m": ident.run.truth_rest_height_m,
            "rate_tau_s": taus, "rate_delay_s": delays}


def land(cfg: AppConfig, vf: VehicleFile, seed: int, *, mismatch: str = "paper",
         slope_roll_deg: float = 10.0, latency_ms: float = 10.0) -> dict[str, Any]:
    """One lockstep landing of ``vf``'s airframe (``mismatch`` applied to the true plant) with
    ``cfg``; returns the landing's metrics (module docstring, step 3)."""
    cfg = dataclasses.replace(cfg, slope=dataclasses.replace(cfg.slope, roll_deg=slope_roll_deg))
    opts = DemoOptions(slope_roll_deg=slope_roll_deg, seed=seed, mismatch=mismatch, latency_ms=latency_ms,
                       vehicle=vf)
    return asyncio.run(run_lockstep(cfg, opts)).metrics


def landing_table_row(ms: list[dict[str, Any]]) -> dict[str, Any]:
    """Landed-ok count and the mean / max of the three target figures over ``ms``, and whether every
    landing met :data:`TARGETS` (a landing that failed or lacks a figure does not)."""
    row: dict[str, Any] = {"n": len(ms), "landed_ok": sum(bool(m.get("landed_ok")) for m in ms)}
    meets = row["landed_ok"] == len(ms)
    for k, lim in TARGETS.items():
        xs = np.array([np.nan if m.get(k) is None else abs(float(m[k])) for m in ms])
        row[k + "_mean"] = float(np.nanmean(xs)) if np.isfinite(xs).any() else float("nan")
        row[k + "_max"] = float(np.nanmax(xs)) if np.isfinite(xs).any() else float("nan")
        meets &= bool(xs.size > 0 and np.isfinite(xs).all() and xs.max() <= lim)
    row["meets_targets"] = meets
    return row
