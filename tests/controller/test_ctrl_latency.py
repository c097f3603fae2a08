"""Controller.set_latency: the online latency estimate handed to the delay lines and the plan."""

from __future__ import annotations

import pytest

from ctrl_helpers import DT, QuadPlant, config, gear, slope_deg
from companion.controller.config import default_config, paper_vehicle
from companion.controller.pipeline import Controller
from companion.errors import ConfigError


def _setpoints(ctrl: Controller, plant: QuadPlant, n_hover: int = 150, n_land: int = 300, set_at: int | None = None,
               latency_s: float = 0.0):
    out = []
    for k in range(n_hover + n_land):
        if k == set_at:
            ctrl.set_latency(latency_s)
        if k == n_hover:
            ctrl.plan(plant.estimate(), k * DT)
        sp, _ = ctrl.step(plant.estimate(), k * DT)
        out.append(sp)
        plant.advance(sp)
    return out


def test_set_latency_flies_as_if_it_had_been_configured():
    # paper mode (no predictor): set in the hover, the controller is the one configured with it
    a = _setpoints(Controller(config(latency_s=0.0), slope_deg(10), gear()),
                   QuadPlant(latency_s=0.02, hover_true=0.55), set_at=0, latency_s=0.02)
    b = _setpoints(Controller(config(latency_s=0.02), slope_deg(10), gear()),
                   QuadPlant(latency_s=0.02, hover_true=0.55))
    assert a == b


def test_set_latency_to_the_configured_value_changes_nothing():
    cfg = default_config(paper_vehicle())     # lateral mode, as flown
    a = _setpoints(Controller(cfg, slope_deg(10), gear()), QuadPlant(hover_true=0.55), set_at=50,
                   latency_s=cfg.latency_s)
    b = _setpoints(Controller(cfg, slope_deg(10), gear()), QuadPlant(hover_true=0.55))
    assert a == b


def test_set_latency_deepens_the_delay_line_and_reaches_the_plan():
    cfg = default_config(paper_vehicle())
    ctrl = Controller(cfg, slope_deg(10), gear())
    plant = QuadPlant(hover_true=0.55)
    for k in range(20):
        sp, _ = ctrl.step(plant.estimate(), k * DT)
        plant.advance(sp)
    assert ctrl.latency_s == cfg.latency_s
    assert ctrl.plan_request(plant.estimate(), 1.0).latency_s is None
    ctrl.set_latency(0.08)
    assert ctrl.latency_s == 0.08
    assert ctrl.plan_request(plant.estimate(), 1.0).latency_s == 0.08
    for k in range(20, 60):       # the taps now reach 0.08 + the rate loop's dead time back
        sp, _ = ctrl.step(plant.estimate(), k * DT)
        assert sp.is_finite()
        plant.advance(sp)
    with pytest.raises(ConfigError, match="latency_s"):
        ctrl.set_latency(-0.01)
    with pytest.raises(ConfigError, match="latency_s"):
        ctrl.set_latency(float("nan"))
