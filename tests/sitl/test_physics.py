"""Closed-form checks of the SITL plant (sitl.plant and its modules)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from numpy.testing import assert_allclose
from scipy.spatial.transform import Rotation

from sitl.dynamics import quat_from_euler, rotmat_from_quat
from sitl.plant import Plant, PlantConfig
from sitl.vehicle import GRAVITY_M_S2 as G
from sitl.vehicle import mismatch_paper, paper_vehicle

QUIET = dict(disturbances=False, sensor_noise=False)
NO_DRAG = replace(paper_vehicle(), linear_drag_n_s_m=0.0)
LANDING_KEYS = {"landed_ok", "touchdown_time_s", "attitude_error_rad", "roll_error_rad",
                "pitch_error_rad", "leg_spread_m", "normal_speed_mps", "tangential_speed_mps",
                "landing_point_error_m", "slid_m", "tipped", "all_legs_contact_time_s",
                "first_leg", "settled"}


def make(rng_seed: int = 0, **kw) -> Plant:
    return Plant(PlantConfig(**{**QUIET, **kw}), np.random.default_rng(rng_seed))


def run(plant: Plant, seconds: float, cmd, dt: float = 0.001) -> None:
    for _ in range(round(seconds / dt)):
        plant.step(dt, cmd)


# ----- parameters ------------------------------------------------------------------------------------
def test_vehicle_paper_values_and_hover_fraction():
    v = paper_vehicle()
    assert (v.mass_kg, v.arm_length_m, v.inertia_kg_m2) == (1.6, 0.28, (0.0387, 0.0351, 0.0563))
    assert (v.thrust_coeff, v.drag_coeff) == (4.109e-5, 6.0327e-7)
    assert 0.5 <= v.hover_thrust_norm <= 0.6
    # T_max = 4 b w_max^2 and hover = m g / T_max, exactly
    assert_allclose(v.max_total_thrust_n, 4 * v.thrust_coeff * v.rotor_speed_max_rad_s ** 2, rtol=1e-15)
    assert_allclose(v.hover_thrust_norm, v.mass_kg * G / v.max_total_thrust_n, rtol=1e-15)
    assert len(v.gear_feet_frd_m) == 4 and all(f[2] > 0 for f in v.gear_feet_frd_m)


def test_mismatch_paper_preset():
    nom = paper_vehicle()
    true = mismatch_paper(nom)
    assert_allclose(true.mass_kg, 1.2 * nom.mass_kg, rtol=1e-12)
    assert_allclose(true.inertia_kg_m2, [0.85 * i for i in nom.inertia_kg_m2], rtol=1e-12)
    assert_allclose(true.thrust_coeff, 0.9 * nom.thrust_coeff, rtol=1e-12)
    assert_allclose(true.com_offset_frd_m, (0.0, 0.005, 0.0), atol=1e-15)
    assert (true.drag_coeff, true.gear_feet_frd_m) == (nom.drag_coeff, nom.gear_feet_frd_m)
    # the plant flies the true vehicle: its hover command is the true one
    p = Plant(PlantConfig(nominal=nom, true=true, **QUIET), np.random.default_rng(0))
    assert_allclose(p.hover_motor_cmd(), nom.hover_thrust_norm * 1.2 / 0.9, rtol=1e-12)


# ----- free flight -------------------------------------------------------------------------------------
def test_hover_command_gives_zero_acceleration():
    p = make(ground_effect=False)
    cmd = [p.hover_motor_cmd()] * 4
    run(p, 1.0, cmd)
    s = p.state
    # exact force balance: only round-off remains
    assert_allclose(s.vel_ned_m_s, 0.0, atol=1e-12)
    assert_allclose(s.omega_frd_rad_s, 0.0, atol=1e-12)
    assert_allclose(s.pos_ned_m, (0.0, 0.0, -1.5), atol=1e-12)
    # the accelerometer reads the specific force -g along body z
    assert_allclose(p.sense().acc_frd_m_s2, (0.0, 0.0, -G), atol=1e-9)


def test_ground_effect_factor_matches_cheeseman_bennett():
    # CoM 0.3 m above flat ground, level, hover command: a = g (1/(1 - (R/4z)^2) - 1) upwards
    p = make(start_height_m=0.3, patch_down_offset_m=0.0)  # plane at ground level: flat world
    h = 0.001
    p.step(h, [p.hover_motor_cmd()] * 4)
    ge = 1.0 / (1.0 - (0.12 / (4 * 0.3)) ** 2)
    assert_allclose(-p.state.vel_ned_m_s[2] / h, G * (ge - 1.0), rtol=1e-9)


def test_free_fall_follows_half_g_t_squared():
    p = make(nominal=NO_DRAG, start_height_m=20.0)
    p.reset_state(motor_speed_rad_s=(0.0, 0.0, 0.0, 0.0))
    z0 = p.state.pos_ned_m[2]
    h, n = 0.001, 1000
    run(p, n * h, [0.0] * 4, dt=h)
    t = n * h
    dz = p.state.pos_ned_m[2] - z0
    # symplectic Euler gives exactly g t (t + h) / 2; the continuous answer to within g h t / 2 = 5 mm
    assert_allclose(dz, 0.5 * G * t * (t + h), rtol=1e-9)
    assert_allclose(dz, 0.5 * G * t * t, atol=0.5 * G * h * t + 1e-9)
    assert_allclose(p.state.vel_ned_m_s, (0.0, 0.0, G * t), rtol=1e-9, atol=1e-12)
    assert_allclose(p.sense().acc_frd_m_s2, 0.0, atol=1e-9)  # free fall: no specific force


def test_torque_free_rotation_conserves_world_angular_momentum():
    p = make(nominal=NO_DRAG, start_height_m=300.0)
    p.reset_state(q_wxyz=quat_from_euler(0.3, -0.2, 1.0), omega_frd_rad_s=(3.0, 0.5, 1.0),
                  motor_speed_rad_s=(0.0, 0.0, 0.0, 0.0))
    inertia = np.array(NO_DRAG.inertia_kg_m2)

    def world_momentum_and_energy():
        s = p.state
        r = np.array(rotmat_from_quat(*s.q_wxyz)).reshape(3, 3)
        w = s.omega_frd_rad_s
        return r @ (inertia * w), 0.5 * np.sum(inertia * w * w)

    l0, e0 = world_momentum_and_energy()
    norms = []
    for _ in range(5):
        run(p, 1.0, [0.0] * 4)
        norms.append(np.linalg.norm(p.state.q_wxyz))
    l1, e1 = world_momentum_and_energy()
    assert_allclose(norms, 1.0, atol=1e-12)
    # the rotation update conserves R(q) I w to round-off by construction
    assert_allclose(l1, l0, rtol=0, atol=1e-12)
    # second-order precession: energy drift ~2e-9 over 5 s at 1 kHz
    assert_allclose(e1, e0, rtol=1e-6)
    assert np.linalg.norm(p.state.omega_frd_rad_s - (3.0, 0.5, 1.0)) > 0.01  # it did precess


def test_motor_lag_and_command_clamping():
    veh = paper_vehicle()
    p = make(start_height_m=50.0)
    p.reset_state(motor_speed_rad_s=(0.0, 0.0, 0.0, 0.0))
    run(p, veh.motor_tau_s, [1.0, 0.25, math.nan, 7.0])
    w_max = veh.rotor_speed_max_rad_s
    # first-order lag: after one time constant 1 - 1/e of the step; w_cmd = w_max sqrt(cmd); NaN -> 0, >1 -> 1
    expected = (1.0 - math.exp(-1.0)) * w_max * np.array([1.0, 0.5, 0.0, 1.0])
    assert_allclose(p.state.motor_speed_rad_s, expected, rtol=1e-9)
    with pytest.raises(ValueError):
        p.step(0.001, [0.5, 0.5, 0.5])
    with pytest.raises(ValueError):
        p.step(0.0, [0.5] * 4)


# ----- contact ---------------------------------------------------------------------------------------
def test_resting_below_friction_angle_does_not_creep():
    for slope in (20.0, 30.0):  # friction angle atan(0.6) = 31 deg
        p = make(slope_pitch_deg=slope, start="slope", friction_mu=0.6)
        assert p.legs_in_contact() == (True, True, True, True)
        run(p, 0.5, [0.0] * 4)  # let the springs settle
        p0 = p.state.pos_ned_m
        run(p, 2.0, [0.0] * 4)
        assert np.linalg.norm(p.state.pos_ned_m - p0) < 1e-3
        assert p.legs_in_contact() == (True, True, True, True)


def test_sliding_above_friction_angle_accelerates_at_closed_form():
    theta, mu = math.radians(35.0), 0.5
    p = make(nominal=NO_DRAG, slope_pitch_deg=35.0, friction_mu=mu, start="slope", patch_down_offset_m=-1.5)
    run(p, 0.3, [0.0] * 4)
    v0 = p.state.vel_ned_m_s
    run(p, 0.3, [0.0] * 4)
    v1 = p.state.vel_ned_m_s
    # steady kinetic sliding: a = g (sin - mu cos) along the fall line (south-down for a pitch slope)
    a = (v1 - v0) / 0.3
    a_expected = G * (math.sin(theta) - mu * math.cos(theta))
    fall_line = np.array([-math.cos(theta), 0.0, math.sin(theta)])
    assert_allclose(a, a_expected * fall_line, rtol=1e-3, atol=1e-6)
    assert p.legs_in_contact() == (True, True, True, True)
    assert not p.landing_result()["tipped"]


def _level_lateral_touchdown(cut_thrust_at_contact: bool) -> Plant:
    """Level vehicle, 2 m/s towards the uphill side of a 25 deg roll slope, uphill foot 1 cm above it."""
    p = make(slope_roll_deg=25.0)
    uphill_foot_surface = p.surface_height_below(0.0, -0.2)  # foot 3 (left) is uphill (west)
    p.reset_state(pos_ned_m=(0.0, 0.0, uphill_foot_surface - 0.12 - 0.01), vel_ned_m_s=(0.0, -2.0, 0.3),
                  q_wxyz=(1.0, 0.0, 0.0, 0.0))
    cmd = p.hover_motor_cmd()
    for _ in range(1500):
        if cut_thrust_at_contact and any(p.legs_in_contact()):
            cmd = 0.0
        p.step(0.001, [cmd] * 4)
    return p


def test_fast_one_leg_touchdown_with_thrust_on_tips_over():
    p = _level_lateral_touchdown(cut_thrust_at_contact=False)
    res = p.landing_result()
    assert res["first_leg"] == 3
    assert_allclose(res["attitude_error_rad"], math.radians(25.0), atol=1e-3)
    assert res["tipped"] and not res["landed_ok"]


def test_same_touchdown_with_thrust_cut_stays_upright():
    # the wide gear (tip-over angle atan(0.2/0.12) = 59 deg) keeps the vehicle on its feet
    p = _level_lateral_touchdown(cut_thrust_at_contact=True)
    res = p.landing_result()
    assert not res["tipped"]
    assert p.legs_in_contact() == (True, True, True, True)
    # level touchdown on the slope: pitch error 0, roll error -25 deg, legs spread 2 * 0.2 * tan 25
    assert_allclose(res["roll_error_rad"], -math.radians(25.0), atol=1e-3)
    assert_allclose(res["pitch_error_rad"], 0.0, atol=1e-9)
    assert_allclose(res["leg_spread_m"], 0.4 * math.tan(math.radians(25.0)) * math.cos(math.radians(25.0)),
                    rtol=1e-2)
    assert not res["landed_ok"]


def test_gentle_aligned_touchdown_on_10deg_slope_lands_ok():
    p = make(slope_pitch_deg=10.0)
    res = p.landing_result()
    assert LANDING_KEYS <= res.keys()
    assert res["landed_ok"] is False and res["first_leg"] is None and not res["tipped"]
    assert all(math.isnan(res[k]) for k in ("touchdown_time_s", "attitude_error_rad", "slid_m"))
    pos, q = p.rest_pose(0.0, 0.0)
    n = np.array(p.world.plane_normal_ned)
    p.reset_state(pos_ned_m=pos + 0.01 * n, vel_ned_m_s=-0.2 * n, q_wxyz=q, omega_frd_rad_s=(0, 0, 0))
    cmd = p.hover_motor_cmd()
    for _ in range(2000):
        if any(p.legs_in_contact()):
            cmd = 0.0  # cut thrust at touchdown
        p.step(0.001, [cmd] * 4)
    res = p.landing_result()
    assert res["landed_ok"] and res["settled"] and not res["tipped"]
    assert 0.03 < res["touchdown_time_s"] < 0.08  # ~1 cm at ~0.2 m/s
    assert res["attitude_error_rad"] < 1e-6 and res["leg_spread_m"] < 1e-6
    assert 0.1 < res["normal_speed_mps"] < 0.25
    assert res["slid_m"] < 0.005 and res["landing_point_error_m"] < 0.01


# ----- world & sensors --------------------------------------------------------------------------------
def test_slope_definition_normal_equals_minus_body_z_of_slope_attitude():
    p = make(slope_roll_deg=12.0, slope_pitch_deg=-20.0)
    r = Rotation.from_euler("ZYX", [0.0, math.radians(-20.0), math.radians(12.0)]).as_matrix()
    assert_allclose(p.world.surface_normal(0.3, -0.4), -r[:, 2], atol=1e-14)
    assert_allclose(p.surface_height_below(0.0, 0.0), -0.5, atol=1e-15)
    assert p.surface_height_below(10.0, 0.0) == 0.0  # off the patch: flat ground
    q = p.world.aligned_q_wxyz(0.0)
    assert_allclose(Rotation.from_quat([*q[1:], q[0]]).as_matrix(), r, atol=1e-14)


def test_rangefinder_matches_ray_plane_geometry_on_slope():
    p = make(slope_roll_deg=15.0, slope_pitch_deg=10.0)
    roll, pitch, yaw = 0.1, -0.05, 0.3
    q = quat_from_euler(roll, pitch, yaw)
    pos = np.array([0.2, -0.1, -1.3])
    p.reset_state(pos_ned_m=pos, q_wxyz=q)
    frame = p.sense()
    r = Rotation.from_euler("ZYX", [yaw, pitch, roll]).as_matrix()  # independent of sitl.dynamics
    assert_allclose(frame.q_wxyz, np.roll(Rotation.from_matrix(r).as_quat(), 1), atol=1e-12)
    origin = pos + r @ np.array(paper_vehicle().rangefinder_pos_frd_m)
    d = r[:, 2]
    n = p.world.plane_normal_ned
    expected = np.dot(n, np.array([0.0, 0.0, -0.5]) - origin) / np.dot(n, d)
    assert_allclose(frame.range_m, expected, rtol=1e-12)
    p.reset_state(pos_ned_m=(0.0, 0.0, -9.0))
    assert math.isnan(p.sense().range_m)  # beyond 8 m


def test_sensor_noise_latency_and_determinism():
    p = make(sensor_latency_s=0.02, start_height_m=3.0)
    p.reset_state(vel_ned_m_s=(1.0, 0.0, 0.0))
    truth = {}
    for _ in range(100):
        p.step(0.001, [p.hover_motor_cmd()] * 4)
        truth[round(p.t_s * 1000)] = p.state.pos_ned_m
    f = p.sense()
    assert_allclose(f.t_s, p.t_s - 0.02, atol=1e-9)
    assert_allclose(f.pos_ned_m, truth[80], atol=1e-12)

    def noisy_frames(seed):
        q = Plant(PlantConfig(), np.random.default_rng(seed))
        out = []
        for _ in range(50):
            q.step(0.001, [0.55] * 4)
            out.append(q.sense().pos_ned_m)
        return np.array(out)

    a, b = noisy_frames(7), noisy_frames(7)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, noisy_frames(8))


_W_MID = math.sqrt((280.0 ** 2 + 320.0 ** 2) / 2)  # keeps the yaw sum w1^2 + w3^2 - w2^2 - w4^2 at zero


@pytest.mark.parametrize("speeds, axis, torque", [
    ((_W_MID, 280.0, _W_MID, 320.0), 0, 0.28 * 4.109e-5 * (320.0 ** 2 - 280.0 ** 2)),  # roll = l (T4 - T2)
    ((320.0, _W_MID, 280.0, _W_MID), 1, 0.28 * 4.109e-5 * (320.0 ** 2 - 280.0 ** 2)),  # pitch = l (T1 - T3)
    # yaw = d (w1^2 + w3^2 - w2^2 - w4^2), positive = nose right (FRD)
    ((320.0, 280.0, 320.0, 280.0), 2, 6.0327e-7 * 2 * (320.0 ** 2 - 280.0 ** 2)),
])
def test_rotor_torques_follow_paper_eq2_in_frd(speeds, axis, torque):
    p = make(nominal=NO_DRAG, start_height_m=20.0)
    p.reset_state(motor_speed_rad_s=speeds)
    w_max = paper_vehicle().rotor_speed_max_rad_s
    h = 0.001
    p.step(h, [(w / w_max) ** 2 for w in speeds])  # command = current speed: no motor transient
    expected = np.zeros(3)
    expected[axis] = torque / paper_vehicle().inertia_kg_m2[axis] * h
    assert_allclose(p.state.omega_frd_rad_s, expected, rtol=1e-9, atol=1e-15)


def test_com_offset_of_mismatch_rolls_right_with_equal_thrust():
    true = mismatch_paper(paper_vehicle())
    p = Plant(PlantConfig(true=true, ground_effect=False, **QUIET), np.random.default_rng(0))
    h = 0.001
    p.step(h, [p.hover_motor_cmd()] * 4)
    # equal thrusts m g through a point 5 mm left of the CoM: tau_x = +0.005 m g
    assert_allclose(p.state.omega_frd_rad_s, (0.005 * true.mass_kg * G / true.inertia_kg_m2[0] * h, 0, 0),
                    rtol=1e-9, atol=1e-15)
    assert_allclose(p.state.vel_ned_m_s, 0.0, atol=1e-12)  # the true hover command balances gravity


def test_ground_start_rests_then_takes_off_and_touchdown_is_recorded():
    p = make(start="ground", slope_pitch_deg=10.0)
    s = p.state
    assert_allclose(s.pos_ned_m[:2], (3.0, 0.0), atol=1e-12)
    assert_allclose(s.motor_speed_rad_s, 0.0)
    assert p.legs_in_contact() == (True, True, True, True)
    run(p, 0.5, [0.0] * 4)
    assert_allclose(p.state.vel_ned_m_s, 0.0, atol=1e-9)
    assert math.isnan(p.landing_result()["touchdown_time_s"])  # resting from the start is no touchdown
    run(p, 0.3, [0.8] * 4)
    assert p.legs_in_contact() == (False,) * 4 and p.state.pos_ned_m[2] < -0.2
    run(p, 1.5, [0.45] * 4)  # sink back onto the flat ground
    res = p.landing_result()
    assert res["touchdown_time_s"] > 0.8 and res["first_leg"] is not None
    assert_allclose(res["attitude_error_rad"], 0.0, atol=1e-9)  # level on level ground
    assert not res["on_patch"] and not res["landed_ok"]  # the ground is not the landing patch
