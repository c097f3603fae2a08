"""The controller's fixed design: validated configuration -> discrete models, stationary laws,
observers, RCs, reference shapes and delay taps (and the lateral mode's coupled models).

Built once by :func:`design_controller` when a :class:`~.pipeline.Controller` is made and never
changed afterwards, so the planner (:mod:`.planner`) can read it from another thread while the
control loop ticks, and a plan process built from the same configuration gets the same design.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from companion.controller.config import CHANNELS, ControllerConfig
from companion.controller.lateral import (
    AXES,
    CoupledDiscretisation,
    HoldLaw,
    LateralGeometry,
    accel_and_slope,
    discretise_coupled,
    hold_law,
)
from companion.controller.lqt import StationaryLaw, stationary_law
from companion.controller.models import (
    DiscreteModel,
    LinearModel,
    discretize_zoh,
    rate_interface_models,
    rate_lag_channel,
)
from companion.controller.observer import Observer, design_observer
from companion.controller.reference import GearGeometry, ReferenceShape, Slope, touchdown_height
from companion.controller.robust import RobustCompensator, delay_taps, design_rc
from companion.errors import ConfigError, DimensionError

__all__ = ["ControllerDesign", "DelayTap", "LateralDesign", "design_controller"]


class DelayTap(NamedTuple):
    """A latency as whole periods and a fraction, ``latency = (ticks + frac) dt``
    (:func:`~.robust.delay_taps`)."""

    ticks: int
    frac: float


@dataclass(frozen=True, slots=True, eq=False)
class LateralDesign:
    """Lateral mode's fixed part: geometry, per-axis coupled models, (p, v) observers, lateral RCs,
    position-hold laws, and the constants of the per-tick measurement.

    Attributes
    ----------
    geometry : LateralGeometry
        Touchdown heading frame and slope normal.
    discrete, observers, compensators, hold : dict by axis (``"forward"``, ``"right"``)
    height_stationary : StationaryLaw
        The height channel's stationary law with ``lateral.height_q1``.
    tap_att, tap_z : DelayTap
        Input delay of the roll / pitch channels (latency + rate-loop dead time) and of the height
        channel (latency + the motors' lag as a dead time).
    n_up : (3,) tuple of float
        Slope normal in the heading frame (forward, right, down components).
    gain_z : float
        Nominal thrust gain, m/s^2 per unit normalised thrust.
    heading_cs : (2,) tuple of float
        ``(cos, sin)`` of the touchdown yaw (NED -> heading frame).
    g : float
        Gravity, m/s^2.
    drag : float
        Linear drag of the velocity model, 1/s.
    """

    geometry: LateralGeometry
    discrete: dict[str, CoupledDiscretisation]
    observers: dict[str, Observer]
    compensators: dict[str, RobustCompensator]
    hold: dict[str, HoldLaw]
    height_stationary: StationaryLaw
    tap_att: DelayTap
    tap_z: DelayTap
    n_up: tuple[float, float, float]
    gain_z: float
    heading_cs: tuple[float, float]
    g: float
    drag: float


@dataclass(frozen=True, slots=True, eq=False)
class ControllerDesign:
    """Everything the controller computes from its configuration, slope and gear once.

    The per-channel dicts are keyed by :data:`~.config.CHANNELS`; in lateral mode the roll and
    pitch entries are the rate-lag channels of the coupled axes.
    """

    config: ControllerConfig
    slope: Slope
    gear: GearGeometry
    dt: float
    n_steps: int
    models: dict[str, LinearModel]
    discrete: dict[str, DiscreteModel]
    observers: dict[str, Observer]
    compensators: dict[str, RobustCompensator]
    stationary: dict[str, StationaryLaw]
    shapes: tuple[ReferenceShape, ...]
    touchdown_height: float
    tap: DelayTap
    lateral: LateralDesign | None


def design_controller(config: ControllerConfig, slope: Slope, gear: GearGeometry) -> ControllerDesign:
    """Validate the parameters against each other and design every channel.

    Raises
    ------
    ConfigError, DimensionError
        Any inconsistent parameter (the message names it): weight shapes against the channel
        models, observer poles / measured states, uncontrollable or unobservable channels, a slope
        beyond ``max_slope_rad``, a height reference not ending at ``tf``.
    """
    if not isinstance(config, ControllerConfig):
        raise ConfigError(f"config: expected ControllerConfig, got {type(config).__name__}")
    if not isinstance(slope, Slope):
        raise ConfigError(f"slope: expected Slope, got {type(slope).__name__}")
    if not isinstance(gear, GearGeometry):
        raise ConfigError(f"gear: expected GearGeometry, got {type(gear).__name__}")
    for nm in ("roll_rad", "pitch_rad"):
        if abs(getattr(slope, nm)) > config.max_slope_rad:
            raise ConfigError(f"slope.{nm}: |{getattr(slope, nm)!r}| exceeds max_slope_rad "
                              f"{config.max_slope_rad!r}")
    if config.height.ref_end_fraction != 1.0:
        raise ConfigError("height.ref_end_fraction: must be 1 (touchdown at tf)")
    dt = config.dt_s
    models: dict[str, LinearModel] = rate_interface_models(config.vehicle)
    discrete: dict[str, DiscreteModel] = {}
    observers: dict[str, Observer] = {}
    compensators: dict[str, RobustCompensator] = {}
    stationary: dict[str, StationaryLaw] = {}
    shapes: list[ReferenceShape] = []
    for ch in CHANNELS:
        cc = config.channel(ch)
        model = models[ch]
        for nm, w, k in (("q1", cc.q1, model.m), ("s1", cc.s1, model.m), ("r", cc.r, model.p)):
            shp = (len(w), len(w[0]))
            if shp != (k, k):
                raise DimensionError(f"{ch}.{nm}: expected shape {(k, k)} instead of {shp}")
        if len(cc.rc_f_rad_s) != model.p:
            raise DimensionError(f"{ch}.rc_f_rad_s: expected {model.p} values instead of {len(cc.rc_f_rad_s)}")
        if len(cc.obs_poles_rad_s) != model.n:
            raise DimensionError(f"{ch}.obs_poles_rad_s: expected {model.n} poles instead of "
                                 f"{len(cc.obs_poles_rad_s)}")
        if any(i >= model.n for i in cc.obs_measured) or len(cc.obs_measured) > 2:
            raise DimensionError(f"{ch}.obs_measured: expected indices in [0, {model.n}), got {cc.obs_measured!r}")
        dm = discretize_zoh(model, dt)
        discrete[ch] = dm
        try:
            stationary[ch] = stationary_law(dm, cc.q1, cc.r)
            observers[ch] = design_observer(model, dt, measured=cc.obs_measured, poles=cc.obs_poles_rad_s)
            compensators[ch] = design_rc(model, cc.rc_f_rad_s[0], dt)
        except (ConfigError, DimensionError) as exc:
            raise type(exc)(f"{ch}: {exc}") from exc
        shapes.append(ReferenceShape(cc.ref_alpha_1_s, cc.ref_beta, cc.ref_start_fraction, cc.ref_end_fraction))
    h_td = touchdown_height(slope, gear)
    tap = DelayTap(*delay_taps(config.latency_s, dt))
    lateral = None
    if config.lateral_enabled:
        lateral = _design_lateral(config, slope, gear, models, discrete, observers, compensators, stationary)
    return ControllerDesign(config, slope, gear, dt, int(round(config.duration_s / dt)), models, discrete,
                            observers, compensators, stationary, tuple(shapes), h_td, tap, lateral)


def _design_lateral(cfg: ControllerConfig, sl: Slope, gear: GearGeometry, models: dict[str, LinearModel],
                    discrete: dict[str, DiscreteModel], observers: dict[str, Observer],
                    compensators: dict[str, RobustCompensator], stationary: dict[str, StationaryLaw]
                    ) -> LateralDesign:
    """Lateral mode: geometry, coupled discretisations, (p, v) observers, lateral RCs, hold laws;
    replaces the roll and pitch entries of the channel dicts by the coupled axes' rate-lag channels."""
    lc = cfg.lateral
    dt = cfg.dt_s
    h_n = max(p[2] for p in gear.feet_frd_m)
    geometry = LateralGeometry.from_slope(sl.roll_rad, sl.pitch_rad, sl.yaw_rad, h_n)
    g = cfg.vehicle.g_m_s2
    if lc.rate_tau_s is None:
        taus = {"forward": cfg.vehicle.rate_tau_s[1], "right": cfg.vehicle.rate_tau_s[0]}
    else:
        taus = {"forward": lc.rate_tau_s[0], "right": lc.rate_tau_s[1]}
    lat_discrete: dict[str, CoupledDiscretisation] = {}
    lat_observers: dict[str, Observer] = {}
    lat_compensators: dict[str, RobustCompensator] = {}
    lat_hold: dict[str, HoldLaw] = {}
    c = lc.drag_1_s
    pv = LinearModel(np.array([[0.0, 1.0], [0.0, -c]]), np.array([[0.0], [1.0]]), np.array([[1.0, 0.0]]),
                     ("pos_m", "vel_m_s"), ("acc_m_s2",), ("pos_m",))
    vel = LinearModel(np.array([[-c]]), np.array([[1.0]]), np.array([[1.0]]), ("vel_m_s",), ("acc_m_s2",),
                      ("vel_m_s",))
    zero = np.zeros(1)
    for ax in AXES:
        disc = discretise_coupled(dt, taus[ax], c)
        lat_discrete[ax] = disc
        try:
            ts = lc.obs_sample_s
            lat_observers[ax] = design_observer(
                pv, dt, measured=(0, 1), process_noise=np.diag([1e-10, lc.obs_accel_std_m_s2_rt_hz ** 2]),
                meas_noise=np.diag([lc.obs_pos_std_m ** 2 * ts, lc.obs_vel_std_m_s ** 2 * ts]))
            lat_compensators[ax] = design_rc(vel, lc.rc_f_rad_s, dt, order=lc.rc_order)
            _, da = accel_and_slope(ax, zero, zero)
            lat_hold[ax] = hold_law(disc, g * float(da[0]),
                                    (lc.hold_q_pos_1_m2_s, lc.hold_q_vel_1_m2_s3, lc.hold_q_att_1_rad2_s,
                                     lc.hold_q_rate_s_rad2), lc.hold_r_s_rad2)
        except (ConfigError, DimensionError) as exc:
            raise type(exc)(f"lateral.{ax}: {exc}") from exc
    # attitude channels: the rate loop as the coupled model sees it (lag after a dead time); their
    # observers and RCs get the input delayed by latency + that dead time
    for ax, ch in (("right", "roll"), ("forward", "pitch")):
        cc = cfg.channel(ch)
        model = rate_lag_channel(taus[ax], angle=ch)
        try:
            models[ch] = model
            discrete[ch] = discretize_zoh(model, dt)
            stationary[ch] = stationary_law(discrete[ch], cc.q1, cc.r)
            observers[ch] = design_observer(model, dt, measured=cc.obs_measured, poles=cc.obs_poles_rad_s)
            f_att = cc.rc_f_rad_s[0] if lc.att_rc_f_rad_s is None else lc.att_rc_f_rad_s
            compensators[ch] = design_rc(model, f_att, dt)
        except (ConfigError, DimensionError) as exc:
            raise type(exc)(f"{ch} (lateral mode): {exc}") from exc
    tap_att = DelayTap(*delay_taps(cfg.latency_s + lc.rate_delay_s, dt))
    tap_z = DelayTap(*delay_taps(cfg.latency_s + lc.thrust_delay_s, dt))
    try:
        height_stationary = stationary_law(discrete["height"], lc.height_q1, cfg.height.r)
    except (ConfigError, DimensionError) as exc:
        raise type(exc)(f"lateral.height_q1: {exc}") from exc
    n = geometry.n_up
    return LateralDesign(geometry, lat_discrete, lat_observers, lat_compensators, lat_hold, height_stationary,
                         tap_att, tap_z, (n[0], n[1], n[2]), cfg.vehicle.thrust_gain_m_s2,
                         (math.cos(sl.yaw_rad), math.sin(sl.yaw_rad)), g, c)
