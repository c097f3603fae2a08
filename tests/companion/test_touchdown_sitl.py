"""Touchdown is sensed, not assumed: the mission against the lockstep SITL through real MAVLink bytes
with the geometry wrong (gear height typed wrong, rangefinder offset) or a soft surface. The thrust
cut never starts before the SITL's ground-truth first contact, the touchdown is slow, and every
detector decision is in the recorded diagnostics (and a replay reproduces them)."""

from __future__ import annotations

import asyncio
import dataclasses
from typing import Any

import numpy as np
import pytest

from companion.config import load_config
from harness.lockstep import DemoOptions, LockstepRun, build_sim

TD_KEYS = ("td_stopped", "td_pushed", "td_supported", "td_contact", "td_reason", "td_sink_hold",
           "td_hard_impact_m_s2", "td_impulse_dv_m_s", "td_noise_acc_m_s2", "td_noise_impulse_rho")


class ListRecorder:
    """Keeps every logged message in memory (topic, t_ns, fields)."""

    def __init__(self) -> None:
        self.rows: list[tuple[str, int, dict[str, Any]]] = []

    def log(self, topic: str, t_ns: int, fields: dict[str, Any]) -> None:
        self.rows.append((topic, t_ns, dict(fields)))

    def log_mavlink(self, *args: Any) -> None:
        pass

    def metadata(self, name: str, data: dict[str, str]) -> None:
        pass

    def topic(self, name: str) -> list[tuple[int, dict[str, Any]]]:
        return [(t, f) for (tp, t, f) in self.rows if tp == name]


def _fly(cfg_over: dict[str, Any] | None = None, plant_over: dict[str, Any] | None = None, seed: int = 1,
         **opts_over: Any):
    cfg = load_config(None, cfg_over or {})
    opts = DemoOptions(mismatch="paper", seed=seed, max_sim_s=40.0, **opts_over)
    sim = build_sim(opts)
    if plant_over:
        from sitl.sim import Simulation
        sim = Simulation(dataclasses.replace(sim.cfg, plant=dataclasses.replace(sim.cfg.plant, **plant_over)))
    rec = ListRecorder()
    run = LockstepRun(cfg, opts, recorder=rec, sim=sim)
    res = asyncio.run(asyncio.wait_for(run.run(), timeout=180))
    return run, res, rec


def _first_cut_s(run) -> float:
    tr = run.trace
    cut = np.flatnonzero(tr["phase"] == 2)
    assert cut.size, "the thrust was never cut"
    return float(tr["t"][cut[0]])


CASES = {
    "gear_5cm_too_long": ({"gear.height_m": 0.17}, None),
    "gear_15cm_too_long": ({"gear.height_m": 0.27}, None),
    "gear_3cm_too_short": ({"gear.height_m": 0.09}, None),
    "rangefinder_reads_5cm_long": (None, {"range_offset_m": 0.05}),
    "rangefinder_reads_5cm_short": (None, {"range_offset_m": -0.05}),
    "soft_surface_1e3_n_m": (None, {"contact_stiffness_n_m": 1.0e3}),
}


def _overrides(d: dict[str, Any] | None) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in (d or {}).items():
        sec, key = k.split(".")
        out.setdefault(sec, {})[key] = v
    return out


