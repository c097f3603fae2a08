"""Extra rangefinders (mount, direction, DISTANCE_SENSOR id / orientation) and rangefinder faults."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as M

from sitl.cli import parse_rangefinder
from sitl.dynamics import rotmat_from_quat
from sitl.plant import Plant, PlantConfig
from sitl.sensors import RangeFaults, RangefinderMount, apply_range_faults
from sitl.sim import SimConfig, Simulation

QUIET = dict(disturbances=False, sensor_noise=False)
TILTED = RangefinderMount((0.1, -0.05, 0.05), (math.sin(0.3), 0.0, math.cos(0.3)), sensor_id=3)


def test_mount_validation_orientation_and_quaternion():
    assert RangefinderMount((0, 0, 0)).orientation == M.MAV_SENSOR_ROTATION_PITCH_270
    assert TILTED.orientation == M.MAV_SENSOR_ROTATION_CUSTOM
    w, x, y, z = TILTED.quaternion_wxyz
    r = np.array(rotmat_from_quat(w, x, y, z)).reshape(3, 3)
    assert np.allclose(r[:, 0], TILTED.dir_frd, atol=1e-12)  # body +x rotated onto the look direction
    assert RangefinderMount((0, 0, 0), (0, 0, 2.0)).dir_frd == (0.0, 0.0, 1.0)
    with pytest.raises(ValueError, match="sensor_id"):
        RangefinderMount((0, 0, 0), sensor_id=0)
    with pytest.raises(ValueError, match="dir_frd"):
        RangefinderMount((0, 0, 0), (0, 0, 0))
    with pytest.raises(ValueError, match="unique"):
        Plant(PlantConfig(extra_rangefinders=(TILTED, TILTED)), np.random.default_rng(0))
    assert parse_rangefinder("3:0.1,-0.05,0.05:0.2955,0,0.9553").sensor_id == 3
    with pytest.raises(ValueError, match="--rangefinder"):
        parse_rangefinder("3:0.1,0")


def test_extra_rangefinder_geometry_on_a_slope():
    p = Plant(PlantConfig(**QUIET, slope_roll_deg=10.0, slope_pitch_deg=-6.0, extra_rangefinders=(TILTED,)),
              np.random.default_rng(0))
    p.reset_state(q_wxyz=(math.cos(0.05), 0.0, math.sin(0.05), 0.0))
    p.sense()
    (id0, r0), (id3, r3) = p.last_ranges
    assert id0 == 0 and id3 == 3 and r0 == p.sense().range_m
    st = p.state
    r = np.array(rotmat_from_quat(*st.q_wxyz)).reshape(3, 3)
    origin = st.pos_ned_m + r @ np.array(TILTED.pos_frd_m)
    d = r @ np.array(TILTED.dir_frd)
    hit = origin + r3 * d
    assert hit[2] == pytest.approx(p.world.plane_down(hit[0], hit[1]), abs=1e-9)


def test_default_plant_and_stream_are_unchanged():
    """No extras, no faults: no last_ranges and one DISTANCE_SENSOR (id 0) per stream slot."""
    p = Plant(PlantConfig(), np.random.default_rng(0))
    p.sense()
    assert p.last_ranges == ()
    sim = Simulation(SimConfig(plant=PlantConfig(**QUIET, extra_rangefinders=(TILTED,))))
    sim0 = Simulation(SimConfig(plant=PlantConfig(**QUIET)))
    seen: dict[str, list] = {"extra": [], "plain": []}
    for key, s in (("extra", sim), ("plain", sim0)):
        mav = M.MAVLink(None)
        mav.robust_parsing = True
        s.set_receiver(lambda b, mav=mav, key=key: seen[key].extend(
            m for m in mav.parse_buffer(b) or () if m.get_type() == "DISTANCE_SENSOR"))
        s.run_until(1.0)
    assert {m.id for m in seen["plain"]} == {0}
    ids = [m.id for m in seen["extra"]]
    assert ids.count(0) == ids.count(3) == len(seen["plain"]) and set(ids) == {0, 3}
    m3 = next(m for m in seen["extra"] if m.id == 3)
    assert m3.orientation == M.MAV_SENSOR_ROTATION_CUSTOM and m3.signal_quality == 100
    assert np.allclose(m3.quaternion, TILTED.quaternion_wxyz, atol=1e-6)


def test_fault_rates_and_values():
    f = RangeFaults(dropout_prob=0.1, out_of_range_prob=0.05, outlier_prob=0.02)
    rng = np.random.default_rng(1)
    out = np.array([apply_range_faults(1.0, f, tuple(rng.random(2)), 0.05, 8.0) for _ in range(20000)])
    assert np.mean(np.isnan(out)) == pytest.approx(0.1, abs=0.01)
    assert np.mean(out == 8.0) == pytest.approx(0.05, abs=0.006)
    short = (out >= 0.05) & (out < 1.0)
    assert np.mean(short) == pytest.approx(0.02, abs=0.004)
    assert np.mean(out == 1.0) == pytest.approx(0.83, abs=0.01)
    with pytest.raises(ValueError, match="outlier_prob"):
        RangeFaults(outlier_prob=1.5)


def test_faults_in_the_plant_hit_every_sensor_and_are_deterministic():
    cfg = PlantConfig(**QUIET, extra_rangefinders=(TILTED,), range_faults=RangeFaults(dropout_prob=0.5))

    def readings(seed):
        p = Plant(cfg, np.random.default_rng(seed))
        out = []
        for _ in range(400):
            p.step(0.004, [p.hover_motor_cmd()] * 4)
            p.sense()
            out.append([v for _sid, v in p.last_ranges])
        return np.array(out)

    a = readings(4)
    assert np.array_equal(a, readings(4), equal_nan=True)
    frac = np.mean(np.isnan(a), axis=0)
    assert np.all(np.abs(frac - 0.5) < 0.08)
