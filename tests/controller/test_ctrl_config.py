"""Bad configurations fail at construction with an error naming the parameter."""

from __future__ import annotations

import dataclasses
import math

import pytest

from ctrl_helpers import config, gear, slope_deg
from companion.controller.config import (
    ActuationLimits,
    ChannelConfig,
    ControllerConfig,
    VehicleParams,
    as_matrix,
    default_config,
    paper_vehicle,
)
from companion.controller.pipeline import Controller
from companion.controller.reference import GearGeometry
from companion.errors import ConfigError, DimensionError


def _ch(**kw) -> ChannelConfig:
    base = dict(q1=1.0, s1=1.0, r=1.0, rc_f_rad_s=20.0, ref_alpha_1_s=3.0, name="roll")
    base.update(kw)
    return ChannelConfig(**base)


def _ctrl(**cfg_kw) -> Controller:
    return Controller(config(**cfg_kw), slope_deg(10), gear())


BAD = [
    (lambda: VehicleParams(mass_kg=-1.0, hover_thrust_norm=0.5), ConfigError, "vehicle.mass_kg"),
    (lambda: VehicleParams(mass_kg=math.nan, hover_thrust_norm=0.5), ConfigError, "vehicle.mass_kg"),
    (lambda: VehicleParams(mass_kg=1.0), ConfigError, "vehicle.hover_thrust_norm"),
    (lambda: VehicleParams(mass_kg=1.0, hover_thrust_norm=0.5, max_thrust_n=30.0), ConfigError, "exactly one"),
    (lambda: VehicleParams(mass_kg=1.0, hover_thrust_norm=1.2), ConfigError, "vehicle.hover_thrust_norm"),
    (lambda: VehicleParams(mass_kg=2.0, max_thrust_n=10.0), ConfigError, "vehicle.max_thrust_n"),
    (lambda: VehicleParams(mass_kg=1.0, hover_thrust_norm=0.5, rate_tau_s=(0.05, 0.0, 0.05)), ConfigError,
     r"vehicle.rate_tau_s\[1\]"),
    (lambda: VehicleParams(mass_kg=1.0, hover_thrust_norm=0.5, rate_tau_s=(0.05, 0.05)), DimensionError,
     "vehicle.rate_tau_s"),
    (lambda: _ch(r=0.0), ConfigError, "roll.r"),
    (lambda: _ch(r=-1.0), ConfigError, "roll.r"),
    (lambda: _ch(q1=math.nan), ConfigError, "roll.q1"),
    (lambda: _ch(q1=math.inf), ConfigError, "roll.q1"),
    (lambda: _ch(q1=[[1.0, 2.0], [0.0, 1.0]]), ConfigError, "roll.q1"),  # not symmetric
    (lambda: _ch(s1=-1.0), ConfigError, "roll.s1"),
    (lambda: _ch(s1=[[1.0, 0.0], [0.0, 1.0]]), DimensionError, "roll.s1"),
    (lambda: _ch(q1=[1.0, 2.0, 3.0]), DimensionError, "roll.q1"),
    (lambda: _ch(rc_f_rad_s=0.0), ConfigError, "roll.rc_f_rad_s"),
    (lambda: _ch(rc_f_rad_s=-3.0), ConfigError, "roll.rc_f_rad_s"),
    (lambda: _ch(rc_f_rad_s=(10.0, 20.0)), DimensionError, "roll.rc_f_rad_s"),
    (lambda: _ch(ref_alpha_1_s=0.0), ConfigError, "roll.ref_alpha_1_s"),
    (lambda: _ch(ref_start_fraction=0.6, ref_end_fraction=0.5), ConfigError, "roll.ref_start_fraction"),
    (lambda: _ch(ref_end_fraction=1.2), ConfigError, "roll.ref_start_fraction/ref_end_fraction"),
    (lambda: _ch(obs_poles_rad_s=(-10.0, 5.0)), ConfigError, "roll.obs_poles_rad_s"),
    (lambda: _ch(obs_measured=(0, 0)), ConfigError, "roll.obs_measured"),
    (lambda: ActuationLimits(thrust_min_norm=0.5, thrust_max_norm=0.4), ConfigError, "limits.thrust_min_norm"),
    (lambda: ActuationLimits(rate_max_frd_rad_s=(1.0, -1.0, 1.0)), ConfigError, r"limits.rate_max_frd_rad_s\[1\]"),
    (lambda: ActuationLimits(min_tilt_cos=0.0), ConfigError, "limits.min_tilt_cos"),
    (lambda: config(duration_s=0.0), ConfigError, "duration_s"),
    (lambda: config(duration_s=-4.0), ConfigError, "duration_s"),
    (lambda: config(duration_s=math.nan), ConfigError, "duration_s"),
    (lambda: config(loop_rate_hz=0.0), ConfigError, "loop_rate_hz"),
    (lambda: config(latency_s=-0.001), ConfigError, "latency_s"),
    (lambda: config(latency_s=math.inf), ConfigError, "latency_s"),
    (lambda: config(rc_enabled="yes"), ConfigError, "rc_enabled"),
    (lambda: config(clearance_margin_m=-0.1), ConfigError, "clearance_margin_m"),
    (lambda: config(max_slope_rad=2.0), ConfigError, "max_slope_rad"),
    (lambda: dataclasses.replace(config(), vehicle=None), ConfigError, "vehicle"),
    (lambda: as_matrix("w", [[1.0, "x"]]), ConfigError, "w"),
    (lambda: as_matrix("w", [[1.0, 2.0]], shape=(2, 2)), DimensionError, "w"),
    (lambda: GearGeometry(((0.0, 0.0),) * 4), DimensionError, "gear.feet_frd_m"),
]


