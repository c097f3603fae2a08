"""Vehicle files (sitl.vehicle_file), the 'x' rotor layout, and the shipped examples.

Signs are checked against PX4's quadrotor X: ROMFS airframe 4001 / SIH's 10040 put rotor 0 at
``CA_ROTOR0_PX/PY = (1, 1)``, 1 at (-1, -1), 2 at (1, -1), 3 at (-1, 1) with ``CA_ROTOR2_KM`` and
``CA_ROTOR3_KM = -0.05`` (rotors 0 and 1 counter-clockwise), and SIH's ``generate_force_and_torques``
computes ``Mx = L T (-u0 + u1 + u2 - u3)``, ``My = L T (u0 - u1 + u2 - u3)``, ``Mz = Q (u0 + u1 - u2 - u3)``.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from sitl.params import PARAM_DEFS
from sitl.plant import Plant, PlantConfig
from sitl.px4_modes import Mode
from sitl.rate_control import Allocator
from sitl.sim import SimConfig, Simulation
from sitl.vehicle import VehicleParams, paper_vehicle, px4_torque_acc_per_unit
from sitl.vehicle_file import example_names, load_vehicle, load_vehicle_file, parse_vehicle_toml, resolve_vehicle

EXAMPLES = ("nominal", "sih_quadx", "heavy_3kg", "racer")
NOMINAL_TEXT = resolve_vehicle("nominal").read_text()


def _edit(old: str, new: str) -> str:
    assert old in NOMINAL_TEXT
    return NOMINAL_TEXT.replace(old, new, 1)


# ------------------------------------------------------------------------------------ loader
def test_examples_are_shipped_and_reachable_by_name():
    assert set(EXAMPLES) <= set(example_names())
    for name in EXAMPLES:
        vf = load_vehicle(name)
        assert vf.name == name and resolve_vehicle(name).is_file()
        assert load_vehicle(str(resolve_vehicle(name))) == vf   # by path: the same file


def test_nominal_file_is_the_paper_vehicle_and_sets_only_default_parameters():
    vf = load_vehicle("nominal")
    assert vf.vehicle == paper_vehicle()
    defaults = {d.name: d.default for d in PARAM_DEFS}
    assert vf.px4_params and all(defaults[k] == v for k, v in vf.px4_params.items())
    assert "MPC_THR_HOVER" not in vf.px4_params   # the SITL default / the params file decide, as without it


@pytest.mark.parametrize("old, new, key", [
    ("mass_kg = 1.6 ", "mass_kg = -1.6 ", "body.mass_kg"),
    ("mass_kg = 1.6 ", "mass_kg = \"heavy\" ", "body.mass_kg"),
    ("mass_kg = 1.6 ", "mas_kg = 1.6 ", "body.mas_kg"),                       # unknown key
    ("inertia_kg_m2 = [0.0387, 0.0351, 0.0563]", "inertia_kg_m2 = [0.0387, 0.0351, 0.0800]",
     "body.inertia_kg_m2"),                                                    # Iz > Ix + Iy
    ("inertia_kg_m2 = [0.0387, 0.0351, 0.0563]", "inertia_kg_m2 = [0.0387, 0.0351]", "body.inertia_kg_m2"),
    ("com_offset_frd_m = [0.0, 0.0, 0.0]", "com_offset_frd_m = [0.2, 0.0, 0.0]", "body.com_offset_frd_m"),
    ('layout = "+"', 'layout = "h"', "rotors.layout"),
    ("rotor_radius_m = 0.12 ", "rotor_radius_m = 0.25 ", "rotors.rotor_radius_m"),  # propellers overlap
    ("motor_tau_s = 0.025 ", "motor_tau_s = 2.5 ", "rotors.motor_tau_s"),
    ("motor_tau_s = 0.025 ", "", "rotors.motor_tau_s"),                           # missing
    ("rotor_speed_min_rad_s = 0.0 ", "rotor_speed_min_rad_s = 500.0 ", "rotors.rotor_speed_min_rad_s"),
    ("rotor_speed_max_rad_s = 417.0 ", "rotor_speed_max_rad_s = 300.0 ", "rotors.thrust_coeff"),  # cannot hover
    ("[0.2, 0.0, 0.12], [0.0, 0.2, 0.12]", "[0.2, 0.0, -0.12], [0.0, 0.2, 0.12]", "gear.feet_frd_m[0]"),
    ("[0.2, 0.0, 0.12], [0.0, 0.2, 0.12], ", "", "gear.feet_frd_m"),              # 2 feet
    ("pos_frd_m = [0.0, 0.0, 0.05]", "pos_frd_m = [0.0, 0.05]", "rangefinder.pos_frd_m"),
    ("MC_ROLLRATE_P = 0.15 ", "MC_ROLLRATE_Q = 0.15 ", "px4.MC_ROLLRATE_Q"),    # unknown parameter
    ("IMU_GYRO_RATEMAX = 400 ", "IMU_GYRO_RATEMAX = 400.5 ", "px4.IMU_GYRO_RATEMAX"),  # INT32
    ('name = "nominal"', 'name = "nominal"\nwheels = 4', "wheels"),              # unknown top-level key
    ("[rangefinder]\npos_frd_m = [0.0, 0.0, 0.05]", "", "rangefinder"),            # missing table
])
def test_bad_vehicle_files_name_the_key(old, new, key):
    with pytest.raises(ValueError) as exc:
        parse_vehicle_toml(_edit(old, new), "test.toml")
    assert f" {key}: " in str(exc.value) and "test.toml" in str(exc.value)


def test_unreadable_and_unknown_vehicles(tmp_path: Path):
    with pytest.raises(ValueError, match="not found"):
        load_vehicle_file(tmp_path / "none.toml")
    with pytest.raises(ValueError, match="shipped example"):
        resolve_vehicle("no_such_vehicle")
    bad = tmp_path / "bad.toml"
    bad.write_text("mass_kg = [")
    with pytest.raises(ValueError, match="bad.toml"):
        load_vehicle_file(bad)
    named = tmp_path / "mine.toml"
    named.write_text(NOMINAL_TEXT.replace('name = "nominal"\n', ""))
    assert load_vehicle(str(named)).name == "mine"   # the stem when the file has no name


@pytest.mark.parametrize("name", EXAMPLES)
def test_examples_are_physically_consistent(name):
    vf = load_vehicle(name)
    v = vf.vehicle
    assert 0.3 <= v.hover_thrust_norm <= 0.7
    if "MPC_THR_HOVER" in vf.px4_params:
        assert vf.px4_params["MPC_THR_HOVER"] == pytest.approx(v.hover_thrust_norm, abs=0.01)
    if name != "nominal":   # the nominal keeps the SITL's Iris-like defaults (120 / 30)
        acc = px4_torque_acc_per_unit(v)
        assert vf.px4_params["SIM_TQ_ACC_RP"] == pytest.approx(acc[0], rel=1e-3)
        assert vf.px4_params["SIM_TQ_ACC_Y"] == pytest.approx(acc[2], rel=1e-3)


# ------------------------------------------------------------------------------------ 'x' layout
def test_x_layout_is_px4_quad_x_and_sih_signs():
    vf = load_vehicle("sih_quadx")
    v = vf.vehicle
    pos = np.array(v.rotor_pos_frd_m)
    assert np.allclose(np.sign(pos[:, :2]), [[1, 1], [-1, -1], [1, -1], [-1, 1]])     # CA_ROTORn_PX/PY
    assert np.allclose(np.hypot(pos[:, 0], pos[:, 1]), v.arm_length_m)
    assert v.rotor_yaw_sign == (1.0, 1.0, -1.0, -1.0)                                 # sign of CA_ROTORn_KM
    lever, t_max, q_max = 0.2, 5.0, 0.1                                               # SIH_L_ROLL, _T_MAX, _Q_MAX
    sih = np.array([[-1, 1, 1, -1], [1, -1, 1, -1], [1, 1, -1, -1]]) * np.array([[lever * t_max],
                                                                                 [lever * t_max], [q_max]])
    assert np.allclose(v.torque_matrix(), sih, rtol=1e-6)
    plus = paper_vehicle()
    assert plus.rotor_yaw_sign == (1.0, -1.0, 1.0, -1.0)
    assert np.allclose(plus.torque_matrix()[0], [0, -0.28 * plus.max_rotor_thrust_n, 0,
                                                 0.28 * plus.max_rotor_thrust_n])  # tau_x = l (T4 - T2)


@pytest.mark.parametrize("name", EXAMPLES)
def test_positive_torque_commands_accelerate_positive_rates_and_hover_is_trimmed(name):
    vf = load_vehicle(name)
    v = vf.vehicle
    acc = (vf.px4_params["SIM_TQ_ACC_RP"],) * 2 + (vf.px4_params["SIM_TQ_ACC_Y"],)
    alloc = Allocator(v, acc)
    hover = v.hover_thrust_norm
    assert alloc.allocate(0.0, 0.0, 0.0, hover) == pytest.approx([hover] * 4)          # trimmed
    for axis in range(3):
        u = [0.0, 0.0, 0.0]
        u[axis] = 0.05
        motors = alloc.allocate(*u, hover)
        plant = Plant(PlantConfig(nominal=v, disturbances=False, sensor_noise=False, ground_effect=False,
                                  start_height_m=3.0), np.random.default_rng(0))
        plant.reset_state(motor_speed_rad_s=[v.rotor_speed_max_rad_s * math.sqrt(m) for m in motors])
        plant.step(1e-3, motors)
        w = plant.state.omega_frd_rad_s
        # one unit of torque is acc rad/s^2 on this airframe: after 1 ms, 0.05 * acc * 1e-3 rad/s
        assert w[axis] == pytest.approx(0.05 * acc[axis] * 1e-3, rel=1e-3)
        assert np.abs(np.delete(w, axis)).max() < 1e-9
        assert sum(motors) == pytest.approx(4 * hover)                                  # collective kept


@pytest.mark.parametrize("name", ["sih_quadx", "racer"])
def test_roll_rate_setpoint_rolls_right_on_x_layout(name):
    """Through the whole PX4-like path (commander OFFBOARD, rate PID, allocator, motors, plant)."""
    vf = load_vehicle(name)
    sim = Simulation(SimConfig(plant=PlantConfig(nominal=vf.vehicle, disturbances=False, sensor_noise=False,
                                                 start_height_m=3.0), param_overrides=dict(vf.px4_params)))
    c = sim.commander
    hover = vf.hover_thrust_norm
    c.on_attitude_target(sim.t_s, 128, (1, 0, 0, 0), 0.0, 0.0, 0.0, hover)
    c.request_mode(Mode.OFFBOARD)
    sp = (0.5, -0.3, 0.0)   # roll right, pitch nose down
    while sim.t_s < 0.4:
        if sim._n % 4 == 0:
            c.on_attitude_target(sim.t_s, 128, (1, 0, 0, 0), *sp, hover)
        sim.step()
    w = sim.plant.state.omega_frd_rad_s
    assert w[0] == pytest.approx(0.5, abs=0.08) and w[1] == pytest.approx(-0.3, abs=0.05)
    assert abs(w[2]) < 0.05


@pytest.mark.parametrize("name", EXAMPLES)
def test_hover_start_holds_still_on_every_example(name):
    vf = load_vehicle(name)
    sim = Simulation(SimConfig(plant=PlantConfig(nominal=vf.vehicle, start_height_m=1.0), seed=1,
                               param_overrides=dict(vf.px4_params)))
    p0 = sim.plant.state.pos_ned_m.copy()
    sim.run_until(3.0)
    st = sim.plant.state
    assert sim.commander.mode is Mode.AUTO_LOITER and sim.commander.armed
    assert np.linalg.norm(st.pos_ned_m - p0) < 0.05 and np.abs(st.omega_frd_rad_s).max() < 0.2


def test_vehicle_params_reject_an_unknown_layout():
    with pytest.raises(ValueError, match="layout"):
        VehicleParams(layout="y")
