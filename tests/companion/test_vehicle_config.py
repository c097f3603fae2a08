"""A SITL vehicle file as the companion's configuration (harness.vehicles) and in the campaign.

The companion is told the spec-sheet values of the file (mass, inertia, arm, hover thrust from the
thrust constants, gear and rangefinder mount) under ``--config`` and ``--set``; the campaign flies
an envelope's ``[run] vehicle`` and can draw the telemetry latency.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from companion.config import AppConfig, load_config
from companion.errors import ConfigError
from harness.campaign.envelope import default_envelope, load_envelope, parse_envelope, sample_conditions
from harness.campaign.run import campaign_config, demo_options_for
from harness.vehicles import companion_overrides, gear_geometry, layered_overrides
from sitl.vehicle_file import load_vehicle, parse_vehicle_toml, resolve_vehicle


def test_nominal_vehicle_tells_the_companion_exactly_its_defaults():
    assert load_config(None, companion_overrides(load_vehicle("nominal"))) == AppConfig()


def test_spec_sheet_values_of_the_sih_quad():
    vf = load_vehicle("sih_quadx")
    cfg = load_config(None, layered_overrides(vf, None, {}))
    v = cfg.controller.vehicle
    assert (v.mass_kg, v.inertia_kg_m2, v.hover_thrust_norm) == (1.0, (0.025, 0.025, 0.03), 0.49)
    assert (cfg.gear.radius_m, cfg.gear.height_m, cfg.gear.layout) == (0.14, 0.08, "x")
    assert cfg.estimator.rangefinder_pos_frd_m == (0.0, 0.0, 0.0)
    # what the sheet does not say keeps the defaults (identify's output goes into --config)
    assert v.rate_tau_s == AppConfig().controller.vehicle.rate_tau_s
    assert cfg.controller.latency_s == AppConfig().controller.latency_s


def test_config_file_and_set_win_over_the_vehicle_file(tmp_path: Path):
    vf = load_vehicle("heavy_3kg")
    conf = tmp_path / "identified.toml"
    conf.write_text("[controller.vehicle]\nhover_thrust_norm = 0.61\nrate_tau_s = [0.08, 0.08, 0.5]\n"
                    "[gear]\nheight_m = 0.2\n")
    later = {"controller.vehicle.mass_kg": 3.1}
    cfg = load_config(str(conf), layered_overrides(vf, str(conf), later))
    v = cfg.controller.vehicle
    assert v.mass_kg == 3.1                                          # --set
    assert v.hover_thrust_norm == 0.61                               # measured (identify), not the sheet's 0.60
    assert v.rate_tau_s == (0.08, 0.08, 0.5) and cfg.gear.height_m == 0.2
    assert v.inertia_kg_m2 == (0.1, 0.1, 0.18) and cfg.gear.layout == "x"   # the vehicle file's


def test_feet_the_companion_cannot_describe_are_refused():
    text = resolve_vehicle("nominal").read_text().replace("[0.2, 0.0, 0.12], [0.0, 0.2, 0.12]",
                                                          "[0.3, 0.0, 0.12], [0.0, 0.2, 0.12]")
    with pytest.raises(ConfigError, match="gear.feet_frd_m"):
        gear_geometry(parse_vehicle_toml(text, "odd.toml"))


def test_envelope_vehicle_key_roundtrip_relative_path_and_errors(tmp_path: Path):
    env = parse_envelope('[run]\nvehicle = "racer"\n')
    assert env.vehicle == "racer" and env.vehicle_file().name == "racer"
    assert parse_envelope(env.to_toml()).vehicle == "racer"
    assert default_envelope().vehicle is None and default_envelope().vehicle_file() is None
    (tmp_path / "mine.toml").write_text(resolve_vehicle("sih_quadx").read_text())
    (tmp_path / "env.toml").write_text('[run]\nvehicle = "mine.toml"\n')
    env = load_envelope(tmp_path / "env.toml")                       # relative to the envelope file
    assert Path(env.vehicle) == (tmp_path / "mine.toml").resolve() and env.vehicle_file().name == "sih_quadx"
    with pytest.raises(ConfigError, match="run.vehicle"):
        parse_envelope('[run]\nvehicle = "no_such_vehicle"\n')
    with pytest.raises(ConfigError, match="run.vehicle"):
        parse_envelope("[run]\nvehicle = 3\n")


def test_campaign_flies_the_envelopes_vehicle_and_draws_the_telemetry_latency(tmp_path: Path):
    env_file = tmp_path / "env.toml"
    env_file.write_text('[run]\nvehicle = "sih_quadx"\n[conditions]\ntelemetry_latency_ms = [5.0, 25.0]\n')
    env = load_envelope(env_file)
    _over, spec = demo_options_for(3, 1, env)
    c = spec.conditions
    assert 5.0 <= c.telemetry_latency_ms <= 25.0
    sim = spec.build_sim()
    vf = load_vehicle("sih_quadx")
    assert sim.cfg.plant.nominal == vf.vehicle and sim.cfg.telemetry_latency_ms == c.telemetry_latency_ms
    assert sim.plant.vehicle.mass_kg == pytest.approx(vf.vehicle.mass_kg * c.mass_factor)
    assert sim.params["MPC_THR_HOVER"] == pytest.approx(0.49) and sim.params["SIM_TQ_ACC_RP"] == pytest.approx(113.14)
    assert spec.demo_options().vehicle == vf
    cfg = campaign_config(env, None, ["controller.rc_enabled=true"])
    assert cfg.controller.vehicle.mass_kg == 1.0 and cfg.gear.layout == "x"
    # the other draws are those of the default envelope (common random numbers)
    base = sample_conditions(3, 1, default_envelope())
    assert dataclasses.replace(c, telemetry_latency_ms=base.telemetry_latency_ms) == base


def test_default_envelope_draws_telemetry_latency_up_to_20_ms():
    # issue 17: 0-20 ms PX4 -> companion in the default envelope (it was fixed at 0)
    assert default_envelope().range_of("telemetry_latency_ms") == (0.0, 20.0)
    _over, spec = demo_options_for(1, 0)
    assert 0.0 <= spec.conditions.telemetry_latency_ms <= 20.0 and spec.vehicle is None
    assert spec.build_sim().cfg.telemetry_latency_ms == spec.conditions.telemetry_latency_ms
