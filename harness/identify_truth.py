"""What ``companion identify`` should find on our SITL: the truth of a simulated vehicle.

* Hover thrust: ``m g / T_max`` of the *true* vehicle (``sitl.vehicle.VehicleParams``), level,
  out of ground effect.
* Thrust gain: ``T_max / m``, m/s^2 per unit normalised thrust; thrust lag: the motor time constant
  (rotor speed first order; thrust ~ speed^2 is linear in small changes, same time constant).
* Link latency: the SITL's companion -> autopilot delay ``SimConfig.latency_ms`` plus its
  autopilot -> companion delay where it has one (``telemetry_latency_ms``, 0 when absent).
* Rest height: the true CoM height above the ground while the vehicle sits there (measured on
  the plant in the test, gear compression included).
* Rate loop: there is no closed form (PX4-like PID on the filtered gyro, D on the measurement,
  motor lag, allocator), so it is **measured on the SITL itself**: :func:`rate_loop_truth` puts
  the simulated vehicle, noise and disturbances off, in OFFBOARD hover, steps the rate setpoint of
  one axis directly into the commander (no link, no latency) and fits the same first-order +
  dead-time model identify fits to the plant's *true* body rate. That fit is the truth identify's
  ``rate_tau_s`` / ``rate_delay_s`` are compared with.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from companion.identify.fit import FIRST_ORDER, ResponseFit, fit_response
from sitl.plant import PlantConfig
from sitl.px4_modes import MavResult, Mode
from sitl.sim import SimConfig, Simulation

__all__ = ["rate_loop_truth", "rate_step_response"]


def rate_step_response(plant: PlantConfig, axis: int, amp_rad_s: float = 0.5, dur_s: float = 0.6,
                       params_file: str | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Times (s after the step) and the true body rate of ``axis`` after a rate-setpoint step of
    ``amp_rad_s``, on a noise-free copy of ``plant`` hovering at 3 m in OFFBOARD."""
    quiet = dataclasses.replace(plant, disturbances=False, sensor_noise=False, start="hover",
                                start_height_m=3.0, wind_ned_m_s=(0.0, 0.0, 0.0), gust_std_m_s=0.0)
    sim = Simulation(SimConfig(plant=quiet, params_file=params_file))
    c = sim.commander
    hov = float(sim.plant.hover_motor_cmd())
    sp = [0.0, 0.0, 0.0]
    c.on_attitude_target(sim.t_s, 128, (1, 0, 0, 0), *sp, hov)
    if c.request_mode(Mode.OFFBOARD) != MavResult.ACCEPTED:
        raise RuntimeError("the SITL refused OFFBOARD for the rate-loop step")
    for i in range(300):
        if i % 4 == 0:
            c.on_attitude_target(sim.t_s, 128, (1, 0, 0, 0), *sp, hov)
        sim.step()
    sp[axis] = amp_rad_s
    t0, ts, ws = sim.t_s, [], []
    while sim.t_s < t0 + dur_s:
        if sim._n % 4 == 0:
            c.on_attitude_target(sim.t_s, 128, (1, 0, 0, 0), *sp, hov)
        sim.step()
        ts.append(sim.t_s - t0)
        ws.append(float(sim.plant.state.omega_frd_rad_s[axis]))
    return np.array(ts), np.array(ws)


def rate_loop_truth(plant: PlantConfig, axis: int, model: str = FIRST_ORDER,
                    params_file: str | None = None) -> ResponseFit:
    """The SITL's own rate loop on ``axis`` (0 roll, 1 pitch, 2 yaw) as ``model`` + dead time,
    fitted to a noise-free step response (see the module docstring)."""
    dur = 1.2 if axis == 2 else 0.6
    ts, ws = rate_step_response(plant, axis, dur_s=dur, params_file=params_file)
    return fit_response(np.array([-1.0, 0.0]), np.array([0.0, 0.5]), ts, ws, model=model,
                        fit_offset=False, gain=1.0)


