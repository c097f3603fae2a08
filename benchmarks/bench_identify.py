"""`companion identify` on the lockstep SITL: air time, accuracy against truth, and the landing after it.

``run()`` (group ``identify``): one identification of the nominal vehicle from the ground
(seed 0, 10 ms latency): ``identify_s`` = time in OFFBOARD the identification needs (aim <= 30 s;
the take-off before it is PX4's AUTO_TAKEOFF, ``identify_flight_s`` = from arming to back in
Hold), and its errors against the SITL's truth.

``python benchmarks/bench_identify.py --landing --seeds N``: identify, then land (10° slope, from
1 m, lockstep) with the default configuration and with the identified one, on the nominal vehicle
and on a different true vehicle (1.9 kg, thrust coefficient +9.5 %, motor lag 40 ms, inertia
+30 %, 20 ms latency); prints the mean landing figures from the SITL's ground truth.

``python benchmarks/bench_identify.py --vehicle NAME [--vehicle NAME ...] --seeds 10``: issue 16's
"landing after identify" on example vehicle files (:mod:`harness.identify_vehicles`): identify
the file's airframe from the ground (10 ms), print fitted vs truth, then land on a 10° slope from
1 m on the file's airframe with the paper's mismatch applied to it (mass +20 %, inertia -15 %,
thrust coefficient -10 %, CoM 5 mm right: beyond what identify saw) with the hand-written config
(the file's spec-sheet values) and with identify's ``vehicle.toml`` over it; prints landed ok and
the mean / max of attitude error, landing point and normal speed.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from companion.config import load_config  # noqa: E402
from companion.identify.analyse import analyse  # noqa: E402
from companion.identify.run import finish  # noqa: E402
from harness.identify_run import run_identify_lockstep  # noqa: E402
from harness.lockstep import DEFAULT_PARAMS_FILE, DemoOptions, LockstepRun  # noqa: E402
from sitl.plant import PlantConfig  # noqa: E402
from sitl.sim import SimConfig, Simulation  # noqa: E402
from sitl.vehicle import paper_vehicle  # noqa: E402

GROUP = "identify"
PARAMS = str(DEFAULT_PARAMS_FILE)


def vehicles() -> dict[str, tuple[PlantConfig, float]]:
    """name -> (plant template, latency ms)."""
    nom = paper_vehicle()
    other = dataclasses.replace(nom, mass_kg=1.9, thrust_coeff=4.5e-5, motor_tau_s=0.04,
                                inertia_kg_m2=(0.05, 0.046, 0.07))
    return {"nominal": (PlantConfig(nominal=nom), 10.0),
            "other": (PlantConfig(nominal=nom, true=other), 20.0)}


def identify(plant: PlantConfig, latency_ms: float, start: str, seed: int = 0):
    pc = dataclasses.replace(plant, start=start, start_height_m=1.5, slope_roll_deg=0.0)
    sim = Simulation(SimConfig(plant=pc, seed=seed, latency_ms=latency_ms, params_file=PARAMS))
    cfg = load_config(None, {"slope.roll_deg": 0.0})
    run = asyncio.run(run_identify_lockstep(cfg, sim, takeover=start == "hover"))
    return cfg, run


def run() -> dict[str, float]:
    plant, lat = vehicles()["nominal"]
    cfg, r = identify(plant, lat, "ground")
    res = analyse(r.data, cfg.identify, cfg.estimator.rangefinder_pos_frd_m[2])
    v = res.values
    true = plant.true_vehicle
    return {
        "identify_s": r.data.air_time_s(),
        "identify_flight_s": r.data.blocks["offboard"][1] - r.data.blocks["ground"][1],
        "identify_wall_s": r.wall_s,
        "identify_hover_err_pct": 100 * (v["controller.vehicle.hover_thrust_norm"] / true.hover_thrust_norm - 1),
        "identify_latency_err_ms": 1e3 * (v["controller.latency_s"] - lat / 1e3),
        "identify_rest_height_err_mm": 1e3 * (v["gear.height_m"] - (r.truth_rest_height_m or float("nan"))),
        "identify_accepted": float(res.ok),
    }


def land(cfg, plant: PlantConfig, latency_ms: float, seed: int) -> dict:
    pc = dataclasses.replace(plant, start="hover", start_height_m=1.0, slope_roll_deg=10.0)
    sim = Simulation(SimConfig(plant=pc, seed=seed, latency_ms=latency_ms, params_file=PARAMS))
    opts = DemoOptions(slope_roll_deg=10.0, seed=seed, latency_ms=latency_ms)
    return asyncio.run(LockstepRun(cfg, opts, sim=sim).run()).metrics


def compare_landing(seeds: int) -> list[dict]:
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name, (plant, lat) in vehicles().items():
            cfg0, r = identify(plant, lat, "hover")
            out = os.path.join(tmp, f"{name}.toml")
            code, res, msg = finish(cfg0, r.data, out, None, None)
            if code:
                print(f"{name}: {msg}", file=sys.stderr)
                continue
            for label, cfg in (("default", load_config(None)), ("identified", load_config(out))):
                ms = [land(cfg, plant, lat, s) for s in range(seeds)]

                def mean(k: str) -> float:
                    return float(np.nanmean([np.nan if m.get(k) is None else m[k] for m in ms]))
                rows.append({"vehicle": name, "config": label, "landed_ok": sum(bool(m["landed_ok"]) for m in ms),
                             "n": seeds, "att_mrad": 1e3 * mean("touchdown_attitude_error_rad"),
                             "point_mm": 1e3 * mean("landing_point_error_m"),
                             "normal_m_s": mean("normal_speed_mps")})
    return rows


def compare_vehicles(names: list[str], seeds: int, out_dir: str) -> tuple[list[str], list[str]]:
    """(fitted-vs-truth lines, landing table lines) for the vehicle files ``names``."""
    from harness.identify_vehicles import hand_written_config, identify_vehicle, land, landing_table_row, truth_of
    fits = ["| vehicle | hover fit / truth | roll lag fit / truth (ms) | rate dead time fit / truth (ms) | "
            "thrust lag fit / truth (ms) | latency fit / truth (ms) | rest height fit / truth (mm) | "
            "drag fit ± sd / truth (1/s) |", "|---|---|---|---|---|---|---|---|"]
    table = ["| vehicle | config | landed ok | attitude error mean / max (mrad) | landing point mean / max (mm) "
             "| normal speed mean / max (m/s) | meets targets |", "|---|---|---|---|---|---|---|"]
    for name in names:
        idn = identify_vehicle(name, os.path.join(out_dir, f"{name}.toml"))
        v, m, tr = idn.result.values, idn.result.measured, truth_of(idn, 10.0)
        veh = idn.vf.vehicle
        rest = v.get("gear.height_m")
        drag = m.get("horizontal_drag_1_s", {})
        fits.append(
            f"| {name} | {v['controller.vehicle.hover_thrust_norm']:.4f} / {tr['hover_thrust_norm']:.4f} | "
            f"{1e3 * idn.result.fits['roll'].tau_s:.1f} / {1e3 * tr['rate_tau_s'][0]:.1f} | "
            f"{1e3 * v['controller.lateral.rate_delay_s']:.1f} / {1e3 * tr['rate_delay_s'][0]:.1f} | "
            f"{1e3 * m['thrust_tau_s']['value']:.1f} / {1e3 * tr['motor_tau_s']:.1f} | "
            f"{1e3 * v['controller.latency_s']:.1f} / {1e3 * tr['latency_s']:.1f} | "
            + (f"{1e3 * rest:.1f}" if rest is not None else "not measured") + f" / {1e3 * tr['rest_height_m']:.1f} | "
            f"{drag.get('value', float('nan')):.2f} ± {drag.get('std', float('nan')):.2f}"
            + ("" if "controller.lateral.drag_1_s" in v else " (not written)")
            + f" / {veh.linear_drag_n_s_m[0] / veh.mass_kg:.2f} |")
        if idn.out is None:
            print(f"{name}: {idn.message}", file=sys.stderr)
        cfgs = [("hand-written", hand_written_config(idn.vf))]
        if idn.out is not None:
            cfgs.append(("identified", hand_written_config(idn.vf, idn.out)))
        for label, cfg in cfgs:
            r = landing_table_row([land(cfg, idn.vf, s) for s in range(seeds)])
            table.append(
                f"| {name} | {label} | {r['landed_ok']}/{r['n']} | "
                f"{1e3 * r['touchdown_attitude_error_rad_mean']:.2f} / {1e3 * r['touchdown_attitude_error_rad_max']:.2f} | "
                f"{1e3 * r['landing_point_error_m_mean']:.1f} / {1e3 * r['landing_point_error_m_max']:.1f} | "
                f"{r['normal_speed_mps_mean']:.3f} / {r['normal_speed_mps_max']:.3f} | "
                f"{'yes' if r['meets_targets'] else 'no'} |")
    return fits, table


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--landing", action="store_true", help="identify, then land with default vs identified config")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--vehicle", action="append", default=[],
                    help="an example vehicle file's name or a path (repeatable): identify it, then land "
                         "with the paper's mismatch of it, hand-written vs identified config")
    args = ap.parse_args(argv)
    if args.vehicle:
        with tempfile.TemporaryDirectory() as tmp:
            fits, table = compare_vehicles(args.vehicle, args.seeds, tmp)
        print("\n".join(fits))
        print()
        print("\n".join(table))
        return 0
    if not args.landing:
        for k, v in run().items():
            print(f"{k}: {v:.4g}")
        return 0
    print("| vehicle | config | landed ok | attitude error (mrad) | landing point (mm) | normal speed (m/s) |")
    print("|---|---|---|---|---|---|")
    for r in compare_landing(args.seeds):
        print(f"| {r['vehicle']} | {r['config']} | {r['landed_ok']}/{r['n']} | {r['att_mrad']:.2f} | "
              f"{r['point_mm']:.1f} | {r['normal_m_s']:.3f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
