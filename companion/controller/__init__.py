"""Slope-landing controller: sigmoid reference, finite-horizon LQ tracking with an observer, robust
compensator and actuation for PX4's body-rate interface. Pure code: no I/O, no clocks.

Modules: :mod:`.config` (frozen, validated configuration), :mod:`.models` (channel models),
:mod:`.reference` (sigmoid + leg-clearance plan), :mod:`.lqt`, :mod:`.observer`, :mod:`.robust`,
:mod:`.actuation`, :mod:`.lateral` (horizontal position/velocity coupled to roll and pitch: planner and
coupled LQT models), :mod:`.design` (the controller's fixed models, built once from the configuration),
:mod:`.plan` (plan request and landing plan records), :mod:`.planner` (landing plans as pure functions
of the design and a request), :mod:`.channels` (the per-tick plain-float filter state and delay line),
:mod:`.diagnostics` (the per-tick record), :mod:`.pipeline` (:class:`Controller`: the tick and the plan API).
"""

from companion.controller.config import (
    ActuationLimits,
    ChannelConfig,
    ControllerConfig,
    LateralConfig,
    PlanError,
    VehicleParams,
    default_config,
    paper_vehicle,
)
from companion.controller.pipeline import Controller, Diagnostics, LandingPlan
from companion.controller.reference import GearGeometry, Slope

__all__ = [
    "ActuationLimits",
    "ChannelConfig",
    "Controller",
    "ControllerConfig",
    "Diagnostics",
    "GearGeometry",
    "LateralConfig",
    "LandingPlan",
    "PlanError",
    "Slope",
    "VehicleParams",
    "default_config",
    "paper_vehicle",
]