def rate_loop_truth_doublets(plant: PlantConfig, axis: int, icfg: "IdentifyConfig | None" = None,
                             model: str = FIRST_ORDER, params_file: str | None = None,
                             signal: str = "reported") -> ResponseFit:
    """The SITL's rate loop fitted as identify fits it: the same doublets (``[identify]``), sent
    straight into the commander at 250 Hz (no link, no noise, no hold loop), ``signal`` = the
    rate PX4 reports (``"reported"``: its filtered gyro, what ATTITUDE carries) or the plant's true
    body rate (``"true"``). The first-order + dead-time model cannot represent the loop's ~8 %
    overshoot exactly, so its best ``tau`` depends on the excitation; this is the truth for
    identify's excitation, :func:`rate_loop_truth` the one for a step."""
    from companion.identify.config import IdentifyConfig
    from companion.identify.excite import Segment, excitation
    ic = icfg or IdentifyConfig()
    quiet = dataclasses.replace(plant, disturbances=False, sensor_noise=False, start="hover",
                                start_height_m=3.0, wind_ned_m_s=(0.0, 0.0, 0.0), gust_std_m_s=0.0)
    sim = Simulation(SimConfig(plant=quiet, params_file=params_file))
    c = sim.commander
    hov = float(sim.plant.hover_motor_cmd())
    c.on_attitude_target(sim.t_s, 128, (1, 0, 0, 0), 0.0, 0.0, 0.0, hov)
    if c.request_mode(Mode.OFFBOARD) != MavResult.ACCEPTED:
        raise RuntimeError("the SITL refused OFFBOARD for the rate-loop doublets")
    dur = ic.rate_doublets * (2 * ic.rate_pulse_s[axis] + ic.rate_gap_s)
    seg = (Segment("x", "rate", 0.3, 0.3 + dur, axis),)
    t_u, u, t_y, y = [], [], [], []
    while sim.t_s < dur + 0.6:
        if sim._n % 4 == 0:
            d_rates, _, _ = excitation(ic, seg, sim.t_s)
            c.on_attitude_target(sim.t_s, 128, (1, 0, 0, 0), *d_rates, hov)
            t_u.append(sim.t_s)
            u.append(d_rates[axis])
        sim.step()
        t_y.append(sim.t_s)
        y.append(float(sim.rate_ctrl.rate[axis]) if signal == "reported"
                 else float(sim.plant.state.omega_frd_rad_s[axis]))
    return fit_response(np.array(t_u), np.array(u), np.array(t_y), np.array(y), model=model,
                        fit_offset=False, gain=1.0, delay_bounds_s=(0.0, 0.6 if axis == 2 else 0.3))


def rate_loop_truth_replay(plant: PlantConfig, axis: int, t_u: np.ndarray, u: np.ndarray,
                           model: str = FIRST_ORDER, params_file: str | None = None,
                           param_overrides: dict[str, float] | None = None) -> ResponseFit:
    """The SITL's rate loop fitted on **the same input identify flew**: the rate setpoints
    ``u(t_u)`` of ``axis`` as identify sent them (hold + doublets) fed straight into the commander
    of a noise-free copy of ``plant`` (no link, other axes 0), the rate PX4 reports (its filtered
    gyro) fitted with the same model. Isolates identify's own error (noise, link, stamp mapping,
    the flight around it) from the model's dependence on the excitation. ``param_overrides``: the
    PX4 parameters on top of ``params_file`` (a vehicle file's ``[px4]``, as the flight had them)."""
    quiet = dataclasses.replace(plant, disturbances=False, sensor_noise=False, start="hover",
                                start_height_m=3.0, wind_ned_m_s=(0.0, 0.0, 0.0), gust_std_m_s=0.0)
    sim = Simulation(SimConfig(plant=quiet, params_file=params_file,
                               param_overrides=dict(param_overrides or {})))
    c = sim.commander
    hov = float(sim.plant.hover_motor_cmd())
    c.on_attitude_target(sim.t_s, 128, (1, 0, 0, 0), 0.0, 0.0, 0.0, hov)
    if c.request_mode(Mode.OFFBOARD) != MavResult.ACCEPTED:
        raise RuntimeError("the SITL refused OFFBOARD for the rate-loop replay")
    t_u = np.asarray(t_u, float) - float(t_u[0]) + 0.3
    u = np.asarray(u, float)
    k, sp = 0, [0.0, 0.0, 0.0]
    t_sent, u_sent, t_y, y = [0.0], [0.0], [], []
    while sim.t_s < t_u[-1] + 0.3:
        while k < t_u.size and t_u[k] <= sim.t_s + 1e-9:
            sp[axis] = float(u[k])
            c.on_attitude_target(sim.t_s, 128, (1, 0, 0, 0), *sp, hov)
            t_sent.append(sim.t_s)
            u_sent.append(sp[axis])
            k += 1
        sim.step()
        t_y.append(sim.t_s)
        y.append(float(sim.rate_ctrl.rate[axis]))
    return fit_response(np.array(t_sent), np.array(u_sent), np.array(t_y), np.array(y), model=model,
                        fit_offset=False, gain=1.0, delay_bounds_s=(0.0, 0.6 if axis == 2 else 0.3))
