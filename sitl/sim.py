"""Lockstep SITL: plant + PX4-like commander/controllers + MAVLink endpoint, one physics step at a time.

Each :meth:`Simulation.step` (``physics_dt_s``, default 1 ms):

1. deliver the companion bytes that are due (written ``latency_ms`` ago or earlier) to their
   port's parser and handle the messages (commands, setpoints, parameters); replies and streams
   on an Onboard link reach its receiver ``telemetry_latency_ms`` after they were sent (in step 4
   of the step at or after that time);
2. on rate-loop ticks (IMU_GYRO_RATEMAX -> every 2 ms by default): read the plant's sensors, then
   commander + land detector (100 Hz), position controller (100 Hz), attitude controller (250 Hz),
   rate controller and allocator;
3. ``plant.step(dt, motors)``;
4. emit what is due: STATUSTEXTs, an extra HEARTBEAT after a mode/arm change, the streams of every
   port, PARAM_VALUEs of a running parameter list.

Deterministic for a given seed (the plant's only randomness is its injected generator; nothing
reads a clock). PX4 ``time_boot_ms`` / ``time_usec`` are the simulated time.

Start states: ``"ground"`` (and the plant's ``"slope"``): disarmed, landed, Hold. ``"hover"``:
armed in AUTO_LOITER holding the start position, with the vertical-velocity and rate integrators
initialised to their steady state on the *true* plant (as after a long hover: the paper's t0).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sitl.commander import Commander, VehicleEstimate
from sitl.flight_control import GRAVITY
from sitl.mavlink_endpoint import MavlinkEndpoint, Port
from sitl.params import ParamStore
from sitl.plant import Plant, PlantConfig
from sitl.rate_control import Allocator, RateController, rate_loop_period_steps

__all__ = ["SimConfig", "Simulation", "Port"]

log = logging.getLogger(__name__)

_COMMANDER_PERIOD_S = 0.01
_POSITION_PERIOD_S = 0.01
_ATTITUDE_PERIOD_S = 0.004


@dataclass(frozen=True)
class SimConfig:
    """Everything a :class:`Simulation` needs.

    ``param_overrides`` (name -> value) are applied after ``params_file``. ``signing_key`` (a
    :class:`mavcommon.signing.SigningKey`) switches MAVLink 2 signing on for every port:
    ``signing_require`` drops unsigned / wrongly signed / replayed input (PX4 ``MAV_SIGN_CFG`` 2),
    ``signing_clock`` is ``"sim"`` (timestamps from simulated time: deterministic, for lockstep)
    or ``"wall"`` (real time, for the UDP server).
    """

    plant: PlantConfig = field(default_factory=PlantConfig)
    seed: int = 0
    latency_ms: float = 0.0  # ms, companion -> autopilot link latency (every link)
    telemetry_latency_ms: float = 0.0  # ms, autopilot -> companion latency of the Onboard links
    params_file: str | None = None
    physics_dt_s: float = 0.001
    param_overrides: dict = field(default_factory=dict)
    signing_key: Any = None
    signing_require: bool = True
    signing_clock: str = "sim"

    def __post_init__(self) -> None:
        if self.signing_clock not in ("sim", "wall"):
            raise ValueError(f"signing_clock: expected 'sim' or 'wall', got {self.signing_clock!r}")
        for name in ("latency_ms", "telemetry_latency_ms"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name}: expected a finite value >= 0, got {v!r}")
        if not (math.isfinite(self.physics_dt_s) and 0 < self.physics_dt_s <= 0.01):
            raise ValueError(f"physics_dt_s: expected in (0, 0.01] s, got {self.physics_dt_s!r}")


class Simulation:
    """Plant + commander + rate controller + MAVLink endpoint in lockstep (see module docstring).

    Parameters
    ----------
    cfg : SimConfig
    plant : object, optional
        A plant with ``sitl.plant.Plant``'s API to use instead of building one from ``cfg.plant``.

    Attributes
    ----------
    t_s : float
        Simulated time (s).
    plant, commander, params, rate_ctrl, allocator, endpoint
    """

    def __init__(self, cfg: SimConfig, *, plant=None) -> None:
        self.cfg = cfg
        self.dt = float(cfg.physics_dt_s)
        nominal = cfg.plant.nominal
        self.params = ParamStore(hover_thrust_norm=nominal.hover_thrust_norm)
        if cfg.params_file:
            self.params.load_file(cfg.params_file)
        for name, value in cfg.param_overrides.items():
            self.params.set(name, value)
        self.plant = plant if plant is not None else Plant(cfg.plant, np.random.default_rng(cfg.seed))
        self._n = 0
        self.t_s = 0.0
        self.t_us = 0
        self._dt_us = int(round(self.dt * 1e6))
        self.range_limits_m = (float(getattr(cfg.plant, "range_min_m", 0.05)),
                               float(getattr(cfg.plant, "range_max_m", 8.0)))
        # rate loop period and the slower loops, in rate ticks
        self._rate_div = rate_loop_period_steps(float(self.params["IMU_GYRO_RATEMAX"]), self.dt)
        rate_dt = self._rate_div * self.dt
        self._k_att = max(1, int(round(_ATTITUDE_PERIOD_S / rate_dt)))
        self._k_pos = max(1, int(round(_POSITION_PERIOD_S / rate_dt)))
        self._k_cmd = max(1, int(round(_COMMANDER_PERIOD_S / rate_dt)))
        self._rate_tick = 0
        self.rate_ctrl = RateController(self.params, rate_dt)
        self._alloc_pver = -1
        self.allocator = self._make_allocator()
        self.motors = [0.0, 0.0, 0.0, 0.0]
        # plain-float sensor path (same values as sense()) when the plant is a sitl.plant.Plant whose
        # sense() is not overridden
        self._sense_values = getattr(self.plant, "sense_values", None) \
            if getattr(type(self.plant), "sense", None) is Plant.sense else None
        self.est = self._sense()
        self.est_t_us = 0  # sim time (us) at which self.est was sampled
        self.endpoint = MavlinkEndpoint(self, latency_s=cfg.latency_ms / 1000.0,
                                        telemetry_latency_s=cfg.telemetry_latency_ms / 1000.0)
        self._default_port = self.endpoint.add_port("default", "onboard")
        start = getattr(cfg.plant, "start", "hover")
        p0 = self.est.pos
        if start == "hover":
            try:
                home, _q = self.plant.rest_pose(p0[0], p0[1])
                home = tuple(float(v) for v in home)
            except (AttributeError, TypeError):
                home = (p0[0], p0[1], float(self.plant.surface_height_below(p0[0], p0[1])))
        else:
            home = tuple(float(v) for v in self.plant.state.pos_ned_m)
        self.commander = Commander(self.params, "hover" if start == "hover" else "ground", self.est,
                                   home, statustext=self.endpoint.statustext,
                                   on_change=self.endpoint.heartbeat_soon)
        self.rate_ctrl.filter_gyro(*self.est.gyro)
        if start == "hover":
            self._warm_start_hover()
        self._airborne = not any(self.plant.legs_in_contact())
        self.touchdown_t_s: float | None = None
        self._touchdown_callbacks: list[Callable[[Simulation], None]] = []
        if cfg.signing_key is not None:
            self.enable_signing(cfg.signing_key, require=cfg.signing_require, clock=cfg.signing_clock)

    def enable_signing(self, key, *, require: bool = True, clock: str = "sim") -> None:
        """MAVLink 2 signing on every port (see :meth:`MavlinkEndpoint.enable_signing`).

        ``clock="sim"``: signing timestamps = SYSTEM_TIME's epoch + simulated time (deterministic;
        the lockstep companion must use the same, see ``mavcommon.signing.apply_lockstep_signing``);
        ``"wall"``: the wall clock (real-time UDP runs).
        """
        from mavcommon.signing import EPOCH_US, unix_ns_to_ticks

        if clock == "sim":
            base = unix_ns_to_ticks(EPOCH_US * 1000)
            now_ticks = lambda: base + self.t_us // 10  # noqa: E731
        elif clock == "wall":
            now_ticks = None
        else:
            raise ValueError(f"clock: expected 'sim' or 'wall', got {clock!r}")
        self.endpoint.enable_signing(key, require=require, now_ticks=now_ticks)

    # ------------------------------------------------------------------ setup
    def _make_allocator(self) -> Allocator:
        p = self.params
        self._alloc_pver = p.version
        return Allocator(self.cfg.plant.nominal,
                         (float(p["SIM_TQ_ACC_RP"]), float(p["SIM_TQ_ACC_RP"]), float(p["SIM_TQ_ACC_Y"])),
                         float(p["THR_MDL_FAC"]))

    def _warm_start_hover(self) -> None:
        """Integrators at their steady state on the true plant (thrust and CoM-offset torque)."""
        true = self.cfg.plant.true_vehicle
        t_hover = float(self.plant.hover_motor_cmd())
        hover_nom = float(self.params["MPC_THR_HOVER"])
        self.commander.pos_ctl.vel_int[2] = min(max((hover_nom - t_hover) * GRAVITY / hover_nom,
                                                    -GRAVITY), GRAVITY)
        self.commander.thrust_sp = t_hover
        self.commander._att_sp_thrust = t_hover
        # torque the true plant needs per unit normalised torque, and the collective's torque
        b = np.array(true.torque_matrix())
        mix = np.array(self.allocator.mix)
        a = b @ mix[:, :3]
        rhs = -(b @ mix[:, 3]) * t_hover
        try:
            u = np.linalg.solve(a, rhs)
        except np.linalg.LinAlgError:
            return
        lim = (self.params["MC_RR_INT_LIM"], self.params["MC_PR_INT_LIM"], self.params["MC_YR_INT_LIM"])
        self.rate_ctrl.integral = [float(min(max(u[i], -lim[i]), lim[i])) for i in range(3)]
        self.motors = self.allocator.allocate(*self.rate_ctrl.integral, t_hover)

    # ------------------------------------------------------------------ ports
    def add_port(self, name: str, mode: str = "onboard") -> Port:
        """A further MAVLink link (own parser, sequence numbers, stream rates, receiver)."""
        return self.endpoint.add_port(name, mode)

    @property
    def ports(self) -> dict[str, Port]:
        return self.endpoint.ports

    def write(self, data: bytes) -> None:
        """Bytes from the companion on the default port (any chunking), delivered after latency."""
        self._default_port.write(data)

    def set_receiver(self, fn: Callable[[bytes], None] | None) -> None:
        """Register the callable that gets each autopilot frame of the default port."""
        self._default_port.set_receiver(fn)

    def on_touchdown(self, fn: Callable[[Simulation], None]) -> None:
        """Call ``fn(sim)`` once, at the first touchdown after being airborne."""
        self._touchdown_callbacks.append(fn)

    # ------------------------------------------------------------------ stepping
    def step(self) -> None:
        ep = self.endpoint
        if ep.pending and ep.rx_due_s <= self.t_s + 1e-9:
            ep.deliver(self.t_s)
        n = self._n
        if n % self._rate_div == 0:
            self._control_tick()
        self.plant.step(self.dt, self.motors)
        n += 1
        self._n = n
        self.t_us = t_us = n * self._dt_us
        self.t_s = n * self.dt
        ep.emit(t_us)

    def _sense(self) -> VehicleEstimate:
        sv = self._sense_values
        if sv is None or "sense" in self.plant.__dict__:   # (an instance-patched sense() wins)
            return VehicleEstimate.from_frame(self.plant.sense())
        return VehicleEstimate(*sv())

    def _control_tick(self) -> None:
        est = self._sense()
        self.est = est
        self.est_t_us = self.t_us
        cmd = self.commander
        cmd.est = est
        k = self._rate_tick
        self._rate_tick = k + 1
        rc = self.rate_ctrl
        g = est.gyro
        rc.filter_gyro(g[0], g[1], g[2])
        if k % self._k_cmd == 0:
            if self._alloc_pver != self.params.version:
                self.allocator = self._make_allocator()
            m = self.motors
            cmd.update(self.t_s, est, rc.rate, (m[0] + m[1] + m[2] + m[3]) * 0.25,
                       self._k_cmd * rc.dt_s)
            self._check_touchdown()
        if k % self._k_pos == 0:
            cmd.position_tick(self._k_pos * rc.dt_s)
        if k % self._k_att == 0:
            cmd.attitude_tick()
        sp = cmd.rate_sp
        if cmd.armed and not cmd.terminated:
            ld = cmd.land_detector
            tq = rc.update(sp[0], sp[1], sp[2], True, ld.maybe_landed.state or ld.landed.state)
            al = self.allocator
            self.motors = al.allocate(tq[0], tq[1], tq[2], cmd.thrust_sp)
            rc.set_saturation(al.sat_pos, al.sat_neg)
        else:
            rc.update(sp[0], sp[1], sp[2], False, True)
            self.motors = self.allocator.idle()
            rc.set_saturation(self.allocator.sat_pos, self.allocator.sat_neg)

    def _check_touchdown(self) -> None:
        contact = any(self.plant.legs_in_contact())
        if not contact:
            self._airborne = True
        elif self._airborne and self.touchdown_t_s is None:
            self.touchdown_t_s = self.t_s
            for fn in self._touchdown_callbacks:
                try:
                    fn(self)
                except Exception:
                    log.exception("touchdown callback failed")

    def run_until(self, t_s: float) -> None:
        """Step until ``self.t_s >= t_s`` (within half a step)."""
        end = t_s - 0.5 * self.dt
        step = self.step
        while self.t_s < end:
            step()

    # ------------------------------------------------------------------ results
    def result(self) -> dict:
        """``plant.landing_result()`` plus the autopilot's state and link statistics."""
        out = dict(self.plant.landing_result())
        c = self.commander
        out.update({
            "t_s": self.t_s,
            "armed": c.armed,
            "mode": c.mode.name,
            "landed_state": int(c.landed_state),
            "landed_state_name": c.landed_state.name,
            "px4_landed": c.landed,
            "failsafe": c.failsafe,
            "failsafe_events": [e.as_dict() for e in c.failsafe_events],
            "mode_history": [{"t_s": t, "mode": m, "armed": a, "pos_ned_m": list(p)}
                             for t, m, a, p in c.history],
            "sim_touchdown_t_s": self.touchdown_t_s,
            "seed": self.cfg.seed,
            "link": {name: dict(p.stats) for name, p in self.endpoint.ports.items()},
            "endpoint": dict(self.endpoint.stats),
            "setpoints_rejected": c.messages_rejected,
        })
        return out
