"""Issue 16, landing after ``companion identify`` on an example vehicle file (lockstep SITL).

The nominal vehicle file is identified from the ground, then lands on a 10° slope with the paper's
mismatch of that vehicle as its true plant (beyond what identify saw) using identify's
``vehicle.toml``: it must meet the issue's targets (attitude error at touchdown <= 3 mrad, landing
point <= 2 cm, normal speed <= 0.3 m/s) on every seed. The other example vehicles miss them for
reasons identify cannot fix (README, "Landing after identify on the example vehicles"); measured
with ``python benchmarks/bench_identify.py --vehicle NAME --seeds 10``. The drag fit is checked on
synthetic data here (fast) and on PX4 SIH's 1 1/s in the benchmark.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.identify.analyse import Signals, drag_fit
from harness.identify_vehicles import TARGETS, hand_written_config, identify_vehicle, land, landing_table_row


def _synthetic(c: float, seed: int = 0) -> tuple[Signals, dict[str, tuple[float, float]]]:
    """A vehicle swaying at constant yaw 30 deg: body velocity from a sum of sines, accelerometer
    x/y = -c v_body + bias + noise, velocity + 0.02 m/s white noise (the SITL's)."""
    rng = np.random.default_rng(seed)
    t_imu = np.arange(0.0, 20.0, 0.004)
    t_pos = np.arange(0.0, 20.0, 0.01)
    yaw = math.radians(30.0)

    def vb(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return 0.2 * np.sin(1.3 * t) + 0.1 * np.sin(0.4 * t), 0.15 * np.sin(0.9 * t + 1.0)
    bx, by = vb(t_imu)
    imu = np.zeros((t_imu.size, 8))
    imu[:, 0] = imu[:, 1] = t_imu
    imu[:, 2] = -c * bx + 0.03 + rng.normal(0, 0.05, t_imu.size)
    imu[:, 3] = -c * by - 0.02 + rng.normal(0, 0.05, t_imu.size)
    imu[:, 4] = -9.8
    px, py = vb(t_pos)
    pos = np.zeros((t_pos.size, 8))
    pos[:, 0] = pos[:, 1] = t_pos
    pos[:, 5] = math.cos(yaw) * px - math.sin(yaw) * py + rng.normal(0, 0.02, t_pos.size)
    pos[:, 6] = math.sin(yaw) * px + math.cos(yaw) * py + rng.normal(0, 0.02, t_pos.size)
    att = np.zeros((t_pos.size, 8))
    att[:, 0] = att[:, 1] = t_pos
    att[:, 4] = yaw
    sig = Signals(sp=np.zeros((0, 5)), att=att, imu=imu, pos=pos, rng=np.zeros((0, 4)), offsets_s={})
    return sig, {"offboard": (0.0, 20.0)}


@pytest.mark.parametrize("c", [0.19, 1.0])
def test_drag_fit_recovers_the_drag_despite_velocity_noise(c):
    sig, blocks = _synthetic(c)
    fit = drag_fit(sig, blocks)
    assert fit is not None
    value, std, speed = fit
    assert value == pytest.approx(c, rel=0.1) and 0.0 < std < 0.1 * c + 0.02 and speed > 0.05


def test_drag_fit_needs_an_offboard_block():
    sig, _ = _synthetic(0.5)
    assert drag_fit(sig, {}) is None


@pytest.mark.slow
def test_nominal_vehicle_file_identify_then_land_with_paper_mismatch_meets_the_targets(tmp_path):
    """~50 s (61 s with the machine loaded): identify (lockstep, from the ground) + 3 landings."""
    idn = identify_vehicle("nominal", tmp_path / "vehicle.toml")
    assert idn.out is not None, idn.message
    # identify writes the drag only when its fit is tight: the nominal vehicle's doublets move it
    # too little for that, so the configured 0.19 1/s (its truth, 0.3 N s/m / 1.6 kg) stays
    cfg = hand_written_config(idn.vf, idn.out)
    assert cfg.controller.vehicle.hover_thrust_norm == pytest.approx(idn.vf.vehicle.hover_thrust_norm, rel=0.01)
    row = landing_table_row([land(cfg, idn.vf, s) for s in range(3)])
    assert row["landed_ok"] == 3
    for k, lim in TARGETS.items():
        assert row[k + "_max"] <= lim, (k, row)
    assert row["meets_targets"]
