"""What counts as a successful landing in a campaign -- defined once, here.

A run is a **success** when the landing ran to its end (no simulated-time or wall-clock timeout,
no error) and the SITL's ground truth (``sitl.sim.Simulation.result()``, i.e.
``sitl.plant.Plant.landing_result()``) shows all of:

1. a touchdown (first contact after being airborne), and that first contact on the slope patch;
2. all four feet in contact within ``all_legs_window_s`` (0.3 s) of that first contact, and all
   four still in contact at the end of the run;
3. attitude error at touchdown -- the angle between body z and the slope normal -- below
   ``max_attitude_error_rad`` (0.05 rad, 2.9 deg);
4. speed along the normal at touchdown at most ``max_normal_speed_m_s`` (0.5 m/s);
5. no sliding: speed along the surface at touchdown at most ``max_tangential_speed_m_s``
   (0.5 m/s), and the CoM moved at most ``max_slid_m`` (0.05 m) along the surface from the moment
   all four feet were down to the end of the run;
6. no tipping: body z never more than 60 deg from the surface normal while touching it;
7. touchdown within ``touchdown_window_s`` (0.5 s) of the planned ``tf``;
8. touchdown at the landing point: the CoM's projection onto the surface at touchdown within
   ``max_landing_point_error_m`` (0.5 m) of it, horizontally.

The end of a run is when the companion's mission ends (normally after PX4's auto-disarm), so (2)
and (5) are judged over the seconds after the touchdown. Each unmet item is a :class:`Failure`
(the CSV's ``failures`` column); :attr:`Verdict.severity` ranks runs for the summary's worst-runs
table.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

CATEGORICAL_SEVERITY = 100.0   # added to the severity when a yes/no criterion fails
NO_TOUCHDOWN_SEVERITY = 1000.0  # severity of a run without a touchdown


class Failure(enum.Enum):
    """Why a run is not a success (value = the CSV code)."""

    SIM_TIMEOUT = "sim_timeout"
    WALL_TIMEOUT = "wall_timeout"
    ERROR = "error"
    WORKER_LOST = "worker_lost"
    NO_TOUCHDOWN = "no_touchdown"
    OFF_PATCH = "off_patch"
    LEGS_NOT_DOWN = "legs_not_down"
    LEGS_LIFTED = "legs_lifted"
    ATTITUDE = "attitude"
    NORMAL_SPEED = "normal_speed"
    SLID = "slid"
    TIPPED = "tipped"
    TIMING = "timing"
    OFF_TARGET = "off_target"

    @property
    def message(self) -> str:
        return _MESSAGES[self]


_MESSAGES = {
    Failure.SIM_TIMEOUT: "simulated-time limit reached before the mission ended",
    Failure.WALL_TIMEOUT: "wall-clock timeout: the run did not finish in time",
    Failure.ERROR: "the run raised an error",
    Failure.WORKER_LOST: "the worker running it died on every attempt",
    Failure.NO_TOUCHDOWN: "no touchdown",
    Failure.OFF_PATCH: "first contact off the slope patch",
    Failure.LEGS_NOT_DOWN: "not all four feet down within the window after first contact",
    Failure.LEGS_LIFTED: "not all four feet in contact at the end",
    Failure.ATTITUDE: "attitude error to the slope normal at touchdown above the bound",
    Failure.NORMAL_SPEED: "normal speed at touchdown above the bound",
    Failure.SLID: "touched down sliding, or slid along the slope after touchdown",
    Failure.TIPPED: "tipped over",
    Failure.TIMING: "touchdown outside the window around tf",
    Failure.OFF_TARGET: "touchdown too far from the landing point",
}

RUN_FAILURES = (Failure.SIM_TIMEOUT, Failure.WALL_TIMEOUT, Failure.ERROR, Failure.WORKER_LOST)


@dataclass(frozen=True, slots=True)
class SuccessCriteria:
    """The bounds of the success definition (see the module docstring)."""

    max_attitude_error_rad: float = 0.05   # rad, body z vs slope normal at touchdown
    max_normal_speed_m_s: float = 0.5      # m/s, CoM speed towards the surface at touchdown
    max_tangential_speed_m_s: float = 0.5  # m/s, CoM speed along the surface at touchdown
    all_legs_window_s: float = 0.3         # s, first contact -> all four feet in contact
    max_slid_m: float = 0.05               # m, tangential CoM travel after all four feet are down
    touchdown_window_s: float = 0.5        # s, allowed |touchdown time - tf|
    max_landing_point_error_m: float = 0.5  # m, horizontal miss of the landing point at touchdown


DEFAULT_CRITERIA = SuccessCriteria()


@dataclass(frozen=True, slots=True)
class Verdict:
    """Outcome of :func:`evaluate_success`.

    ``severity`` ranks runs from best to worst: the largest metric/bound ratio over the bounded
    criteria (1.0 = on a bound, > 1 fails it); plus :data:`CATEGORICAL_SEVERITY` (100) when a
    yes/no criterion fails (off the patch, feet not down or lifted, tipped, or a ratio that cannot
    be computed); :data:`NO_TOUCHDOWN_SEVERITY` (1000) without a touchdown; ``inf`` for a run
    that did not finish (timeout, error, lost worker).
    """

    success: bool
    failures: tuple[Failure, ...]
    severity: float

    @property
    def codes(self) -> str:
        """Failure codes joined by ``;`` (empty for a success), as in the CSV."""
        return ";".join(f.value for f in self.failures)


def _num(truth: Mapping[str, Any], key: str) -> float:
    v = truth.get(key)
    if v is None or isinstance(v, bool):
        return math.nan
    try:
        return float(v)
    except (TypeError, ValueError):
        return math.nan


def evaluate_success(truth: Mapping[str, Any], tf_s: float | None,
                     criteria: SuccessCriteria = DEFAULT_CRITERIA,
                     run_failure: Failure | None = None) -> Verdict:
    """Judge one landing from the SITL's ground truth (see the module docstring).

    Parameters
    ----------
    truth : mapping
        ``sitl.sim.Simulation.result()`` (or ``Plant.landing_result()``): ``touchdown_time_s``,
        ``on_patch``, ``attitude_error_rad``, ``normal_speed_mps``, ``tangential_speed_mps``,
        ``all_legs_contact_time_s``, ``landing_point_error_m``,
        ``legs_in_contact`` (4 bools, now), ``slid_m``, ``tipped``. Missing keys count as unmet.
    tf_s : float or None
        The planned touchdown time of the landing (s, simulated); None if no landing was planned.
    criteria : SuccessCriteria
    run_failure : Failure, optional
        A run-level failure (timeout, error, lost worker) -- always a failure, listed first.

    Returns
    -------
    Verdict
    """
    c = criteria
    fails: list[Failure] = [run_failure] if run_failure is not None else []
    ratios: list[float] = []
    categorical = False
    t_td = _num(truth, "touchdown_time_s")
    if not math.isfinite(t_td):
        fails.append(Failure.NO_TOUCHDOWN)
        categorical = True
    else:
        if not truth.get("on_patch", False):
            fails.append(Failure.OFF_PATCH)
            categorical = True
        t_all = _num(truth, "all_legs_contact_time_s")
        if not math.isfinite(t_all):
            fails.append(Failure.LEGS_NOT_DOWN)
            categorical = True
        else:
            r = (t_all - t_td) / c.all_legs_window_s
            ratios.append(r)
            if r > 1.0:
                fails.append(Failure.LEGS_NOT_DOWN)
        legs = truth.get("legs_in_contact")
        if not (legs is not None and len(legs) == 4 and all(bool(x) for x in legs)):
            fails.append(Failure.LEGS_LIFTED)
            categorical = True
        att = _num(truth, "attitude_error_rad")
        ratios.append(att / c.max_attitude_error_rad)
        if not att < c.max_attitude_error_rad:
            fails.append(Failure.ATTITUDE)
        vn = _num(truth, "normal_speed_mps")
        ratios.append(vn / c.max_normal_speed_m_s)
        if not vn <= c.max_normal_speed_m_s:
            fails.append(Failure.NORMAL_SPEED)
        vt = _num(truth, "tangential_speed_mps")
        ratios.append(vt / c.max_tangential_speed_m_s)
        slid = _num(truth, "slid_m")
        if math.isfinite(slid):
            ratios.append(slid / c.max_slid_m)
        if not vt <= c.max_tangential_speed_m_s or (math.isfinite(slid) and slid > c.max_slid_m):
            # slid NaN: the feet were never all down (failed above)
            fails.append(Failure.SLID)
        dt = abs(t_td - tf_s) if tf_s is not None and math.isfinite(tf_s) else math.nan
        ratios.append(dt / c.touchdown_window_s)
        if not dt <= c.touchdown_window_s:
            fails.append(Failure.TIMING)
        miss = _num(truth, "landing_point_error_m")
        ratios.append(miss / c.max_landing_point_error_m)
        if not miss <= c.max_landing_point_error_m:
            fails.append(Failure.OFF_TARGET)
    if truth.get("tipped", False):
        fails.append(Failure.TIPPED)
        categorical = True
    finite = [r for r in ratios if math.isfinite(r)]
    severity = min(max(finite, default=0.0), NO_TOUCHDOWN_SEVERITY - 2 * CATEGORICAL_SEVERITY)
    if categorical or any(not math.isfinite(r) for r in ratios):
        severity += CATEGORICAL_SEVERITY
    if Failure.NO_TOUCHDOWN in fails:
        severity = NO_TOUCHDOWN_SEVERITY
    if run_failure is not None:
        severity = math.inf
    return Verdict(not fails, tuple(fails), float(severity))
