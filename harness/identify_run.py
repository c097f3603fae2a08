"""``companion identify`` against the in-process SITL in lockstep (real MAVLink bytes, simulated time).

The same :class:`~companion.identify.procedure.IdentifyMission` the CLI flies over UDP or serial,
driven by :class:`harness.lockstep.LockstepRun`'s stepping loop; the simulation is built by the
caller (any true vehicle, latency, start state), so tests can compare what identify finds with
the vehicle's truth (:mod:`harness.identify_truth`).
"""

from __future__ import annotations

import asyncio
import time
from dataclasses import dataclass
from typing import Any

from companion.config import AppConfig
from companion.identify.procedure import FlightData, IdentifyMission, identify_preflight
from companion.identify.run import identify_config
from companion.mission import MissionResult
from companion.recording.base import Recorder
from harness.lockstep import DemoOptions, LockstepRun


@dataclass
class IdentifyRun:
    """Outcome of one lockstep identification: the mission's result, what it recorded, the
    simulation (its truth), simulated and wall time (s)."""

    mission: MissionResult
    data: FlightData
    sim: Any
    sim_s: float
    wall_s: float
    truth_rest_height_m: float | None = None


async def run_identify_lockstep(cfg: AppConfig, sim: Any, *, takeover: bool = True,
                                recorder: Recorder | None = None, max_sim_s: float = 120.0) -> IdentifyRun:
    """Fly ``companion identify`` against ``sim`` (a :class:`sitl.sim.Simulation`) in lockstep."""
    cfg = identify_config(cfg)
    opts = DemoOptions(start="hover" if takeover else "ground", max_sim_s=max_sim_s)
    run = LockstepRun(cfg, opts, recorder, sim=sim)
    mission = IdentifyMission(run.cfg, run.link, run.clock, recorder=recorder)
    mission.preflight_hook = identify_preflight
    run.mission = mission
    truth: dict[str, float] = {}

    def at_ground_block(r: LockstepRun) -> None:
        # the CoM height above the ground while identify measures the rangefinder at rest
        if mission.state == "ground" and "h" not in truth:
            p = r.sim.plant.state.pos_ned_m
            truth["h"] = float(r.sim.plant.surface_height_below(float(p[0]), float(p[1])) - p[2])
    if not takeover:
        run.on_step = at_ground_block
    wall0 = time.perf_counter()
    task = asyncio.create_task(mission.run(takeover=takeover), name="identify")
    mres = await run.drive(task)
    await run.link.close()
    return IdentifyRun(mres, mission.data, run.sim, run.sim_ns * 1e-9, time.perf_counter() - wall0,
                       truth.get("h"))
