"""Closed loop on the SITL's nonlinear plant (sitl.plant) through its PX4-like rate loop and mixer.

The companion controller runs at 250 Hz on ground-truth estimates (sensor noise and random
disturbances off, ground effect on), its setpoints reach the rate controller 10 ms later; physics at
1 kHz, rate loop every 2 ms. Flat ground only: on a slope the vehicle drifts sideways during the
roll flare (pitfall 10, no horizontal control yet) and the slope-relative height then changes with
the drift, which is not what these tests are about.
"""

from __future__ import annotations

import dataclasses
import math
from collections import deque

import numpy as np
import pytest

sitl_plant = pytest.importorskip("sitl.plant")
sitl_rate = pytest.importorskip("sitl.rate_control")
sitl_params = pytest.importorskip("sitl.params")
sitl_dyn = pytest.importorskip("sitl.dynamics")
sitl_vehicle = pytest.importorskip("sitl.vehicle")

from companion.controller.config import VehicleParams, default_config  # noqa: E402
from companion.controller.pipeline import Controller  # noqa: E402
from companion.controller.reference import GearGeometry, Slope  # noqa: E402
from companion.types import RateThrustSetpoint, StateEstimate  # noqa: E402

pytestmark = pytest.mark.slow


def _fly(*, rc_on: bool, true=None, roll_deg: float = 0.0, latency_s: float = 0.010):
    nom = sitl_vehicle.paper_vehicle()
    pc = sitl_plant.PlantConfig(slope_roll_deg=roll_deg, start="hover", start_height_m=1.0, disturbances=False,
                                sensor_noise=False, true=true)
    plant = sitl_plant.Plant(pc, np.random.default_rng(0))
    params = sitl_params.ParamStore(hover_thrust_norm=nom.hover_thrust_norm)
    dt = 0.001
    div = sitl_rate.rate_loop_period_steps(float(params["IMU_GYRO_RATEMAX"]), dt)
    rate_ctl = sitl_rate.RateController(params, div * dt)
    alloc = sitl_rate.Allocator(nom, (float(params["SIM_TQ_ACC_RP"]), float(params["SIM_TQ_ACC_RP"]),
                                      float(params["SIM_TQ_ACC_Y"])), float(params["THR_MDL_FAC"]))
    tau_rp, tau_y = sitl_rate.RATE_LOOP_TAU_S, sitl_rate.YAW_RATE_LOOP_TAU_S
    veh = VehicleParams(mass_kg=nom.mass_kg, hover_thrust_norm=nom.hover_thrust_norm, arm_length_m=nom.arm_length_m,
                        inertia_kg_m2=nom.inertia_kg_m2, rate_tau_s=(tau_rp, tau_rp, tau_y))
    ctrl = Controller(default_config(veh, rc_enabled=rc_on, latency_s=latency_s, lateral_enabled=False),
                      Slope(math.radians(roll_deg)),
                      GearGeometry(nom.gear_feet_frd_m))
    queue: deque[tuple[float, RateThrustSetpoint]] = deque()
    sp_cur = RateThrustSetpoint(0.0, 0.0, 0.0, nom.hover_thrust_norm)
    motors = [plant.hover_motor_cmd()] * 4
    t_plan, plan, rows = 2.0, None, []
    for n in range(int(6.4 / dt)):
        t = n * dt
        if n % 4 == 0:
            st = plant.state
            pos, vel, om = st.pos_ned_m, st.vel_ned_m_s, st.omega_frd_rad_s
            r, p, y = sitl_dyn.euler_from_quat(*(float(v) for v in st.q_wxyz))
            est = StateEstimate(t, float(plant.surface_height_below(pos[0], pos[1]) - pos[2]), float(-vel[2]),
                                r, p, y, tuple(float(v) for v in om), tuple(float(v) for v in pos),
                                tuple(float(v) for v in vel))
            if plan is None and t >= t_plan - 1e-9:
                plan = ctrl.plan(est, t)
            sp, d = ctrl.step(est, t)
            if plan is not None:
                rows.append((t, d))
            queue.append((t + latency_s - 1e-9, sp))
        while queue and queue[0][0] <= t:
            sp_cur = queue.popleft()[1]
        if n % div == 0:
            g = plant.state.omega_frd_rad_s
            rate_ctl.filter_gyro(float(g[0]), float(g[1]), float(g[2]))
            tq = rate_ctl.update(sp_cur.roll_rate_rad_s, sp_cur.pitch_rate_rad_s, sp_cur.yaw_rate_rad_s, True, False)
            motors = alloc.allocate(tq[0], tq[1], tq[2], sp_cur.thrust_norm)
            rate_ctl.set_saturation(alloc.sat_pos, alloc.sat_neg)
        plant.step(dt, motors)
    t_arr = np.array([r[0] for r in rows])
    err = np.array([np.subtract(r[1].y, r[1].y_ref) for r in rows])
    before_tf = t_arr < plan.tf_s - 0.01
    return plant.landing_result(), plan, err[before_tf], rows


def test_sitl_flat_landing_heavy_vehicle_rc_vs_no_rc() -> None:
    """15 % heavier than configured (plus ground effect near the surface): with the RC the height
    tracks to ~1 cm and touches down at tf; without it the vehicle sinks and lands over 1 s early."""
    heavy = dataclasses.replace(sitl_vehicle.paper_vehicle(), mass_kg=1.6 * 1.15)
    res, plan, err, rows = _fly(rc_on=True, true=heavy)
    assert res["on_patch"]
    assert abs(res["touchdown_time_s"] - plan.tf_s) < 0.05
    assert res["normal_speed_mps"] < 0.15
    assert np.max(np.abs(err[:, 0])) < 0.015
    assert abs(err[-1, 0]) < 0.003
    assert rows[0][1].delta_hat[0] == pytest.approx(-0.5 * 0.15, rel=0.1)  # warm-started by t0
    res_n, plan_n, err_n, _ = _fly(rc_on=False, true=heavy)
    assert np.max(np.abs(err_n[:, 0])) > 0.05
    assert res_n["touchdown_time_s"] < plan_n.tf_s - 0.5


def test_sitl_small_slope_touches_down_aligned() -> None:
    """5 deg roll slope: the attitude matches the slope at touchdown (the sideways drift/speed of
    pitfalls 10 and 13 are real but not controlled here)."""
    res, plan, err, _ = _fly(rc_on=True, roll_deg=5.0)
    assert res["on_patch"]
    assert res["attitude_error_rad"] < 0.01
    assert np.max(np.abs(err[:, 1])) < 0.01
    assert res["normal_speed_mps"] < 0.3