@pytest.mark.parametrize("case", sorted(CASES))
def test_no_thrust_cut_before_contact_and_a_slow_touchdown(case):
    cfg_over, plant_over = CASES[case]
    run, res, rec = _fly(_overrides(cfg_over), plant_over)
    assert res.mission.ok, res.mission.reason
    truth = res.truth
    assert truth["touchdown_time_s"] is not None and np.isfinite(truth["touchdown_time_s"])
    t_cut = _first_cut_s(run)
    assert t_cut >= truth["touchdown_time_s"], (t_cut, truth["touchdown_time_s"])
    assert truth["normal_speed_mps"] <= 0.4, truth["normal_speed_mps"]
    assert not truth["tipped"]
    assert truth["armed"] is False
    # every decision of the detector is in the recorded diagnostics, the contact among them
    diags = [f for _t, f in rec.topic("/control/diag") if "td_contact" in f]
    assert diags and all(k in diags[-1] for k in TD_KEYS)
    assert any(f["td_contact"] == 1.0 for f in diags)
    assert run.mission.core.td_state.contact
    # the fast paths' thresholds, from this SITL's hover noise: the configured ones (the SITL's
    # IMU and velocity noise are white and small); the noise they come from is measured
    fast = diags[-1]
    assert fast["td_hard_impact_m_s2"] == run.cfg.touchdown.hard_impact_m_s2
    assert 0.02 < fast["td_noise_acc_m_s2"] < 0.3 and fast["td_noise_impulse_rho"] < 0.3
    # contact sensed within the derived worst-case delay of the real first contact
    from companion.touchdown import worst_case_delay_s
    delay = worst_case_delay_s(run.cfg.touchdown, run.cfg.controller.vehicle.mass_kg)
    assert t_cut - truth["touchdown_time_s"] <= delay + 0.01, (t_cut - truth["touchdown_time_s"], delay)


@pytest.mark.parametrize("seed", [1, 4])
def test_fast_paths_quiet_sinking_through_the_band_in_gusts(seed):
    # the gear typed 10 cm too long: the vehicle sinks through the +-fast_height_m band around the
    # planned touchdown height 10 cm above the real ground, in wind and gusts; neither fast path
    # (impulse, hard impact) may fire there, and the cut waits for the real contact
    run, res, rec = _fly({"gear": {"height_m": 0.22}}, seed=seed, wind_m_s=2.0, gust_m_s=0.5)
    assert res.mission.ok, res.mission.reason
    truth = res.truth
    diags = [f for _t, f in rec.topic("/control/diag") if "td_contact" in f]
    assert diags
    fast = [f for f in diags if f["td_impulse"] == 1.0 or f["td_reason"] in (4.0, 5.0)]
    assert not fast, fast[:3]
    assert _first_cut_s(run) >= truth["touchdown_time_s"]
    assert truth["normal_speed_mps"] <= 0.4


def test_no_ground_within_the_bound_holds_instead_of_falling():
    # the gear typed 0.5 m too long: the planned touchdown is 0.5 m up, beyond the 0.2 m height
    # uncertainty the bound allows for; the mission must stop sinking and hand over, not cut
    run, res, rec = _fly({"gear": {"height_m": 0.62}})
    assert not res.mission.ok
    assert res.mission.reason.startswith("no touchdown contact sensed"), res.mission.reason
    tr = run.trace
    assert not np.any(tr["phase"] == 2)                       # never cut
    from sitl.commander import Mode
    assert run.sim.commander.mode is Mode.AUTO_LOITER          # PX4 Hold took it
    assert run.sim.commander.armed
    assert res.truth["touchdown_time_s"] is None or not np.isfinite(res.truth["touchdown_time_s"]) \
        or res.truth["normal_speed_mps"] <= 0.4
    fs = rec.topic("/failsafe")
    assert fs and fs[0][1]["reason"].startswith("no touchdown contact sensed")


def test_detector_decisions_replay_identically(tmp_path):
    from companion.recording.mcap_recorder import McapRecorder
    from companion.recording.replay import read_log, replay
    cfg = load_config(None, {"gear": {"height_m": 0.17}})
    opts = DemoOptions(mismatch="paper", seed=2, max_sim_s=40.0)
    path = tmp_path / "td.mcap"
    with McapRecorder(path) as rec:
        run = LockstepRun(cfg, opts, recorder=rec)
        res = asyncio.run(asyncio.wait_for(run.run(), timeout=180))
    assert res.mission.ok, res.mission.reason
    recorded = read_log(path)
    from companion.types import VehicleStatus
    assert any(isinstance(c[2], VehicleStatus) for c in recorded.calls)   # landed_state recorded
    report = replay(recorded)
    assert report.identical and report.phase_mismatches == 0, report
    assert report.final_phase == "cut"
