"""companion identify's pure parts: response fits against known models, noise and round-trip
statistics, the excitation schedule, the hold law's signs, the config table and the vehicle file."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.config import AppConfig, load_config, to_toml
from companion.errors import ConfigError
from companion.identify.analyse import IdentifyResult, analyse
from companion.identify.config import IdentifyConfig
from companion.identify.excite import HoldRef, HoldState, excitation, hold_step, schedule
from companion.identify.fit import (FIRST_ORDER, SECOND_ORDER, ResponseFit, fit_response, model_response,
                                    round_trip, white_noise_std)
from companion.identify.output import vehicle_toml
from companion.identify.procedure import FlightData
from companion.types import StateEstimate


def _doublets(t: np.ndarray) -> np.ndarray:
    ph = t % 1.0
    return np.where(ph < 0.2, 0.5, np.where(ph < 0.4, -0.5, 0.0))


@pytest.mark.parametrize("model, truth", [
    (FIRST_ORDER, ResponseFit(FIRST_ORDER, 1.0, 0.032, 0.043)),
    (SECOND_ORDER, ResponseFit(SECOND_ORDER, 1.0, 0.015, 2 * 0.8 / 25.0, wn_rad_s=25.0, zeta=0.8)),
])
def test_fit_recovers_a_known_lag_and_dead_time_from_noisy_samples(model, truth):
    rng = np.random.default_rng(0)
    t_u = np.arange(0.0, 3.0, 0.004)
    u = _doublets(t_u)
    t_y = np.arange(0.0, 3.0, 0.004) + 0.0013      # other sample times than the input's
    y = model_response(t_u, u, t_y, truth) + 0.1 + rng.normal(0.0, 0.01, t_y.size)
    f = fit_response(t_u, u, t_y, y, model=model, gain=1.0)
    # 0.01 noise on 0.5 steps over 750 samples: errors of a few tenths of a ms
    assert f.tau_s == pytest.approx(truth.tau_s, rel=0.03)
    assert f.delay_s == pytest.approx(truth.delay_s, abs=0.002)
    assert f.offset == pytest.approx(0.1, abs=0.003)
    assert f.r2 > 0.99 and f.std["tau_s"] < 0.01 * truth.tau_s
    free = fit_response(t_u, u, t_y, y, model=model)
    assert free.gain == pytest.approx(1.0, abs=0.02)


def test_fit_gain_and_extra_regressor_without_offset():
    rng = np.random.default_rng(1)
    t_u = np.arange(0.0, 2.0, 0.004)
    u = 0.55 + 0.1 * _doublets(t_u)
    t_y = t_u + 0.002
    v = np.sin(t_y)
    truth = ResponseFit(FIRST_ORDER, 17.9, 0.01, 0.025)
    y = model_response(t_u, u, t_y, truth) + 0.3 * v + rng.normal(0, 0.05, t_y.size)
    f = fit_response(t_u, u, t_y, y, fit_offset=False, regressors=v[:, None])
    assert f.gain == pytest.approx(17.9, rel=0.002)
    assert f.extra[0] == pytest.approx(0.3, abs=0.02)
    assert f.tau_s == pytest.approx(0.025, rel=0.1)


def test_fit_refuses_a_constant_input_and_too_few_samples():
    t = np.linspace(0, 1, 50)
    with pytest.raises(ValueError, match="constant"):
        fit_response(t, np.ones(50), t, np.ones(50))
    with pytest.raises(ValueError, match="at least 10"):
        fit_response(t, _doublets(t), t[:5], np.ones(5))


def test_white_noise_std_ignores_a_slow_trend_and_round_trip_statistics():
    rng = np.random.default_rng(2)
    t = np.arange(0, 5, 0.01)
    x = 0.3 * t + 0.05 * t ** 2 + rng.normal(0, 0.01, t.size)
    assert white_noise_std(x) == pytest.approx(0.01, rel=0.1)
    rt = round_trip(np.array([0.0, 1.0, 2.0]), np.array([5.01, 6.01, 7.012]), np.array([0.02, 1.02, 2.024]))
    assert rt.rtt_s == pytest.approx(0.02) and rt.n == 3
    assert rt.offset_s == pytest.approx(5.0, abs=1e-9)
    with pytest.raises(ValueError):
        round_trip(np.array([1.0]), np.array([0.0]), np.array([0.5]))


def test_schedule_blocks_and_excitation_shapes():
    cfg = IdentifyConfig()
    segs = schedule(cfg)
    names = [s.name for s in segs]
    assert names.index("hover") < names.index("thrust") < names.index("roll") < names.index("yaw")
    total = segs[-1].t1_s
    assert 15.0 < total <= 30.0                  # the air-time aim of the issue
    thr = next(s for s in segs if s.name == "thrust")
    ts = np.arange(thr.t0_s, thr.t1_s, 0.001)
    d = np.array([excitation(cfg, segs, t)[1] for t in ts])
    assert set(np.round(np.unique(d), 6)) == {-cfg.thrust_step_norm, cfg.thrust_step_norm}
    assert abs(d.mean()) < 1e-3                  # doublet pairs: no net climb
    roll = next(s for s in segs if s.name == "roll")
    r = np.array([excitation(cfg, segs, t)[0] for t in np.arange(roll.t0_s, roll.t1_s, 0.001)])
    assert np.max(np.abs(r[:, 0])) == pytest.approx(cfg.rate_amp_rad_s[0])
    assert np.all(r[:, 1:] == 0.0) and abs(r[:, 0].mean()) < 1e-3
    assert excitation(cfg, segs, total + 1.0)[2] == "done"


def _est(**kw) -> StateEstimate:
    base = dict(t_boot_s=1.0, height_m=1.0, vz_up_m_s=0.0, roll_rad=0.0, pitch_rad=0.0, yaw_rad=0.0,
                rates_frd_rad_s=(0.0, 0.0, 0.0), pos_ned_m=(0.0, 0.0, -1.5), vel_ned_m_s=(0.0, 0.0, 0.0))
    base.update(kw)
    return StateEstimate(**base)


def test_hold_law_signs():
    cfg = IdentifyConfig()
    ref = HoldRef((0.0, 0.0, -1.5), 0.0, 0.5)
    sp, _ = hold_step(cfg, ref, HoldState(), _est(), 0.0)
    assert sp.thrust_norm == pytest.approx(0.5) and sp.roll_rate_rad_s == 0.0
    low, _ = hold_step(cfg, ref, HoldState(), _est(pos_ned_m=(0.0, 0.0, -1.4)), 0.0)
    assert low.thrust_norm > 0.5                  # below the hold height: more thrust
    east, _ = hold_step(cfg, ref, HoldState(), _est(pos_ned_m=(0.0, 0.3, -1.5)), 0.0)
    assert east.roll_rate_rad_s < 0               # right of the point: roll left
    north, _ = hold_step(cfg, ref, HoldState(), _est(pos_ned_m=(0.3, 0.0, -1.5)), 0.0)
    assert north.pitch_rate_rad_s > 0             # ahead of the point: pitch up (back)
    exc, _ = hold_step(cfg, ref, HoldState(), _est(), 0.0, (0.6, 0.0, 0.0), 0.05)
    assert exc.roll_rate_rad_s == pytest.approx(0.6) and exc.thrust_norm == pytest.approx(0.55)


def test_identify_table_in_the_defaults_and_errors_name_the_key():
    text = to_toml(AppConfig())
    assert "[identify]" in text and "rate_amp_rad_s" in text and "max_height_error_m" in text
    with pytest.raises(ConfigError, match="identify.thrust_step_norm"):
        load_config(None, {"identify.thrust_step_norm": 0.5})
    with pytest.raises(ConfigError, match="identify.rate_amp_rad_s"):
        load_config(None, {"identify.rate_amp_rad_s": [0.5, 0.5]})


def test_vehicle_file_loads_as_a_config_and_keeps_the_base_file(tmp_path):
    res = IdentifyResult()
    res.values.update({"controller.vehicle.hover_thrust_norm": 0.6, "controller.latency_s": 0.02,
                       "controller.lateral.rate_tau_s": [0.05, 0.051], "gear.height_m": 0.13})
    res.std.update({"controller.vehicle.hover_thrust_norm": 1e-4, "controller.latency_s": 1e-4})
    res.fits["thrust"] = ResponseFit(FIRST_ORDER, 16.3, 0.01, 0.03, r2=0.98)
    base = {"slope": {"roll_deg": 5.0}, "gear": {"layout": "x"}}
    p = tmp_path / "vehicle.toml"
    p.write_text(vehicle_toml(res, base))
    cfg = load_config(p)
    assert cfg.controller.vehicle.hover_thrust_norm == 0.6 and cfg.controller.latency_s == 0.02
    assert cfg.controller.lateral.rate_tau_s == (0.05, 0.051)
    assert cfg.gear.height_m == 0.13 and cfg.gear.layout == "x" and cfg.slope.roll_deg == 5.0
    assert cfg.identify.result["refused"] is False
    assert cfg.identify.result["fit"]["thrust"]["r2"] == 0.98
    assert "± 0.0001" in p.read_text()


def test_analyse_refuses_a_stopped_flight_and_a_flight_without_data():
    d = FlightData(stopped="identify stopped in roll: tilt 16.0° (bound 15.0°)")
    res = analyse(d, IdentifyConfig(), 0.05)
    assert not res.ok and "tilt 16.0" in res.refused[0]
    assert not analyse(FlightData(), IdentifyConfig(), 0.05).ok
    assert math.isnan(FlightData().air_time_s())
