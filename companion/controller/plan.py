"""What a landing plan is computed from (:class:`PlanRequest`) and what it is (:class:`LandingPlan`).

Both are plain frozen records so a plan can be solved away from the control loop (a worker thread
or the plan process of :mod:`companion.planning`, which pickles them) and replayed bit for bit.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

from companion.controller.lateral import AxisLaw, LateralPlanResult
from companion.controller.lqt import LqtPlan
from companion.controller.reference import ClearanceReport, LandingReference
from companion.types import StateEstimate

__all__ = ["AxisState", "LandingPlan", "PlanRequest"]


class AxisState(NamedTuple):
    """State ``(p, v, angle, rate, d)`` of one coupled lateral axis in the touchdown heading frame.

    Position m, velocity m/s, attitude angle rad and its rate rad/s, disturbance acceleration m/s^2
    (the lateral RC's estimate, 0 before the filters run). The order is the coupled model's state
    order (:mod:`.lateral`), so ``np.array(state)`` is its state vector.
    """

    pos: float
    vel: float
    angle: float
    rate: float
    dist: float


@dataclass(frozen=True, slots=True, eq=False)
class PlanRequest:
    """Everything :meth:`Controller.compute_plan` reads from the controller's changing state.

    Taken by :meth:`Controller.plan_request` on the control thread; the heavy solve then runs from
    it alone (in a worker thread in real time), so the plan is a pure function of the request and
    replays bit for bit.

    Attributes
    ----------
    estimate : StateEstimate
    t0_s : float
        Start of the landing transition, controller clock, s.
    y0 : (4,) tuple of float
        Outputs (height, roll, pitch, unwrapped yaw) the reference starts from.
    x0 : dict of str to AxisState, or None
        Lateral mode: the initial state of each axis (``"forward"``, ``"right"``).
    hover_eff : float
        Lateral mode: the RC-corrected hover thrust the plan assumes.
    latency_s : float or None
        Link latency the plan's rate feed-forward leads by (with ``lateral.rate_delay_s``); None:
        ``config.latency_s``. Set from the online estimate (:meth:`Controller.set_latency`).
    """

    estimate: StateEstimate
    t0_s: float
    y0: tuple[float, float, float, float]
    x0: dict[str, AxisState] | None = None
    hover_eff: float = 0.0
    latency_s: float | None = None


@dataclass(frozen=True, slots=True, eq=False)
class LandingPlan:
    """Result of :meth:`Controller.plan`.

    Attributes
    ----------
    reference : LandingReference
    lqt : (4,) tuple of LqtPlan
    clearance : ClearanceReport
        Leg clearance along the reference.
    lateral : (2,) tuple of AxisLaw or None
        Lateral mode: the coupled laws of the forward (pitch) and right (roll) axes, which replace
        the roll and pitch entries of ``lqt`` (those are then the stationary slope-attitude holds used
        after ``tf``).
    lateral_plan : LateralPlanResult or None
        The planner's result (manoeuvre length, rotor-limit check).
    """

    reference: LandingReference
    lqt: tuple[LqtPlan, ...]
    clearance: ClearanceReport
    lateral: tuple[AxisLaw, AxisLaw] | None = None
    lateral_plan: LateralPlanResult | None = None
    n_steps: int = 0
    hover_eff: float | None = None     # lateral mode: the RC-corrected hover thrust the plan assumed

    @property
    def t0_s(self) -> float:
        return self.reference.t0_s

    @property
    def tf_s(self) -> float:
        return self.reference.tf_s
