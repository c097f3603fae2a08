"""`companion identify` against the lockstep SITL through real MAVLink bytes, against the
simulated vehicle's truth (issue 16's targets: hover thrust within 1 %, rate-loop lag within
10 %, latency within 2 ms, rest height within 5 mm), on the nominal vehicle from the ground and on
a different true vehicle (heavier, stronger rotors, slower motors, more inertia, 15 ms up + 5 ms
down latency)
from a hover; and the bound failsafe (Hold, refused).

Rate-loop truth (``harness.identify_truth``): the noise-free SITL driven straight through its
commander (no link) with the very rate setpoints identify sent, fitted with the same first-order +
dead-time model. The model cannot represent the loop's overshoot exactly, so its best lag depends
on the excitation: against a plain step (``rate_loop_truth``) it is 0.043 s instead of ~0.05 s.
"""

from __future__ import annotations

import asyncio
import dataclasses

import numpy as np
import pytest

from companion.config import load_config
from companion.identify.analyse import analyse
from companion.identify.run import finish
from harness.identify_run import run_identify_lockstep
from harness.identify_truth import rate_loop_truth, rate_loop_truth_replay
from harness.lockstep import DEFAULT_PARAMS_FILE
from sitl.plant import PlantConfig
from sitl.px4_modes import Mode
from sitl.sim import SimConfig, Simulation
from sitl.vehicle import paper_vehicle

pytestmark = pytest.mark.slow

PARAMS = str(DEFAULT_PARAMS_FILE)


def _other_vehicle():
    nom = paper_vehicle()
    return nom, dataclasses.replace(nom, mass_kg=1.9, thrust_coeff=4.5e-5, motor_tau_s=0.04,
                                    inertia_kg_m2=(0.05, 0.046, 0.07))


def _check_targets(run, res, plant: PlantConfig, latency_s: float):
    true = plant.true_vehicle
    v = res.values
    assert res.ok, res.refused
    assert v["controller.vehicle.hover_thrust_norm"] == pytest.approx(true.hover_thrust_norm, rel=0.01)
    assert v["controller.latency_s"] == pytest.approx(latency_s, abs=0.002)
    assert res.measured["thrust_tau_s"]["value"] == pytest.approx(true.motor_tau_s, rel=0.15)
    sp = np.asarray(run.data.sp)
    for ax, name in enumerate(("roll", "pitch")):
        t0, t1 = run.data.blocks[name]
        m = (sp[:, 0] >= t0 - 1.0) & (sp[:, 0] < t1 + 0.3)
        truth = rate_loop_truth_replay(plant, ax, sp[m, 0], sp[m, 1 + ax], params_file=PARAMS)
        fit = res.fits[name]
        assert fit.tau_s == pytest.approx(truth.tau_s, rel=0.10), name
        # the setpoint -> response delay less the link: the rate loop's own dead time
        assert fit.delay_s - v["controller.latency_s"] == pytest.approx(truth.delay_s, abs=0.004), name
        step = rate_loop_truth(plant, ax, params_file=PARAMS)
        assert 0.7 * step.tau_s < fit.tau_s < 1.4 * step.tau_s     # model structure, not noise
    assert v["controller.lateral.rate_tau_s"][0] == res.fits["pitch"].tau_s   # (pitch, roll) order


def test_identify_nominal_vehicle_from_the_ground_meets_the_targets(tmp_path):
    plant = PlantConfig(start="ground")
    sim = Simulation(SimConfig(plant=plant, seed=0, latency_ms=10.0, params_file=PARAMS))
    cfg = load_config(None, {"slope.roll_deg": 0.0})
    run = asyncio.run(run_identify_lockstep(cfg, sim, takeover=False))
    assert run.mission.ok, run.mission.reason
    res = analyse(run.data, cfg.identify, cfg.estimator.rangefinder_pos_frd_m[2])
    _check_targets(run, res, plant, 0.010)
    assert res.values["gear.height_m"] == pytest.approx(run.truth_rest_height_m, abs=0.005)
    assert run.data.air_time_s() <= 30.0
    assert sim.commander.mode is Mode.AUTO_LOITER and sim.commander.armed     # handed back to Hold
    # the CLI's finish: vehicle file + report, loadable by `companion fly --config`
    out, rep = tmp_path / "vehicle.toml", tmp_path / "report"
    code, _, msg = finish(cfg, run.data, str(out), str(rep), None)
    assert code == 0, msg
    flown = load_config(out)
    assert flown.controller.vehicle.hover_thrust_norm == pytest.approx(res.values["controller.vehicle.hover_thrust_norm"], abs=1e-6)
    assert {p.name for p in rep.iterdir()} >= {"summary.json", "summary.md", "rate_fits.png", "thrust_fit.png"}


def test_identify_other_vehicle_and_latency_from_a_hover_meets_the_targets():
    nom, true = _other_vehicle()
    plant = PlantConfig(nominal=nom, true=true, start="hover", start_height_m=1.5)
    # 15 ms up, 5 ms down: identify measures the round trip (the split is not observable)
    sim = Simulation(SimConfig(plant=plant, seed=1, latency_ms=15.0, telemetry_latency_ms=5.0,
                               params_file=PARAMS))
    cfg = load_config(None, {"slope.roll_deg": 0.0})
    run = asyncio.run(run_identify_lockstep(cfg, sim, takeover=True))
    assert run.mission.ok, run.mission.reason
    res = analyse(run.data, cfg.identify, 0.05)
    _check_targets(run, res, plant, 0.020)
    assert "gear.height_m" not in res.values          # no ground measurement in a takeover


def test_identify_bound_exceeded_hands_to_hold_and_is_refused(tmp_path):
    sim = Simulation(SimConfig(plant=PlantConfig(start="hover", start_height_m=1.5), seed=2,
                               latency_ms=10.0, params_file=PARAMS))
    cfg = load_config(None, {"slope.roll_deg": 0.0, "identify.max_tilt_deg": 3.0})
    run = asyncio.run(run_identify_lockstep(cfg, sim, takeover=True))
    assert not run.mission.ok and "tilt" in run.mission.reason
    assert sim.commander.mode is Mode.AUTO_LOITER and sim.commander.armed
    out = tmp_path / "vehicle.toml"
    code, res, msg = finish(cfg, run.data, str(out), None, None)
    assert code == 1 and msg.startswith("refused: the identification flight stopped")
    assert not out.exists()