@pytest.mark.parametrize("make,exc,name", BAD)
def test_bad_config_names_parameter(make, exc, name) -> None:
    with pytest.raises(exc, match=name):
        make()


def test_controller_checks_against_models() -> None:
    cfg = config()
    with pytest.raises(DimensionError, match="roll.q1"):
        Controller(dataclasses.replace(cfg, roll=dataclasses.replace(cfg.roll, q1=[[1.0, 0.0], [0.0, 1.0]],
                                                                     s1=[[1.0, 0.0], [0.0, 1.0]])),
                   slope_deg(10), gear())
    with pytest.raises(ConfigError, match="height.*obs_measured"):  # vz only: height unobservable
        Controller(dataclasses.replace(cfg, height=dataclasses.replace(cfg.height, obs_measured=(1,))),
                   slope_deg(10), gear())
    with pytest.raises(DimensionError, match="yaw.obs_poles_rad_s"):
        Controller(dataclasses.replace(cfg, yaw=dataclasses.replace(cfg.yaw, obs_poles_rad_s=(-10.0,))),
                   slope_deg(10), gear())
    with pytest.raises(DimensionError, match="pitch.obs_measured"):
        Controller(dataclasses.replace(cfg, pitch=dataclasses.replace(cfg.pitch, obs_measured=(0, 2))),
                   slope_deg(10), gear())
    with pytest.raises(ConfigError, match="height.ref_end_fraction"):
        Controller(dataclasses.replace(cfg, height=dataclasses.replace(cfg.height, ref_end_fraction=0.9)),
                   slope_deg(10), gear())
    with pytest.raises(ConfigError, match="slope.roll_rad"):
        Controller(cfg, slope_deg(40), gear())
    with pytest.raises(ConfigError, match="slope"):
        Controller(cfg, None, gear())  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="roll.*obs_poles_rad_s"):   # repeated poles, position-only
        Controller(dataclasses.replace(cfg, roll=dataclasses.replace(cfg.roll, obs_measured=(0,),
                                                                     obs_poles_rad_s=(-30.0, -30.0))),
                   slope_deg(10), gear())


def test_default_config_is_valid_and_frozen() -> None:
    cfg = default_config()
    assert cfg.dt_s == pytest.approx(0.004)
    assert cfg.roll.q1 == ((128.0,),)
    assert cfg.vehicle == paper_vehicle()
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.duration_s = 3.0  # type: ignore[misc]
    hash(cfg)
    assert isinstance(cfg, ControllerConfig)
    Controller(cfg, slope_deg(10), gear())
