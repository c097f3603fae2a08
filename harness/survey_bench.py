"""Slope survey figures on the lockstep SITL (issue 18): the estimate's error and the landing with
``slope.source = "auto"`` against the same landing with the true slope given.

Each run is a full lockstep mission (the companion against the in-process SITL through MAVLink
bytes): hover 1 m above the landing point, OFFBOARD, settle, survey, land. The companion's prior is
level (``slope.roll_deg = pitch_deg = 0``) with ``survey.prior_bound_deg`` wide enough for the
inclination (the slope unknown to it), or the truth with a 5° bound (``prior="truth"``).
:data:`TILTED_EXTRAS`: the SITL's three extra rangefinders tilted 20° outwards at 120° (ids 1-3,
10 cm off the centre), besides the straight-down id 0, as the companion's ``survey.rangefinders``.
"""

from __future__ import annotations

import asyncio
import dataclasses
import math
from typing import Any

from companion.config import load_config
from harness.campaign.envelope import roll_pitch_from_inclination
from harness.lockstep import DemoOptions, run_lockstep
from sitl.sensors import RangeFaults, RangefinderMount

_TILT = math.radians(20.0)
TILTED_EXTRAS = tuple(
    RangefinderMount((0.1 * math.cos(a), 0.1 * math.sin(a), 0.05),
                     (math.sin(_TILT) * math.cos(a), math.sin(_TILT) * math.sin(a), math.cos(_TILT)),
                     sensor_id=i + 1)
    for i, a in enumerate(math.radians(d) for d in (0.0, 120.0, 240.0)))


def survey_overrides(extras: tuple[RangefinderMount, ...]) -> dict[str, Any]:
    """``survey.rangefinders`` telling the companion the SITL's extra mounts (a tape measure)."""
    return {"survey.rangefinders": [[m.sensor_id, *m.pos_frd_m] for m in extras]}


@dataclasses.dataclass(frozen=True)
class SurveyCase:
    inclination_deg: float
    azimuth_deg: float
    seed: int
    extras: tuple[RangefinderMount, ...] = TILTED_EXTRAS
    wind_m_s: float = 0.0
    gust_m_s: float = 0.0
    mismatch: str = "none"
    faults: RangeFaults = RangeFaults()
    relief: tuple[tuple[str, Any], ...] = ()     # PlantConfig relief_* / roughness_* fields
    prior: str = "level"                         # "level": prior 0 deg, wide bound; "truth": prior = truth, 5 deg

    def options(self) -> DemoOptions:
        r, p = roll_pitch_from_inclination(self.inclination_deg, self.azimuth_deg)
        return DemoOptions(slope_roll_deg=r, slope_pitch_deg=p, seed=self.seed, wind_m_s=self.wind_m_s,
                           gust_m_s=self.gust_m_s, mismatch=self.mismatch,
                           plant_kw=(("extra_rangefinders", self.extras), ("range_faults", self.faults))
                           + self.relief)

    def overrides(self, source: str, extra: dict[str, Any] | None = None) -> dict[str, Any]:
        r, p = roll_pitch_from_inclination(self.inclination_deg, self.azimuth_deg)
        ov: dict[str, Any] = {"slope.source": source}
        if source == "given" or self.prior == "truth":
            ov.update({"slope.roll_deg": r, "slope.pitch_deg": p})
        else:
            ov.update({"slope.roll_deg": 0.0, "slope.pitch_deg": 0.0,
                       "survey.prior_bound_deg": min(90.0, self.inclination_deg + 5.0)})
        if source == "auto":
            ov.update(survey_overrides(self.extras))
        ov.update(extra or {})
        return ov


def fly(case: SurveyCase, source: str, extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """One lockstep landing of ``case`` with ``slope.source = source``; its ``companion demo --json`` figures."""
    cfg = load_config(None, case.overrides(source, extra))
    return asyncio.run(run_lockstep(cfg, case.options())).metrics
