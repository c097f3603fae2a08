"""The SITL's nonlinear plant: 6-DOF quadrotor, motors, slope world, contact, disturbances, sensors.

No MAVLink and no autopilot logic: ``Plant.step(dt, motor_cmd)`` advances the physics with per-rotor
commands in [0, 1]; ``Plant.sense()`` returns what PX4's estimator would publish; ``landing_result()``
reports the touchdown's ground truth.

Model (per physics substep h, forces evaluated at the substep start):

* motors: first-order lag to ``w_cmd = max(w_min, w_max sqrt(cmd))`` (exact discretisation),
  thrust ``b w^2`` along body -z, times the ground-effect factor (Cheeseman-Bennett,
  ``1 / (1 - (R / 4 z)^2)``, z = vertical height of the CoM above the surface below it, capped at
  ``ground_effect_max``), rotor torques as documented in ``sitl.vehicle`` (layout '+' or 'x'),
  levers about the *true* CoM (so a CoM offset makes equal thrusts roll the vehicle);
* linear drag ``-D (v - v_air)`` in body axes, ``v_air`` = steady wind + gust; gravity; the paper's
  white-noise force/torque xi (``sitl.disturbances``);
* contact: 9 points -- the 4 feet (``VehicleParams.gear_feet_frd_m``), the 4 rotor hubs and a
  point 8 cm above the centre -- each a spring-damper along the surface normal with stick-slip
  Coulomb friction (``sitl.dynamics.ContactParams``). Default per point: k = 1e4 N/m and critical
  damping for a quarter of the mass; the four-feet bounce period is 2 pi sqrt(m / 4k) ~ 40 ms and the
  single-foot one ~ 45 ms, both >> the 2 ms substep cap, so semi-implicit Euler is stable and accurate
  (steps longer than ``max_substep_s`` are split). The patch block's side walls are not solid: a
  point more than 10 cm below the surface over it (it came in sideways) feels no force; a real
  impact at 8 m/s compresses a single point ~6 cm, so touchdowns are unaffected;
* integrator: ``sitl.dynamics.rigid_body_step`` (symplectic Euler + momentum-conserving rotation).

The state's position is that of the true CoM.

Landing ground truth. "Touchdown" is the first contact of any contact point after the vehicle was
airborne (no point in contact); a "ground" start therefore only counts after a take-off. At that
instant the plant records, with n = upward normal of the surface under the first contact point:

* ``attitude_error_rad``: angle between body z and -n;
* ``roll_error_rad``, ``pitch_error_rad``: ZYX roll and pitch of ``R_s^T R_body``, where ``R_s`` is
  the attitude sitting flat on that surface with the vehicle's current yaw (body minus surface sign:
  a level vehicle on a 10 deg pitch slope has pitch error -0.175 rad);
* ``leg_spread_m``: max - min of the four feet's heights above the surface (along its normal);
* ``normal_speed_mps``: CoM speed towards the surface (-v.n, positive = approaching);
  ``tangential_speed_mps``: |v - (v.n) n|;
* ``landing_point_error_m``: horizontal distance from the landing point to the CoM's projection
  along the normal onto the surface (``landing_point_error_final_m``: the same now);
* ``on_patch``: the first contact was on the inclined patch (not the flat ground).

``all_legs_contact_time_s`` is the first time after touchdown that all four feet touch together;
``slid_m`` the tangential displacement of the CoM from that moment until now. ``tipped`` latches
when, with any point in contact, the tilt of body -z from the surface normal under the CoM exceeds
``tip_angle_deg`` (default 60 deg). ``settled``: all four feet in contact now, CoM speed < 0.02 m/s,
body rate < 0.05 rad/s. ``landed_ok`` = touchdown on the patch, all four feet in contact now, not
tipped, attitude error at touchdown < 0.05 rad, normal speed at touchdown <= 1 m/s, slid < 0.05 m.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from sitl.disturbances import DisturbanceConfig, Disturbances
from sitl.dynamics import (
    ContactParams,
    aligned_euler_from_normal,
    contact_force,
    euler_from_quat,
    euler_from_rotmat,
    quat_from_euler,
    rigid_body_step,
    rotmat_from_quat,
    rotmat_mul_t,
)
from sitl.sensors import DelayLine, RangeFaults, RangefinderMount, SensorModel, SensorNoise, apply_range_faults
from sitl.types import SensorFrame
from sitl.vehicle import GRAVITY_M_S2, VehicleParams, paper_vehicle
from sitl.world import SlopeWorld

_HULL_TOP_FRD_M = (0.0, 0.0, -0.08)  # m, top contact point rel. geometric centre (catches a flip)
_REACH_MARGIN_M = 0.02  # m, broad-phase margin around the contact points' reach
_MAX_PENETRATION_M = 0.1  # m, a point deeper than this is inside the block (came through a side wall)
_SETTLED_SPEED_M_S = 0.02
_SETTLED_RATE_RAD_S = 0.05
_OK_ATTITUDE_RAD = 0.05
_OK_SLID_M = 0.05
_OK_NORMAL_SPEED_M_S = 1.0

START_MODES = ("hover", "ground", "slope")


@dataclass(frozen=True)
class PlantConfig:
    """Scenario and plant settings (SI units; angles in the unit their name says).

    ``start``: "hover" -- at rest, level, ``start_height_m`` (CoM, vertical) above the surface under
    the landing point, motors at the true hover speed; "ground" -- resting level on the flat ground
    1 m north of the patch's north edge (3 m north of the landing point by default), motors stopped;
    "slope" -- resting aligned on the patch at the landing point, motors stopped.
    """

    nominal: VehicleParams = field(default_factory=paper_vehicle)  # what the companion is told
    true: VehicleParams | None = None  # the plant's real parameters (None -> nominal)
    slope_roll_deg: float = 0.0  # deg, see sitl.world
    slope_pitch_deg: float = 0.0  # deg, see sitl.world
    landing_point_ne_m: tuple[float, float] = (0.0, 0.0)  # m, patch centre (north, east)
    patch_size_m: tuple[float, float] = (4.0, 4.0)  # m, patch extent (north, east)
    patch_down_offset_m: float = -0.5  # m, down coordinate of the plane at the landing point
    # relief on the patch (issue 18), see sitl.world: a test scenario, not a measured surface
    relief_kind: str = "none"  # "none" | "step" | "ridge" | "bump"
    relief_height_m: float = 0.0  # m, step / ridge / bump height above the plane
    relief_offset_m: float = 0.0  # m, edge / ridge line / bump centre from the landing point along the azimuth
    relief_azimuth_deg: float = 90.0  # deg, from north towards east, across the edge / ridge
    relief_width_m: float = 0.3  # m, ridge half-width / bump radius
    roughness_amplitude_m: float = 0.0  # m, sinusoidal roughness amplitude on the patch
    roughness_wavelength_m: float = 0.2  # m, its wavelength
    start: str = "hover"  # "hover" | "ground" | "slope"
    start_height_m: float = 1.0  # m, CoM height above the surface below (start "hover")
    start_yaw_rad: float = 0.0  # rad
    wind_ned_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)  # m/s, steady wind
    gust_std_m_s: float = 0.0  # m/s, gust std per axis
    gust_tau_s: float = 1.0  # s, gust correlation time
    xi_force_std_n: float = 0.05  # N, white-noise force std per axis
    xi_torque_std_nm: float = 0.005  # N m, white-noise torque std per axis
    disturbance_hold_s: float = 0.01  # s, sample-and-hold interval of random disturbances
    disturbances: bool = True  # False: no xi, no gusts (steady wind still acts)
    sensor_noise: bool = True  # False: sense() returns exact truth
    sensor_noise_std: SensorNoise = field(default_factory=SensorNoise)  # noise levels when on
    range_min_m: float = 0.05  # m, rangefinder minimum range (NaN below)
    range_max_m: float = 8.0  # m, rangefinder maximum range (NaN above)
    sensor_latency_s: float = 0.0  # s, age of the truth sense() reports
    range_offset_m: float = 0.0  # m, rangefinder calibration error added to every reading (before the limits)
    # issue 18: more rangefinders (ids 1.., each its own DISTANCE_SENSOR) and faults of all of them;
    # with either, Plant.last_ranges holds (id, reading) of every sensor after each sense()
    extra_rangefinders: tuple[RangefinderMount, ...] = ()  # see sitl.sensors.RangefinderMount
    range_faults: RangeFaults = field(default_factory=RangeFaults)  # default: no faults
    ground_effect: bool = True
    ground_effect_max: float = 1.25  # -, cap of the ground-effect thrust factor
    friction_mu: float = 0.6  # -, Coulomb friction coefficient (feet on the surface; campaign condition friction_mu)
    contact_stiffness_n_m: float = 1.0e4  # N/m, per contact point (normal and tangential)
    contact_damping_ratio: float = 1.0  # -, of critical damping for m/4 per point
    tip_angle_deg: float = 60.0  # deg, tilt from the surface normal that counts as tipped
    max_substep_s: float = 0.002  # s, longer steps are split

    def __post_init__(self) -> None:
        if self.start not in START_MODES:
            raise ValueError(f"start: expected one of {START_MODES}, got {self.start!r}")
        for name in ("start_height_m", "ground_effect_max", "contact_stiffness_n_m", "max_substep_s", "friction_mu"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name}: expected finite > 0, got {v!r}")
        if self.ground_effect_max < 1.0:
            raise ValueError(f"ground_effect_max: expected >= 1, got {self.ground_effect_max}")
        if not (0.0 < self.tip_angle_deg < 180.0):
            raise ValueError(f"tip_angle_deg: expected in (0, 180), got {self.tip_angle_deg}")

    @property
    def true_vehicle(self) -> VehicleParams:
        return self.nominal if self.true is None else self.true

    def make_world(self) -> SlopeWorld:
        return SlopeWorld(self.slope_roll_deg, self.slope_pitch_deg, self.landing_point_ne_m,
                          self.patch_size_m, self.patch_down_offset_m, self.relief_kind,
                          self.relief_height_m, self.relief_offset_m, self.relief_azimuth_deg,
                          self.relief_width_m, self.roughness_amplitude_m, self.roughness_wavelength_m)

    def disturbance_config(self) -> DisturbanceConfig:
        on = self.disturbances
        return DisturbanceConfig(
            wind_ned_m_s=self.wind_ned_m_s,
            gust_std_m_s=self.gust_std_m_s if on else 0.0,
            gust_tau_s=self.gust_tau_s,
            xi_force_std_n=self.xi_force_std_n if on else 0.0,
            xi_torque_std_nm=self.xi_torque_std_nm if on else 0.0,
            hold_s=self.disturbance_hold_s,
        )

    def contact_params(self) -> ContactParams:
        m = self.true_vehicle.mass_kg
        k = self.contact_stiffness_n_m
        c = self.contact_damping_ratio * 2.0 * math.sqrt(k * m / 4.0)
        return ContactParams(k, c, k, c, self.friction_mu)


@dataclass(frozen=True, slots=True)
class PlantState:
    """Ground-truth snapshot (copies): CoM position/velocity NED, attitude, body rates, rotor speeds."""

    t_s: float
    pos_ned_m: np.ndarray  # (3,) m, true CoM
    vel_ned_m_s: np.ndarray  # (3,) m/s
    q_wxyz: np.ndarray  # (4,) body FRD -> NED
    omega_frd_rad_s: np.ndarray  # (3,) rad/s
    motor_speed_rad_s: np.ndarray  # (4,) rad/s, rotors 1..4


@dataclass
class _Touchdown:
    time_s: float
    first_point: int
    normal: tuple[float, float, float]
    attitude_error_rad: float
    roll_error_rad: float
    pitch_error_rad: float
    leg_heights_m: tuple[float, ...]
    normal_speed_mps: float
    tangential_speed_mps: float
    landing_point_error_m: float
    on_patch: bool


class Plant:
    """Nonlinear quadrotor plant on the slope world. See the module docstring for the model.

    Parameters
    ----------
    cfg : PlantConfig
    rng : numpy.random.Generator
        The only source of randomness (disturbances, then sensor noise).
    """

    def __init__(self, cfg: PlantConfig, rng: np.random.Generator) -> None:
        if not isinstance(rng, np.random.Generator):
            raise TypeError(f"rng: expected numpy.random.Generator, got {type(rng).__name__}")
        self.cfg = cfg
        self.world = cfg.make_world()
        veh = cfg.true_vehicle
        self.vehicle = veh
        self._rng = rng
        w = self.world
        # ---- constants for the hot path (plain floats) ----
        self._mass = veh.mass_kg
        self._ix, self._iy, self._iz = veh.inertia_kg_m2
        self._kt, self._kq = veh.thrust_coeff, veh.drag_coeff
        self._wmax, self._wmin, self._tau = veh.rotor_speed_max_rad_s, veh.rotor_speed_min_rad_s, veh.motor_tau_s
        self._drag = veh.linear_drag_n_s_m
        self._drag_iso = self._drag[0] == self._drag[1] == self._drag[2]
        cx, cy, cz = veh.com_offset_frd_m
        rot = [(x - cx, y - cy) for (x, y, _z) in veh.rotor_pos_frd_m]
        self._tau_x_lever = tuple(-ry for (_rx, ry) in rot)  # tau_x = sum(-ry_i T_i)
        self._tau_y_lever = tuple(rx for (rx, _ry) in rot)  # tau_y = sum(rx_i T_i)
        self._yaw_x = veh.layout == "x"  # reaction torques: '+' rotors 1, 3 CCW; 'x' rotors 1, 2 CCW
        pts = list(veh.gear_feet_frd_m) + [(x, y, z) for (x, y, z) in veh.rotor_pos_frd_m] + [_HULL_TOP_FRD_M]
        self._points = tuple((x - cx, y - cy, z - cz) for (x, y, z) in pts)
        self._reach = max(math.sqrt(x * x + y * y + z * z) for (x, y, z) in self._points) + _REACH_MARGIN_M
        rf = veh.rangefinder_pos_frd_m
        self._rf = (rf[0] - cx, rf[1] - cy, rf[2] - cz)
        self._rotor_r = veh.rotor_radius_m
        self._ge_on = cfg.ground_effect
        self._ge_max = cfg.ground_effect_max
        # ground effect: factor capped when (R / 4z)^2 >= 1 - 1/cap  <=>  z <= z_cap
        self._ge_zcap = veh.rotor_radius_m / (4.0 * math.sqrt(1.0 - 1.0 / cfg.ground_effect_max)) \
            if cfg.ground_effect_max > 1.0 else math.inf
        self._ge_zoff = 20.0 * veh.rotor_radius_m  # above this the factor is < 1 + 1e-4: ignored
        self._n0, self._e0 = w.landing_point_ne_m
        self._d0 = w.patch_down_offset_m
        self._hn, self._he = w.patch_half_size_m
        # broad-phase box of the CoM: half size + reach (-(hn + reach) is exactly -hn - reach)
        self._bp_n, self._bp_e = self._hn + self._reach, self._he + self._reach
        self._gn, self._ge = w.plane_gradient
        self._gnorm = math.hypot(self._gn, self._ge)
        self._pn_up = w.plane_normal_ned
        self._relief = w.has_relief  # non-planar patch: the generic (slow) surface queries
        self._relief_top = (w.patch_down_offset_m - self._gnorm * math.hypot(self._hn, self._he)
                            - abs(w.relief_height_m) - w.roughness_amplitude_m - self._gnorm * self._reach)
        self._cos_tip = math.cos(math.radians(cfg.tip_angle_deg))
        cp = cfg.contact_params()
        self._cp = (cp.stiffness_n_m, cp.damping_n_s_m, cp.tangential_stiffness_n_m,
                    cp.tangential_damping_n_s_m, cp.friction_mu)
        self._max_sub = cfg.max_substep_s
        self._h_cached = -1.0
        self._alpha = 0.0
        self._cmd_cached: tuple | None = None  # last motor command (plain floats) and its
        self._w_cmd: list[float] = [0.0] * 4  # commanded rotor speeds
        # ---- disturbances & sensors ----
        self._dist = Disturbances(cfg.disturbance_config(), rng)
        self._hold = cfg.disturbance_hold_s
        self._sensors = SensorModel(cfg.sensor_noise_std if cfg.sensor_noise else None, rng,
                                    cfg.range_min_m, cfg.range_max_m)
        self._latency = cfg.sensor_latency_s
        self._delay = DelayLine(cfg.sensor_latency_s)
        self._init_extra_rangefinders(cfg, veh, rng)
        # ---- state ----
        self.t_s = 0.0
        pos, q, motors = self._start_pose()
        self._x: list[float] = [*pos, 0.0, 0.0, 0.0, *q, 0.0, 0.0, 0.0]
        self._m: list[float] = list(motors)
        self._reset_bookkeeping()

    # ------------------------------------------------------------------ setup helpers
    def _init_extra_rangefinders(self, cfg: PlantConfig, veh: VehicleParams, rng: np.random.Generator) -> None:
        extras = tuple(cfg.extra_rangefinders)
        for m in extras:
            if not isinstance(m, RangefinderMount):
                raise ValueError(f"extra_rangefinders: expected RangefinderMount entries, got {m!r}")
        ids = [m.sensor_id for m in extras]
        if len(set(ids)) != len(ids):
            raise ValueError(f"extra_rangefinders: sensor ids must be unique, got {ids}")
        #: (sensor id, reading m) of every rangefinder after the last sense(); () without extras/faults
        self.last_ranges: tuple[tuple[int, float], ...] = ()
        self._multi = bool(extras) or cfg.range_faults.any
        if not self._multi:
            return
        # a child generator: the plant's own stream (disturbances, sensor noise) is untouched
        self._rng_rf = rng.spawn(1)[0]
        cx, cy, cz = veh.com_offset_frd_m
        self._rf_extra = tuple(((m.pos_frd_m[0] - cx, m.pos_frd_m[1] - cy, m.pos_frd_m[2] - cz), m.dir_frd,
                                m.sensor_id) for m in extras)
        self._rf_std = cfg.sensor_noise_std.range_std_m if cfg.sensor_noise else 0.0

    def _start_pose(self) -> tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...]]:
        cfg, w = self.cfg, self.world
        yaw = cfg.start_yaw_rad
        if cfg.start == "hover":
            n0, e0 = w.landing_point_ne_m
            pos = (n0, e0, w.surface_height_below(n0, e0) - cfg.start_height_m)
            wh = self._wmax * math.sqrt(self.hover_motor_cmd())
            return pos, quat_from_euler(0.0, 0.0, yaw), (wh,) * 4
        if cfg.start == "ground":
            n0, e0 = w.landing_point_ne_m
            pos_arr, q = self.rest_pose(n0 + self._hn + 1.0, e0, yaw, on_ground=True)
        else:
            pos_arr, q = self.rest_pose(*w.landing_point_ne_m, yaw)
        return tuple(float(v) for v in pos_arr), tuple(float(v) for v in q), (0.0,) * 4

    def _reset_bookkeeping(self) -> None:
        n = len(self._points)
        self._anchors: list[list[float] | None] = [None] * n
        self._contact: list[bool] = [False] * n
        self._any_contact = False
        self._airborne = False
        self._td: _Touchdown | None = None
        self._all_legs_t: float | None = None
        self._all_legs_pos: tuple[float, float, float] | None = None
        self._all_legs_n: tuple[float, float, float] | None = None
        self._tipped = False
        self._t_dist = self.t_s + self._hold
        self._sf = (0.0, 0.0, -GRAVITY_M_S2)
        self._delay.clear()
        if self._latency > 0:
            self._delay.push(self._snapshot())
        self._probe_contacts()

    def _probe_contacts(self) -> None:
        """Set the contact flags (and stick anchors) of points that already touch the surface."""
        x = self._x
        r = rotmat_from_quat(*x[6:10])
        for i, (bx, by, bz) in enumerate(self._points):
            fpn = x[0] + r[0] * bx + r[1] * by + r[2] * bz
            fpe = x[1] + r[3] * bx + r[4] * by + r[5] * bz
            fpd = x[2] + r[6] * bx + r[7] * by + r[8] * bz
            sd, _nn, _ne, nd, _onp = self._surface_at(fpn, fpe)
            if -nd * (fpd - sd) > 0.0:
                self._contact[i] = True
                self._anchors[i] = [fpn, fpe, fpd]
        self._any_contact = any(self._contact)

    def rest_pose(self, north: float, east: float, yaw_rad: float = 0.0,
                  on_ground: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Pose (CoM position NED, q_wxyz) resting on the surface at (north, east) with yaw ``yaw_rad``.

        Aligned with the surface there (level on the ground; ``on_ground=True`` forces the ground
        plane), the feet's lowest point on the surface with the static spring compression
        m g cos(slope) / (4 k); the CoM's projection along the normal is at (north, east).
        """
        w = self.world
        if on_ground or not w.on_plane(north, east):
            nvec = (0.0, 0.0, -1.0)
            s = (north, east, 0.0)
        else:
            nvec = tuple(float(v) for v in w.surface_normal(north, east)) if w.has_relief \
                else w.plane_normal_ned
            s = (north, east, w.patch_down(north, east))
        roll, pitch, yaw = aligned_euler_from_normal(nvec, yaw_rad)
        q = quat_from_euler(roll, pitch, yaw)
        foot_drop = max(p[2] for p in self._points[:4])  # lowest foot below the CoM along body z
        cos_slope = -nvec[2]
        h = foot_drop - self._mass * GRAVITY_M_S2 * cos_slope / (4.0 * self._cp[0])
        pos = np.array([s[0] + h * nvec[0], s[1] + h * nvec[1], s[2] + h * nvec[2]])
        return pos, np.array(q)

    def reset_state(self, pos_ned_m=None, vel_ned_m_s=None, q_wxyz=None, omega_frd_rad_s=None,
                    motor_speed_rad_s=None) -> None:
        """Overwrite parts of the true state (others kept); contacts and landing tracking restart."""
        x = self._x
        for sl, val, n in ((slice(0, 3), pos_ned_m, 3), (slice(3, 6), vel_ned_m_s, 3),
                           (slice(6, 10), q_wxyz, 4), (slice(10, 13), omega_frd_rad_s, 3)):
            if val is not None:
                v = [float(a) for a in np.asarray(val, dtype=float).ravel()]
                if len(v) != n or not all(map(math.isfinite, v)):
                    raise ValueError(f"reset_state: expected {n} finite values, got {val!r}")
                x[sl] = v
        qn = math.sqrt(sum(c * c for c in x[6:10]))
        if qn == 0.0:
            raise ValueError("reset_state: zero quaternion")
        x[6:10] = [c / qn for c in x[6:10]]
        if motor_speed_rad_s is not None:
            m = [float(a) for a in np.asarray(motor_speed_rad_s, dtype=float).ravel()]
            if len(m) != 4 or not all(math.isfinite(a) and a >= 0 for a in m):
                raise ValueError(f"reset_state: expected 4 finite rotor speeds >= 0, "
                                 f"got {motor_speed_rad_s!r}")
            self._m = m
        self._reset_bookkeeping()

    # ------------------------------------------------------------------ public API
    def hover_motor_cmd(self) -> float:
        """Per-rotor command of the TRUE vehicle that balances gravity in free air.

        No ground effect and no trim for a CoM offset (equal commands): ``true.hover_thrust_norm``.
        """
        return self.vehicle.hover_thrust_norm

    def surface_height_below(self, north: float, east: float) -> float:
        """Down coordinate of the world surface at (north, east), m."""
        return self.world.surface_height_below(north, east)

    def legs_in_contact(self) -> tuple[bool, bool, bool, bool]:
        """Contact flag of feet 0..3 (front, right, back, left) after the last step."""
        c = self._contact
        return (c[0], c[1], c[2], c[3])

    @property
    def state(self) -> PlantState:
        x = self._x
        return PlantState(self.t_s, np.array(x[0:3]), np.array(x[3:6]), np.array(x[6:10]),
                          np.array(x[10:13]), np.array(self._m))

    def truth_pose(self) -> tuple[float, float, float, float, float, float, float]:
        """``(pN, pE, pD, qw, qx, qy, qz)`` of the true state as floats (= ``state``, without arrays)."""
        x = self._x
        return (x[0], x[1], x[2], x[6], x[7], x[8], x[9])

    def step(self, dt_s: float, motor_cmd) -> None:
        """Advance the physics by ``dt_s`` seconds with per-rotor commands (4 values in [0, 1]).

        Out-of-range commands are clamped, NaN counts as 0. Steps longer than ``max_substep_s`` are
        split into equal substeps.

        Raises
        ------
        ValueError
            If ``dt_s`` is not a finite positive number or ``motor_cmd`` does not have 4 entries.
        """
        if not (0.0 < dt_s < math.inf):
            raise ValueError(f"dt_s: expected a finite positive step, got {dt_s!r}")
        if type(motor_cmd) is np.ndarray:
            motor_cmd = motor_cmd.tolist()
        try:
            c0, c1, c2, c3 = motor_cmd
        except (TypeError, ValueError) as exc:
            raise ValueError(f"motor_cmd: expected 4 values, got {motor_cmd!r}") from exc
        cmd = (c0, c1, c2, c3)
        if cmd == self._cmd_cached:  # the rate loop runs slower than the physics: same command
            w0, w1, w2, w3 = self._w_cmd
        else:
            wmax, wmin = self._wmax, self._wmin
            ws = []
            # cache only plain floats without NaN (== is then exact identity of the values)
            cacheable = True
            for c in cmd:
                if type(c) is not float:
                    cacheable = False
                    c = float(c)
                if not c > 0.0:  # also NaN
                    if c != c:
                        cacheable = False
                    c = 0.0
                elif c > 1.0:
                    c = 1.0
                wc = wmax * math.sqrt(c)
                ws.append(wc if wc > wmin else wmin)
            w0, w1, w2, w3 = self._w_cmd = ws
            self._cmd_cached = cmd if cacheable else None
        if dt_s <= self._max_sub:
            n = 1
            h = dt_s
        else:
            n = math.ceil(dt_s / self._max_sub - 1e-9)
            h = dt_s / n
        if h != self._h_cached:
            self._h_cached = h
            self._alpha = 1.0 - math.exp(-h / self._tau)
        if n == 1:
            self._substep(h, w0, w1, w2, w3)
        else:
            for _ in range(n):
                self._substep(h, w0, w1, w2, w3)
        if self._latency > 0:
            self._delay.push(self._snapshot())

    # ------------------------------------------------------------------ physics
    def _substep(self, h: float, w0c: float, w1c: float, w2c: float, w3c: float) -> None:
        x = self._x
        pn, pe, pd, vn, ve, vd, qw, qx, qy, qz, wx, wy, wz = x
        # motors
        a = self._alpha
        m0, m1, m2, m3 = self._m
        m0 += a * (w0c - m0)
        m1 += a * (w1c - m1)
        m2 += a * (w2c - m2)
        m3 += a * (w3c - m3)
        self._m = [m0, m1, m2, m3]
        s0, s1, s2, s3 = m0 * m0, m1 * m1, m2 * m2, m3 * m3
        # rotation matrix R(q), body -> NED
        xx, yy, zz = qx * qx, qy * qy, qz * qz
        xy, xz, yz = qx * qy, qx * qz, qy * qz
        qwx, qwy, qwz = qw * qx, qw * qy, qw * qz
        r11 = 1.0 - 2.0 * (yy + zz)
        r12 = 2.0 * (xy - qwz)
        r13 = 2.0 * (xz + qwy)
        r21 = 2.0 * (xy + qwz)
        r22 = 1.0 - 2.0 * (xx + zz)
        r23 = 2.0 * (yz - qwx)
        r31 = 2.0 * (xz - qwy)
        r32 = 2.0 * (yz + qwx)
        r33 = 1.0 - 2.0 * (xx + yy)
        # disturbances (sample-and-hold)
        dist = self._dist
        if self.t_s >= self._t_dist:
            while self.t_s >= self._t_dist:
                dist.advance()
                self._t_dist += self._hold
        an, ae, ad = dist.air_ned
        xfn, xfe, xfd = dist.xi_force_ned
        tx, ty, tz = dist.xi_torque_frd
        # surface under the CoM and broad phase
        dn = pn - self._n0
        de = pe - self._e0
        reach = self._reach
        on_plane = False
        bn, be = self._bp_n, self._bp_e
        if self._relief:
            sd, _nn, _ne, _nd, on_plane = self.world.surface_at(pn, pe)
            top = min(0.0, self._relief_top)
        elif -bn <= dn <= bn and -be <= de <= be:
            plane = self._d0 + self._gn * dn + self._ge * de
            top = plane - self._gnorm * reach
            if top > 0.0:
                top = 0.0
            hn, he = self._hn, self._he
            if -hn <= dn <= hn and -he <= de <= he and plane < 0.0:
                sd = plane
                on_plane = True
            else:
                sd = 0.0
        else:
            top = 0.0
            sd = 0.0
        # thrust with ground effect
        ge = 1.0
        if self._ge_on:
            z = sd - pd
            if z < self._ge_zoff:
                if z <= self._ge_zcap:
                    ge = self._ge_max
                else:
                    r4 = self._rotor_r / (4.0 * z)
                    ge = 1.0 / (1.0 - r4 * r4)
        kt = self._kt * ge
        thrust = kt * (s0 + s1 + s2 + s3)
        lx0, lx1, lx2, lx3 = self._tau_x_lever
        ly0, ly1, ly2, ly3 = self._tau_y_lever
        tx += kt * (lx0 * s0 + lx1 * s1 + lx2 * s2 + lx3 * s3)
        ty += kt * (ly0 * s0 + ly1 * s1 + ly2 * s2 + ly3 * s3)
        tz += self._kq * ((s0 + s1 - s2 - s3) if self._yaw_x else (s0 + s2 - s1 - s3))
        # aerodynamic drag on the air-relative velocity + thrust -> NED force
        rn, re, rd = vn - an, ve - ae, vd - ad
        dx, dy, dz = self._drag
        if self._drag_iso:
            fn = -r13 * thrust - dx * rn + xfn
            fe = -r23 * thrust - dx * re + xfe
            fd = -r33 * thrust - dx * rd + xfd
        else:
            bx = -dx * (r11 * rn + r21 * re + r31 * rd)
            by = -dy * (r12 * rn + r22 * re + r32 * rd)
            bz = -dz * (r13 * rn + r23 * re + r33 * rd) - thrust
            fn = r11 * bx + r12 * by + r13 * bz + xfn
            fe = r21 * bx + r22 * by + r23 * bz + xfe
            fd = r31 * bx + r32 * by + r33 * bz + xfd
        # contact
        if pd + reach >= top:
            cfn, cfe, cfd, cx, cy, cz = self._contacts(x, (r11, r12, r13, r21, r22, r23, r31, r32, r33),
                                                       top, on_plane)
            fn += cfn
            fe += cfe
            fd += cfd
            tx += cx
            ty += cy
            tz += cz
        else:
            self._airborne = True
            if self._any_contact:
                self._clear_contacts()
        mass = self._mass
        self._sf = (fn / mass, fe / mass, fd / mass)
        self._x = rigid_body_step(x, fn, fe, fd + mass * GRAVITY_M_S2, tx, ty, tz,
                                  mass, self._ix, self._iy, self._iz, h)
        self.t_s += h

    def _clear_contacts(self) -> None:
        n = len(self._points)
        self._contact = [False] * n
        self._anchors = [None] * n
        self._any_contact = False

    def _surface_at(self, north: float, east: float) -> tuple[float, float, float, float, bool]:
        """(surface down, nN, nE, nD, on_plane) at a horizontal position."""
        if self._relief:
            return self.world.surface_at(north, east)
        dn = north - self._n0
        de = east - self._e0
        if -self._hn <= dn <= self._hn and -self._he <= de <= self._he:
            plane = self._d0 + self._gn * dn + self._ge * de
            if plane < 0.0:
                nn, ne, nd = self._pn_up
                return plane, nn, ne, nd, True
        return 0.0, 0.0, 0.0, -1.0, False

    def _contacts(self, x: list[float], r: tuple[float, ...], top: float,
                  com_on_plane: bool) -> tuple[float, float, float, float, float, float]:
        """Contact forces (NED) and torques (body) of all points; updates contact bookkeeping."""
        pn, pe, pd, vn, ve, vd, _qw, _qx, _qy, _qz, wx, wy, wz = x
        r11, r12, r13, r21, r22, r23, r31, r32, r33 = r
        k, c, kt, ct, mu = self._cp
        contact, anchors = self._contact, self._anchors
        fsn = fse = fsd = 0.0
        tsn = tse = tsd = 0.0
        first_new = -1
        n0, e0, d0, hn, he, gn, ge = self._n0, self._e0, self._d0, self._hn, self._he, self._gn, self._ge
        pnn, pne, pnd = self._pn_up
        relief = self._relief
        for i, (bx, by, bz) in enumerate(self._points):
            od = r31 * bx + r32 * by + r33 * bz
            if pd + od < top:  # above every surface nearby
                if contact[i]:
                    contact[i] = False
                    anchors[i] = None
                continue
            on = r11 * bx + r12 * by + r13 * bz
            oe = r21 * bx + r22 * by + r23 * bz
            fpn, fpe, fpd = pn + on, pe + oe, pd + od
            if relief:
                sp, nn, ne, nd, _onp = self.world.surface_at(fpn, fpe)
                pen = -nd * (fpd - sp)
            else:
                # surface under the point (inline of _surface_at)
                dn, de = fpn - n0, fpe - e0
                sp = d0 + gn * dn + ge * de if -hn <= dn <= hn and -he <= de <= he else 0.0
                if sp < 0.0:  # on the plane (0.0 outside the patch: the ground)
                    nn, ne, nd = pnn, pne, pnd
                    pen = -nd * (fpd - sp)
                else:
                    nn, ne, nd = 0.0, 0.0, -1.0
                    pen = fpd
            if pen <= 0.0 or pen > _MAX_PENETRATION_M:
                # not touching, or deep inside: it came in through a (non-solid) block side wall
                if contact[i]:
                    contact[i] = False
                    anchors[i] = None
                continue
            # point velocity: v + R (w x b)
            ux = wy * bz - wz * by
            uy = wz * bx - wx * bz
            uz = wx * by - wy * bx
            pvn = vn + r11 * ux + r12 * uy + r13 * uz
            pve = ve + r21 * ux + r22 * uy + r23 * uz
            pvd = vd + r31 * ux + r32 * uy + r33 * uz
            gfn, gfe, gfd, anchors[i] = contact_force(pen, nn, ne, nd, fpn, fpe, fpd, pvn, pve, pvd,
                                                      anchors[i], k, c, kt, ct, mu)
            if not contact[i]:
                contact[i] = True
                if first_new < 0:
                    first_new = i
            fsn += gfn
            fse += gfe
            fsd += gfd
            tsn += oe * gfd - od * gfe
            tse += od * gfn - on * gfd
            tsd += on * gfe - oe * gfn
        any_c = first_new >= 0 or any(contact)
        self._any_contact = any_c
        if not any_c:
            self._airborne = True
        else:
            if self._td is None and self._airborne:
                self._record_touchdown(x, r, first_new if first_new >= 0 else contact.index(True))
            if self._td is not None and self._all_legs_t is None and contact[0] and contact[1] \
                    and contact[2] and contact[3]:
                self._all_legs_t = self.t_s
                self._all_legs_pos = (pn, pe, pd)
                _sd, nn, ne, nd, _o = self._surface_at(pn, pe)
                self._all_legs_n = (nn, ne, nd)
            if not self._tipped:
                if relief:
                    _sd, nn, ne, nd, _o = self.world.surface_at(pn, pe)
                elif com_on_plane:
                    nn, ne, nd = self._pn_up
                else:
                    nn, ne, nd = 0.0, 0.0, -1.0
                if -(r13 * nn + r23 * ne + r33 * nd) < self._cos_tip:
                    self._tipped = True
        # body torque = R^T (world torque)
        return (fsn, fse, fsd,
                r11 * tsn + r21 * tse + r31 * tsd,
                r12 * tsn + r22 * tse + r32 * tsd,
                r13 * tsn + r23 * tse + r33 * tsd)

    # ------------------------------------------------------------------ landing ground truth
    def _record_touchdown(self, x: list[float], r: tuple[float, ...], point: int) -> None:
        pn, pe, pd, vn, ve, vd, qw, qx, qy, qz = x[:10]
        r11, r12, r13, r21, r22, r23, r31, r32, r33 = r
        bx, by, bz = self._points[point]
        fpn = pn + r11 * bx + r12 * by + r13 * bz
        fpe = pe + r21 * bx + r22 * by + r23 * bz
        _sd, nn, ne, nd, on_patch = self._surface_at(fpn, fpe)
        cos_err = -(r13 * nn + r23 * ne + r33 * nd)
        att_err = math.acos(max(-1.0, min(1.0, cos_err)))
        _roll, _pitch, yaw = euler_from_quat(qw, qx, qy, qz)
        rs = rotmat_from_quat(*quat_from_euler(*aligned_euler_from_normal((nn, ne, nd), yaw)))
        roll_err, pitch_err, _ = euler_from_rotmat(rotmat_mul_t(rs, r))
        heights = []
        for fbx, fby, fbz in self._points[:4]:
            heights.append(self.world.height_above_surface(
                (pn + r11 * fbx + r12 * fby + r13 * fbz, pe + r21 * fbx + r22 * fby + r23 * fbz,
                 pd + r31 * fbx + r32 * fby + r33 * fbz)))
        vdot = vn * nn + ve * ne + vd * nd
        vt = math.sqrt(max(0.0, vn * vn + ve * ve + vd * vd - vdot * vdot))
        self._td = _Touchdown(
            time_s=self.t_s, first_point=point, normal=(nn, ne, nd), attitude_error_rad=att_err,
            roll_error_rad=roll_err, pitch_error_rad=pitch_err, leg_heights_m=tuple(heights),
            normal_speed_mps=-vdot, tangential_speed_mps=vt,
            landing_point_error_m=self._landing_point_error(pn, pe, pd), on_patch=on_patch)

    def _landing_point_error(self, pn: float, pe: float, pd: float) -> float:
        w = self.world
        nvec = w.surface_normal(pn, pe)
        hgt = w.height_above_surface((pn, pe, pd))
        qn, qe = pn - hgt * nvec[0], pe - hgt * nvec[1]
        n0, e0 = w.landing_point_ne_m
        return math.hypot(qn - n0, qe - e0)

    def landing_result(self) -> dict:
        """Touchdown ground truth (see the module docstring); NaN / None before a touchdown."""
        nan = math.nan
        x = self._x
        contact4 = all(self._contact[:4])
        speed = math.sqrt(x[3] ** 2 + x[4] ** 2 + x[5] ** 2)
        rate = math.sqrt(x[10] ** 2 + x[11] ** 2 + x[12] ** 2)
        settled = contact4 and speed < _SETTLED_SPEED_M_S and rate < _SETTLED_RATE_RAD_S
        td = self._td
        out: dict = {
            "landed_ok": False, "touchdown_time_s": nan, "attitude_error_rad": nan, "roll_error_rad": nan,
            "pitch_error_rad": nan, "leg_spread_m": nan, "leg_heights_m": None, "normal_speed_mps": nan,
            "tangential_speed_mps": nan, "landing_point_error_m": nan, "landing_point_error_final_m": nan,
            "slid_m": nan, "tipped": self._tipped, "all_legs_contact_time_s": nan, "first_leg": None,
            "on_patch": False, "settled": settled, "legs_in_contact": self.legs_in_contact(),
        }
        if td is None:
            return out
        out.update(
            touchdown_time_s=td.time_s, attitude_error_rad=td.attitude_error_rad,
            roll_error_rad=td.roll_error_rad, pitch_error_rad=td.pitch_error_rad,
            leg_spread_m=max(td.leg_heights_m) - min(td.leg_heights_m), leg_heights_m=td.leg_heights_m,
            normal_speed_mps=td.normal_speed_mps, tangential_speed_mps=td.tangential_speed_mps,
            landing_point_error_m=td.landing_point_error_m,
            landing_point_error_final_m=self._landing_point_error(x[0], x[1], x[2]),
            first_leg=td.first_point if td.first_point < 4 else None, on_patch=td.on_patch,
        )
        if self._all_legs_t is not None:
            p0, nv = self._all_legs_pos, self._all_legs_n
            d = (x[0] - p0[0], x[1] - p0[1], x[2] - p0[2])
            dn = d[0] * nv[0] + d[1] * nv[1] + d[2] * nv[2]
            out["slid_m"] = math.sqrt(max(0.0, d[0] ** 2 + d[1] ** 2 + d[2] ** 2 - dn * dn))
            out["all_legs_contact_time_s"] = self._all_legs_t
        out["landed_ok"] = bool(
            td.on_patch and contact4 and not self._tipped
            and td.attitude_error_rad < _OK_ATTITUDE_RAD
            and td.normal_speed_mps <= _OK_NORMAL_SPEED_M_S
            and out["slid_m"] < _OK_SLID_M)
        return out

    # ------------------------------------------------------------------ sensors
    def _snapshot(self) -> tuple[float, ...]:
        return (self.t_s, *self._x, *self._sf)  # _x is always the 13-float state

    def sense(self) -> SensorFrame:
        """What PX4's estimator would publish now (or ``sensor_latency_s`` ago), noise applied."""
        t, q, w, a, p, v, rng_m = self.sense_values()
        return SensorFrame(t_s=t, q_wxyz=np.array(q), rates_frd_rad_s=np.array(w),
                           acc_frd_m_s2=np.array(a), pos_ned_m=np.array(p), vel_ned_m_s=np.array(v),
                           range_m=rng_m)

    def sense_values(self) -> tuple:
        """:meth:`sense` as plain floats (same values, same noise draws): ``(t_s, q_wxyz, rates_frd,
        acc_frd, pos_ned, vel_ned, range_m)`` with 4- / 3-tuples."""
        snap = self._delay.get(self.t_s) if self._latency > 0 else self._snapshot()
        _t, pn, pe, pd, _vn, _ve, _vd, qw, qx, qy, qz = snap[:11]
        r = rotmat_from_quat(qw, qx, qy, qz)
        r11, r12, r13, r21, r22, r23, r31, r32, r33 = r
        bx, by, bz = self._rf
        on = pn + r11 * bx + r12 * by + r13 * bz
        oe = pe + r21 * bx + r22 * by + r23 * bz
        od = pd + r31 * bx + r32 * by + r33 * bz
        rng_true = self.world._raycast(on, oe, od, r13, r23, r33) + self.cfg.range_offset_m
        out = self._sensors.values(snap, rng_true, r)
        if self._multi:
            out = out[:6] + (self._extra_ranges(pn, pe, pd, r, out[6]),)
        return out

    def _extra_ranges(self, pn: float, pe: float, pd: float, r: tuple[float, ...], primary: float) -> float:
        """Readings of the extra rangefinders (and faults of all): sets ``last_ranges``, returns
        the primary's reading after its faults."""
        r11, r12, r13, r21, r22, r23, r31, r32, r33 = r
        cfg = self.cfg
        lo, hi = cfg.range_min_m, cfg.range_max_m
        faults = cfg.range_faults
        g = self._rng_rf
        readings = [(0, primary)]
        for (bx, by, bz), (ux, uy, uz), sid in self._rf_extra:
            dn = r11 * ux + r12 * uy + r13 * uz
            de = r21 * ux + r22 * uy + r23 * uz
            dd = r31 * ux + r32 * uy + r33 * uz
            t = self.world._raycast(pn + r11 * bx + r12 * by + r13 * bz, pe + r21 * bx + r22 * by + r23 * bz,
                                    pd + r31 * bx + r32 * by + r33 * bz, dn, de, dd) + cfg.range_offset_m
            if math.isfinite(t) and self._rf_std > 0.0:
                t += self._rf_std * float(g.standard_normal())
            readings.append((sid, t if lo <= t <= hi else math.nan))
        if faults.any:
            u = g.random((len(readings), 2)).tolist()
            readings = [(sid, apply_range_faults(v, faults, (a, b), lo, hi))
                        for (sid, v), (a, b) in zip(readings, u)]
        self.last_ranges = tuple(readings)
        return readings[0][1]
