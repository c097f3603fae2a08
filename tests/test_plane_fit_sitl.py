"""Issue 18 foundations end to end: the SITL's N rangefinders (DISTANCE_SENSOR ids 0..3) with
faults, ATTITUDE_QUATERNION and LOCAL_POSITION_NED as real MAVLink bytes in lockstep, fed to
companion.estimation.plane_fit; the normal error vs the SITL's true plane.

The vehicle hovers (the SITL's hover start, AUTO_LOITER) 1 m above the landing point and drifts
as its position loop lets it; the three extra rangefinders are tilted 20 deg outwards at 120 deg
apart so that the footprint is sampled without flying a survey (that is the next step, issue 18).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as M

from companion.estimation.plane_fit import (PlaneFitConfig, RangeRays, fit_plane, normal_angle_error_rad,
                                            sensor_direction_frd)
from sitl.plant import PlantConfig
from sitl.sensors import RangeFaults, RangefinderMount
from sitl.sim import SimConfig, Simulation
from sitl.vehicle import paper_vehicle

_TILT = math.radians(20.0)
EXTRAS = tuple(RangefinderMount((0.1 * math.cos(a), 0.1 * math.sin(a), 0.05),
                                (math.sin(_TILT) * math.cos(a), math.sin(_TILT) * math.sin(a), math.cos(_TILT)),
                                sensor_id=i + 1)
               for i, a in enumerate(np.radians([0.0, 120.0, 240.0])))
FAULTS = RangeFaults(dropout_prob=0.03, out_of_range_prob=0.01, outlier_prob=0.01)


def collect(pc: PlantConfig, seconds: float, seed: int) -> tuple[RangeRays, Simulation, dict]:
    sim = Simulation(SimConfig(plant=pc, seed=seed))
    mav = M.MAVLink(None, srcSystem=245, srcComponent=190)
    mav.robust_parsing = True
    att: dict[int, tuple] = {}
    pos: dict[int, tuple] = {}
    ds: list = []

    def rx(frame: bytes) -> None:
        for m in mav.parse_buffer(frame) or ():
            t = m.get_type()
            if t == "ATTITUDE_QUATERNION":
                att[m.time_boot_ms] = (m.q1, m.q2, m.q3, m.q4)
            elif t == "LOCAL_POSITION_NED":
                pos[m.time_boot_ms] = (m.x, m.y, m.z)
            elif t == "DISTANCE_SENSOR":
                ds.append(m)

    sim.set_receiver(rx)
    for mid, hz in ((M.MAVLINK_MSG_ID_DISTANCE_SENSOR, 50.0), (M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, 250.0),
                    (M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 250.0)):
        sim.write(M.MAVLink_command_long_message(1, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0, mid, 1e6 / hz,
                                                 0, 0, 0, 0, 0).pack(mav))
        mav.seq = (mav.seq + 1) & 0xFF
    sim.run_until(sim.t_s + 0.5)  # streams settle; the sensors' samples from now on
    ds.clear()
    sim.run_until(sim.t_s + seconds)
    veh = pc.nominal
    mounts = {0: tuple(float(v) for v in veh.rangefinder_pos_frd_m),
              **{m.sensor_id: m.pos_frd_m for m in pc.extra_rangefinders}}
    ta, tp = np.array(sorted(att)), np.array(sorted(pos))
    rows = []
    for m in ds:
        ia = ta[np.argmin(np.abs(ta - m.time_boot_ms))]
        ip = tp[np.argmin(np.abs(tp - m.time_boot_ms))]
        r = m.current_distance / 100.0 if m.signal_quality > 0 else math.nan
        rows.append((pos[ip], att[ia], mounts[m.id], sensor_direction_frd(m.orientation, m.quaternion), r))
    ids = {m.id for m in ds}
    rays = RangeRays(*(np.array([row[i] for row in rows], dtype=float) for i in range(5)))
    return rays, sim, {"ids": ids, "n": len(ds)}


def _fit(rays: RangeRays, sim: Simulation):
    w = sim.plant.world
    # centimetre DISTANCE_SENSOR resolution: +-5 mm quantisation on top of the noise
    cfg = PlaneFitConfig(landing_point_ne_m=w.landing_point_ne_m, range_min_m=0.05, range_max_m=8.0)
    return fit_plane(rays, cfg, np.random.default_rng(0))


@pytest.mark.slow
def test_sitl_rangefinders_fit_the_true_plane():
    errs = []
    for seed, (roll, pitch) in enumerate(((10.0, 0.0), (0.0, -15.0), (12.0, 12.0), (0.0, 0.0))):
        pc = PlantConfig(nominal=paper_vehicle(), slope_roll_deg=roll, slope_pitch_deg=pitch,
                         extra_rangefinders=EXTRAS, range_faults=FAULTS)
        rays, sim, info = collect(pc, 8.0, seed)
        assert info["ids"] == {0, 1, 2, 3}
        fit = _fit(rays, sim)
        assert fit.planar, fit.reason
        e = normal_angle_error_rad(fit.normal_ned, sim.plant.world.plane_normal_ned)
        errs.append(e)
        print(f"SITL slope roll {roll} pitch {pitch}: normal error {e * 1e3:.2f} mrad, predicted std "
              f"{fit.normal_std_rad * 1e3:.2f} mrad, rms {fit.residual_rms_m * 1e3:.1f} mm, inliers "
              f"{fit.inlier_fraction:.3f} of {fit.n_valid} valid / {info['n']} DISTANCE_SENSOR")
        assert e < 4.0 * fit.normal_std_rad + 1e-3
    assert max(errs) < 0.01


@pytest.mark.slow
@pytest.mark.parametrize("relief", [
    dict(relief_kind="step", relief_height_m=0.08, relief_offset_m=0.15, relief_azimuth_deg=0.0),
    dict(relief_kind="ridge", relief_height_m=0.05, relief_width_m=0.3),
    dict(relief_kind="bump", relief_height_m=0.05, relief_width_m=0.3),
], ids=["step", "ridge", "bump"])
def test_sitl_non_planar_under_the_footprint_is_refused(relief):
    """Measured (seed 11, 6 s): footprint inlier fraction 0.73 (step), 0.65 (ridge), 0.05 (bump)."""
    pc = PlantConfig(nominal=paper_vehicle(), slope_roll_deg=5.0, extra_rangefinders=EXTRAS,
                     range_faults=FAULTS, **relief)
    rays, sim, _info = collect(pc, 6.0, 11)
    fit = _fit(rays, sim)
    print(f"SITL {relief['relief_kind']}: planar {fit.planar} ({fit.reason}), inliers "
          f"{fit.inlier_fraction:.3f}, footprint {fit.footprint_inlier_fraction:.3f}")
    assert not fit.planar and fit.reason == "not planar under the footprint"
