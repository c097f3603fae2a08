"""Channel models (eq. 3 torque model, PX4 rate-interface model) and discretisation helpers."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.integrate
import scipy.signal
from numpy.testing import assert_allclose

from companion.controller.config import VehicleParams, paper_vehicle
from companion.controller.models import (
    LinearModel,
    block_diag_models,
    discretize_zoh,
    hold_matrices,
    is_controllable,
    is_observable,
    rate_interface_models,
    torque_models,
)
from companion.errors import ConfigError, DimensionError


def test_torque_models_gains_are_eq5() -> None:
    v = paper_vehicle()
    ms = torque_models(v)
    assert_allclose(ms["height"].b[1, 0], 1.0 / 1.6)
    assert_allclose(ms["roll"].b[1, 0], 0.28 / 0.0387)
    assert_allclose(ms["pitch"].b[1, 0], 0.28 / 0.0351)
    assert_allclose(ms["yaw"].b[1, 0], 1.0 / 0.0563)
    for m in ms.values():
        assert_allclose(m.a, [[0.0, 1.0], [0.0, 0.0]])
        assert_allclose(m.c, [[1.0, 0.0]])


def test_rate_interface_models_transfer_functions() -> None:
    v = VehicleParams(mass_kg=2.0, max_thrust_n=40.0, rate_tau_s=(0.04, 0.05, 0.08))
    ms = rate_interface_models(v)
    # thrust channel: z'' = (T_max/m) u, T_max/m = g / hover
    assert_allclose(ms["height"].b[1, 0], 20.0)
    assert_allclose(v.hover_thrust, 2.0 * 9.80665 / 40.0)
    assert_allclose(v.thrust_gain_m_s2, v.g_m_s2 / v.hover_thrust)
    for ch, tau in (("roll", 0.04), ("pitch", 0.05), ("yaw", 0.08)):
        num, den = scipy.signal.ss2tf(ms[ch].a, ms[ch].b, ms[ch].c, [[0.0]])
        assert_allclose(num[0], [0.0, 0.0, 1.0 / tau], rtol=1e-12, atol=1e-12)  # N = 1/tau
        assert_allclose(den, [1.0, 1.0 / tau, 0.0], rtol=1e-12)              # D = s (s + 1/tau)


def test_discretize_zoh_double_integrator_closed_form() -> None:
    b, dt = 3.0, 0.004
    m = torque_models(paper_vehicle())["height"]
    m = LinearModel(m.a, m.b * b / m.b[1, 0], m.c)
    dm = discretize_zoh(m, dt)
    assert_allclose(dm.ad, [[1.0, dt], [0.0, 1.0]], atol=1e-15)
    assert_allclose(dm.bd[:, 0], [b * dt * dt / 2, b * dt], rtol=1e-12)


def test_hold_matrices_match_quadrature() -> None:
    ms = rate_interface_models(paper_vehicle())
    a = ms["roll"].a
    bf = np.array([[0.3], [1.0]])
    bz = ms["roll"].b
    dt = 0.004
    hm = hold_matrices(a, bf, bz, dt)

    def expa(s: float) -> np.ndarray:
        return scipy.linalg.expm(a * s)

    import scipy.linalg
    g0 = np.array([[scipy.integrate.quad(lambda s, i=i, j=j: expa(s)[i, j], 0, dt)[0] for j in range(2)]
                   for i in range(2)])
    g1 = np.array([[scipy.integrate.quad(lambda s, i=i, j=j: expa(dt - s)[i, j] * s / dt, 0, dt)[0]
                    for j in range(2)] for i in range(2)])
    assert_allclose(hm.phi, expa(dt), rtol=1e-12)
    assert_allclose(hm.g_zoh, g0 @ bz, rtol=1e-9)
    assert_allclose(hm.g_next, g1 @ bf, rtol=1e-9)
    assert_allclose(hm.g_prev, (g0 - g1) @ bf, rtol=1e-9)


def test_block_diag_models_stack_channels() -> None:
    ms = rate_interface_models(paper_vehicle())
    big = block_diag_models(*ms.values())
    assert (big.n, big.p, big.m) == (8, 4, 4)
    assert is_controllable(big.a, big.b)
    assert is_observable(big.a, big.c)
    assert not is_controllable(big.a, big.b[:, :3])  # yaw input removed
    assert not is_observable(big.a, big.c[1:])      # height not measured
    assert big.state_names[0] == "z_up_m"


def test_linear_model_rejects_bad_shapes_and_values() -> None:
    with pytest.raises(DimensionError, match="model.B"):
        LinearModel(np.eye(2), np.ones((3, 1)), np.ones((1, 2)))
    with pytest.raises(DimensionError, match="model.C"):
        LinearModel(np.eye(2), np.ones((2, 1)), np.ones((1, 3)))
    with pytest.raises(DimensionError, match="model.A"):
        LinearModel(np.ones((2, 3)), np.ones((2, 1)), np.ones((1, 3)))
    with pytest.raises(ConfigError, match="model.A"):
        LinearModel([[math.nan, 1.0], [0.0, 0.0]], np.ones((2, 1)), np.ones((1, 2)))
    with pytest.raises(ConfigError, match="dt_s"):
        discretize_zoh(rate_interface_models(paper_vehicle())["roll"], 0.0)
