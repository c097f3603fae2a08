"""Speed of the SITL plant alone (sitl.plant.Plant.step at 1 kHz), as a real-time factor.

``sitl_plant_rtf``: simulated seconds per wall second for a 5 s open-loop hover (hover command, motor
noise-free) with the paper's white-noise forces/torques, 2 m/s steady wind + 0.5 m/s gusts, sensor
noise on, 1 kHz physics, median over 5 repeats. The vehicle starts 5 m above the slope and, open
loop, drifts but never touches the surface (the free-flight path is what is measured).
``sitl_plant_contact_rtf``: the same for 2 s resting on a 20 deg slope (all contact points active).
``sitl_plant_sense_us``: median cost of one ``sense()`` call, microseconds.
"""

from __future__ import annotations

import statistics
import time

import numpy as np

from sitl.plant import Plant, PlantConfig

GROUP = "sitl_plant"
REPEATS = 5
DT_S = 0.001


def _rtf(cfg: PlantConfig, seconds: float, cmd_fn) -> float:
    out = []
    for rep in range(REPEATS):
        plant = Plant(cfg, np.random.default_rng(rep))
        cmd = cmd_fn(plant)
        n = round(seconds / DT_S)
        step = plant.step
        t0 = time.perf_counter()
        for _ in range(n):
            step(DT_S, cmd)
        out.append(seconds / (time.perf_counter() - t0))
    return statistics.median(out)


def run() -> dict[str, float]:
    hover = PlantConfig(start_height_m=5.0, wind_ned_m_s=(2.0, 0.0, 0.0), gust_std_m_s=0.5,
                        slope_roll_deg=10.0)
    rtf = _rtf(hover, 5.0, lambda p: [p.hover_motor_cmd()] * 4)
    rest = PlantConfig(slope_pitch_deg=20.0, start="slope")
    rtf_contact = _rtf(rest, 2.0, lambda p: [0.0, 0.0, 0.0, 0.0])
    plant = Plant(hover, np.random.default_rng(0))
    plant.step(DT_S, [plant.hover_motor_cmd()] * 4)
    costs = []
    for _ in range(REPEATS):
        t0 = time.perf_counter()
        for _ in range(1000):
            plant.sense()
        costs.append((time.perf_counter() - t0) / 1000 * 1e6)
    return {"sitl_plant_rtf": rtf, "sitl_plant_contact_rtf": rtf_contact,
            "sitl_plant_sense_us": statistics.median(costs)}
