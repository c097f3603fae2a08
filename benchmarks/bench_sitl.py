"""SITL lockstep speed: sim seconds per wall second with the full MAVLink path.

``sitl_lockstep_rtf``: :class:`sitl.sim.Simulation` stepped in lockstep, every default Onboard stream
encoded and decoded by a pymavlink parser on the companion side, and a 250 Hz SET_ATTITUDE_TARGET
stream (body rates + thrust from a small attitude/height hold on the decoded telemetry) encoded and
fed in, hovering in OFFBOARD. 10 sim seconds per run, median of 3 runs.
"""

from __future__ import annotations

import statistics
import time

from pymavlink.dialects.v20 import common as mavlink

from sitl.plant import PlantConfig
from sitl.sim import SimConfig, Simulation

GROUP = "sitl"

_SIM_S = 10.0
_SP_PERIOD_S = 0.004  # 250 Hz


class _Companion:
    """Decodes every autopilot frame; produces body-rate setpoints holding attitude and height."""

    def __init__(self, hover: float) -> None:
        self.mav = mavlink.MAVLink(None, srcSystem=245, srcComponent=190)
        self.mav.robust_parsing = True
        self.hover = hover
        self.att = (0.0, 0.0, 0.0)
        self.z = None
        self.vz = 0.0
        self.z_ref = None
        self.frames = 0

    def rx(self, frame: bytes) -> None:
        self.frames += 1
        for m in self.mav.parse_buffer(frame) or ():
            t = m.get_type()
            if t == "ATTITUDE":
                self.att = (m.roll, m.pitch, m.yaw)
            elif t == "LOCAL_POSITION_NED":
                self.z, self.vz = m.z, m.vz
                if self.z_ref is None:
                    self.z_ref = m.z

    def setpoint(self, t_ms: int) -> bytes:
        r, p, _y = self.att
        thr = self.hover
        if self.z is not None:
            thr += 0.15 * (self.z - self.z_ref) + 0.12 * self.vz
        msg = mavlink.MAVLink_set_attitude_target_message(
            t_ms, 1, 1, mavlink.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE, (1.0, 0.0, 0.0, 0.0),
            -4.0 * r, -4.0 * p, 0.0, max(0.0, min(1.0, thr)))
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) & 0xFF
        return buf

    def command(self, cmd: int, *params: float) -> bytes:
        p = list(params) + [0.0] * (7 - len(params))
        buf = mavlink.MAVLink_command_long_message(1, 1, cmd, 0, *p).pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) & 0xFF
        return buf


def run_once(sim_s: float = _SIM_S) -> tuple[float, dict]:
    sim = Simulation(SimConfig(plant=PlantConfig(start="hover", start_height_m=2.0), seed=1))
    comp = _Companion(float(sim.params["MPC_THR_HOVER"]))
    sim.set_receiver(comp.rx)
    every = max(1, int(round(_SP_PERIOD_S / sim.dt)))
    # pre-stream setpoints, then OFFBOARD (not timed)
    for i in range(300):
        if i % every == 0:
            sim.write(comp.setpoint(int(sim.t_s * 1000)))
        sim.step()
    sim.write(comp.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 6, 0))
    for i in range(20):
        sim.step()
    if sim.commander.mode.name != "OFFBOARD":
        raise RuntimeError(f"benchmark could not enter OFFBOARD (mode {sim.commander.mode.name})")
    n = int(round(sim_s / sim.dt))
    frames0 = comp.frames
    t0 = time.perf_counter()
    step, write, sp = sim.step, sim.write, comp.setpoint
    for i in range(n):
        if i % every == 0:
            write(sp(int(sim.t_s * 1000)))
        step()
    wall = time.perf_counter() - t0
    if sim.commander.mode.name != "OFFBOARD" or not sim.commander.armed:
        raise RuntimeError(f"benchmark lost OFFBOARD: {sim.commander.mode.name}")
    info = {"frames_per_sim_s": (comp.frames - frames0) / sim_s,
            "alt_error_m": abs((comp.z or 0.0) - (comp.z_ref or 0.0))}
    return sim_s / wall, info


def run() -> dict[str, float]:
    rtfs, infos = [], []
    for _ in range(3):
        rtf, info = run_once()
        rtfs.append(rtf)
        infos.append(info)
    return {"sitl_lockstep_rtf": statistics.median(rtfs),
            "sitl_frames_per_sim_s": statistics.median(i["frames_per_sim_s"] for i in infos)}


if __name__ == "__main__":
    print(run())
