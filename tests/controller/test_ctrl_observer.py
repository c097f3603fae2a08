"""Observer (eq. 15): Hurwitz / Schur checks, convergence, measurement selection."""

from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.testing import assert_allclose

from ctrl_helpers import DT, LinearPlant
from companion.controller.config import paper_vehicle
from companion.controller.models import rate_interface_models, torque_models
from companion.controller.observer import design_observer, observer_init, observer_predict, observer_step
from companion.errors import ConfigError, DimensionError

RATE = rate_interface_models(paper_vehicle())
TORQUE = torque_models(paper_vehicle())


@pytest.mark.parametrize("name", ["height", "roll", "yaw"])
@pytest.mark.parametrize("measured,poles", [((0, 1), (-40.0, -50.0)), ((0,), (-20.0, -25.0))])
def test_observer_poles_hurwitz_and_schur(name: str, measured, poles) -> None:
    obs = design_observer(RATE[name], DT, measured=measured, poles=poles)
    assert_allclose(np.sort(obs.continuous_eigenvalues.real), np.sort(poles), rtol=1e-9)
    assert np.all(obs.continuous_eigenvalues.real < 0)
    assert np.all(np.abs(obs.discrete_eigenvalues) < 1)
    assert_allclose(np.sort(np.abs(obs.discrete_eigenvalues)), np.sort(np.exp(np.array(poles) * DT)), rtol=1e-9)


@pytest.mark.parametrize("model", [RATE["roll"], TORQUE["height"]])
@pytest.mark.parametrize("measured", [(0, 1), (0,)])
def test_observer_converges_from_wrong_start(model, measured) -> None:
    obs = design_observer(model, DT, measured=measured, poles=(-20.0, -30.0))
    plant = LinearPlant(model, [0.3, -0.5])
    cm = obs.c_meas
    ym_prev = cm @ plant.x
    x = np.zeros(2)
    err = []
    for k in range(750):
        u = np.array([math.sin(2.0 * k * DT)])
        plant.advance(u, lambda t: 0.0)
        ym = cm @ plant.x
        x = observer_step(obs, x, u, ym_prev, ym)
        ym_prev = ym
        err.append(np.abs(x - plant.x).max())
    scale = max(1.0, np.abs(plant.x).max())
    assert err[0] > 1e-2
    assert err[-1] < 1e-4 * scale  # FOH on y: residual O(dt^2) for a smooth output


def test_observer_warm_start_and_prediction() -> None:
    obs = design_observer(RATE["height"], DT, measured=(0, 1), poles=(-20.0, -25.0))
    x = observer_init(obs, [1.2, -0.1])
    assert_allclose(x, [1.2, -0.1])
    obs_p = design_observer(RATE["height"], DT, measured=(0,), poles=(-20.0, -25.0))
    assert_allclose(observer_init(obs_p, [1.2]), [1.2, 0.0])
    # steady state of a constant-position measurement with zero input is that position
    xs = observer_step(obs, x, [0.0], [1.2, 0.0], [1.2, 0.0])
    assert np.all(np.isfinite(xs))
    xp = observer_predict(obs, np.array([1.0, 0.5]), [0.0])
    assert_allclose(xp, [1.0 + 0.5 * DT, 0.5], rtol=1e-12)


def test_observer_lqe_option() -> None:
    obs = design_observer(RATE["roll"], DT, measured=(0,), process_noise=np.diag([0.0, 100.0]),
                          meas_noise=np.array([[1e-4]]))
    assert np.all(obs.continuous_eigenvalues.real < 0)


def test_observer_rejects_unobservable_and_unstable() -> None:
    with pytest.raises(ConfigError, match="obs_measured"):
        design_observer(TORQUE["height"], DT, measured=(1,), poles=(-10.0, -20.0))  # rate only: position lost
    with pytest.raises(ConfigError, match="Hurwitz"):
        design_observer(RATE["roll"], DT, measured=(0, 1), h=np.zeros((2, 2)))   # A has eigenvalue 0
    with pytest.raises(DimensionError, match="obs_poles_rad_s"):
        design_observer(RATE["roll"], DT, measured=(0,), poles=(-10.0,))
    with pytest.raises(DimensionError, match="obs_measured"):
        design_observer(RATE["roll"], DT, measured=(2,), poles=(-10.0, -20.0))
    with pytest.raises(ConfigError, match="obs_poles_rad_s"):
        design_observer(RATE["roll"], DT, measured=(0,), poles=(-10.0, -10.0))  # repeated, single output
