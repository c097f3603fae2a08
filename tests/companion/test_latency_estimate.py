"""Online latency estimate (companion/estimation/latency.py) against signals of a known delay.

The synthetic rate loop is simulated on a time grid 8x finer than the tick: the command is held
over each tick (as PX4 holds a setpoint), delayed by a continuous dead time (not a multiple of the
tick) and low-passed by a first-order lag; the "measured" rate is sampled at the ticks with noise.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.errors import ConfigError, DimensionError
from companion.estimation.latency import (LatencyConfig, LatencyTracker, first_order_response, fit_dead_time,
                                          rate_delay_from_fit)

DT = 0.004
TAU = 0.043


def _rate_loop(cmd: np.ndarray, delay_s: float, tau_s: float, sub: int = 8) -> np.ndarray:
    """Rate at each tick of a first-order lag ``tau`` fed the tick-held command ``delay_s`` late."""
    h = DT / sub
    y = np.empty(len(cmd))
    x = float(cmd[0])
    for k in range(len(cmd)):
        y[k] = x
        for j in range(sub):
            i = math.floor((k * DT + j * h - delay_s) / DT + 1e-9)
            x += h / tau_s * (cmd[min(max(i, 0), len(cmd) - 1)] - x)
    return y


def _command(rng: np.random.Generator, n: int) -> np.ndarray:
    """A closed-loop-like rate command: a wandering low-frequency part plus tick-level chatter."""
    slow = np.cumsum(rng.normal(0.0, 0.05, n))
    slow -= np.convolve(slow, np.ones(50) / 50, "same")
    return slow + rng.normal(0.0, 0.1, n)


@pytest.mark.parametrize("delay_s", [0.0, 0.0107, 0.0333, 0.05, 0.0617, 0.09])
def test_fit_recovers_a_known_dead_time_within_2_ms(delay_s):
    rng = np.random.default_rng(1)
    cmd = np.column_stack([_command(rng, 500), _command(rng, 500)])
    meas = np.column_stack([_rate_loop(cmd[:, i], delay_s, TAU) for i in range(2)])
    meas += rng.normal(0.0, 0.01, meas.shape)
    fit = fit_dead_time(cmd, meas, DT, TAU, 0.15)
    assert abs(fit.delay_s - delay_s) <= 0.002, fit
    assert fit.r2 > 0.9
    assert all(abs(g - 1.0) < 0.1 for g in fit.gain)


def test_a_slower_rate_loop_reads_as_a_longer_delay_of_the_controllers_model():
    # the lag is fixed to the controller's model: a 0.065 s loop after 0.036 s (PX4 SIH) seen through
    # a 0.043 s model reads longer than its dead time, by at most the lag difference (the free gain
    # takes the rest)
    rng = np.random.default_rng(2)
    cmd = _command(rng, 600)
    meas = _rate_loop(cmd, 0.036, 0.065) + rng.normal(0.0, 0.005, 600)
    fit = fit_dead_time(cmd, meas, DT, TAU, 0.15)
    assert 0.036 + 0.002 < fit.delay_s < 0.036 + (0.065 - TAU), fit


def test_first_order_response_is_the_zoh_discretisation():
    y = first_order_response(np.ones(50), DT, TAU)
    assert y[0] == 1.0 and np.allclose(y, 1.0)
    u = np.r_[0.0, np.ones(49)]
    y = first_order_response(u, DT, TAU)
    # y[k] depends on commands up to k - 1: the step of u[1] shows from y[2] on
    assert y[1] == 0.0 and y[2] == pytest.approx(1.0 - math.exp(-DT / TAU))
    assert y[-1] == pytest.approx(1.0 - math.exp(-48 * DT / TAU))


def test_fit_rejects_bad_input():
    with pytest.raises(DimensionError, match="same"):
        fit_dead_time(np.zeros(100), np.zeros(99), DT, TAU, 0.1)
    with pytest.raises(DimensionError, match="at least"):
        fit_dead_time(np.zeros(20), np.zeros(20), DT, TAU, 0.1)
    with pytest.raises(ConfigError, match="tau_s"):
        fit_dead_time(np.zeros(100), np.zeros(100), DT, 0.0, 0.1)
    with pytest.raises(ConfigError, match="max_delay_s"):
        fit_dead_time(np.zeros(100), np.zeros(100), DT, TAU, -1.0)


def test_latency_config_names_the_bad_key():
    with pytest.raises(ConfigError, match="latency.window_s"):
        LatencyConfig(window_s=0.0)
    with pytest.raises(ConfigError, match="latency.search_update_s"):
        LatencyConfig(search_update_s=0.0)
    with pytest.raises(ConfigError, match="latency.quick_window_s"):
        LatencyConfig(quick_window_s=1.5)
    with pytest.raises(ConfigError, match="latency.max_delay_s"):
        LatencyConfig(min_window_s=0.5, max_delay_s=0.3)
    with pytest.raises(ConfigError, match="latency.enabled"):
        LatencyConfig(enabled=1)  # type: ignore[arg-type]


def test_tracker_fits_every_update_and_rejects_a_vehicle_at_rest():
    rng = np.random.default_rng(3)
    n = 1500
    cmd = np.column_stack([_command(rng, n), _command(rng, n)])
    meas = np.column_stack([_rate_loop(cmd[:, i], 0.042, TAU) for i in range(2)])
    cfg = LatencyConfig()
    tr = LatencyTracker(cfg, DT, TAU)
    fits = [f for k in range(n) if (f := tr.push(tuple(cmd[k]), tuple(meas[k]))) is not None]
    # quick fits every search_update_s from quick_window_s on (rejected: this hover-like command has
    # less than quick_min_excitation_rad_s), the first regular fit once min_window_s of samples is
    # in, then every update_s
    first = int(round(cfg.min_window_s / DT))
    every = int(round(cfg.update_s / DT))
    quick = len(range(int(round(cfg.quick_window_s / DT)), first, int(round(cfg.search_update_s / DT))))
    assert quick > 0 and all(f.excitation_rad_s < cfg.quick_min_excitation_rad_s for f in fits[:quick])
    assert len(fits) == quick + 1 + (n - first) // every
    assert tr.accepted == len(fits) - quick and tr.estimate_s == pytest.approx(0.042, abs=0.002)
    assert rate_delay_from_fit(tr.estimate_s, 0.022) == pytest.approx(0.020, abs=0.002)
    assert rate_delay_from_fit(0.01, 0.022) == 0.0
    # at rest: no excitation, no accepted fit, the estimate is kept
    rest = LatencyTracker(cfg, DT, TAU)
    for _ in range(n):
        rest.push((0.0, 0.0), (rng.normal(0, 1e-3), rng.normal(0, 1e-3)))
    assert rest.accepted == 0 and rest.estimate_s is None
    assert rest.fits == quick + 1 + (n - first) // every
    # a gap restarts the window
    tr.reset()
    assert all(tr.push(tuple(cmd[k]), tuple(meas[k])) is None for k in range(first - 1))


def test_an_oscillating_loop_is_caught_by_the_first_quick_fit():
    # a loop oscillating under a delay far above the configured one (the lockstep hover at 40-60 ms
    # round trip: 1.3-2.2 rad/s of rate command): accepted after quick_window_s, not min_window_s
    rng = np.random.default_rng(5)
    n = 200
    cmd = 12.0 * np.column_stack([_command(rng, n), _command(rng, n)])
    meas = np.column_stack([_rate_loop(cmd[:, i], 0.08, TAU) for i in range(2)]) + rng.normal(0.0, 0.01, (n, 2))
    cfg = LatencyConfig()
    tr = LatencyTracker(cfg, DT, TAU)
    first = next(k + 1 for k in range(n) if tr.push(tuple(cmd[k]), tuple(meas[k])) is not None)
    assert first == int(round(cfg.quick_window_s / DT))
    assert tr.last_fit.excitation_rad_s >= cfg.quick_min_excitation_rad_s
    assert tr.accepted == 1 and tr.estimate_s == pytest.approx(0.08, abs=0.003)


def test_fit_is_the_least_squares_optimum_of_the_grid():
    # brute force: per candidate delay, shift the (equally filtered) model response by linear
    # interpolation and regress; the fit's delay (before the parabola) has the least residual
    from companion.estimation.latency import _smooth  # noqa: PLC0415
    rng = np.random.default_rng(4)
    cmd = np.column_stack([_command(rng, 400), _command(rng, 400)])
    meas = np.column_stack([_rate_loop(cmd[:, i], 0.027, 0.05) for i in range(2)]) + rng.normal(0, 0.02, (400, 2))
    step, max_d, band = 0.001, 0.08, 0.015
    fit = fit_dead_time(cmd, meas, DT, TAU, max_d, step, band)

    def lp(x):
        return first_order_response(first_order_response(x, DT, band), DT, band)

    y0 = lp(_smooth(first_order_response(cmd, DT, TAU)))
    y = lp(_smooth(meas))
    start = int(max_d / DT) + 3
    yc = y[start:] - y[start:].mean(axis=0)
    m = len(yc)

    def sse(d):
        i, f = int(d // DT), d / DT - int(d // DT)
        x = (1 - f) * y0[start - i:start - i + m] + f * y0[start - i - 1:start - i - 1 + m]
        xc = x - x.mean(axis=0)
        g = np.sum(xc * yc, axis=0) / np.sum(xc * xc, axis=0)
        return float(np.sum((yc - g * xc) ** 2))

    grid = np.arange(0.0, max_d + 0.5 * step, step)
    best = grid[int(np.argmin([sse(d) for d in grid]))]
    assert abs(fit.delay_s - best) <= step
    assert fit.r2 == pytest.approx(1.0 - sse(fit.delay_s) / float(np.sum(yc * yc)), abs=1e-3)
