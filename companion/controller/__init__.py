"""Slope-landing controller: sigmoid reference, finite-horizon LQ tracking with an observer, robust
compensator and actuation for PX4's body-rate interface. Pure code: no I/O, no clocks.

Modules: :mod:`.config` (frozen, validated configuration), :mod:`.models` (channel models),
:mod:`.reference` (sigmoid + leg-clearance plan), :mod:`.lqt`, :mod:`.observer`, :mod:`.robust`,
:mod:`.actuation`, :mod:`.pipeline` (:class:`Controller`).
"""

from companion.controller.config import (
    ActuationLimits,
    ChannelConfig,
    ControllerConfig,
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
    "LandingPlan",
    "PlanError",
    "Slope",
    "VehicleParams",
    "default_config",
    "paper_vehicle",
]
