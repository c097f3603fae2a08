"""Quadrotor airframe parameters: the paper's vehicle, landing gear, and the paper's mismatch preset.

Frames (see ``sitl/types.py``): body FRD, world NED. Body-frame positions in this module are relative
to the airframe's *geometric centre* (the body-frame origin: the rotor plane's centre). The true
centre of mass sits at ``com_offset_frd_m`` from it (zero for the nominal vehicle), and the plant's
state position is that of the true centre of mass.

Rotor layout '+' (``layout = "+"``, the default) as the paper's eq. (2): rotor 1 front (+x), 2 right
(+y), 3 back (-x), 4 left (-y), all at ``arm_length_m`` from the geometric centre, in its plane (z = 0).
Thrust of rotor i is ``T_i = thrust_coeff * w_i**2`` along body -z. Torques about the centre of mass
(FRD), in general ``tau_x = sum(-y_i T_i)``, ``tau_y = sum(x_i T_i)``, ``tau_z = sum(s_i d w_i**2)``
with ``s_i`` = :attr:`VehicleParams.rotor_yaw_sign` (+1: the rotor spins counter-clockwise seen from
above, its reaction torque on the body is clockwise seen from above = +z in FRD). For '+':

* roll  tau_x = l (T4 - T2)                                  (right side down is positive roll)
* pitch tau_y = l (T1 - T3)                                  (nose up is positive pitch)
* yaw   tau_z = drag_coeff (w1**2 + w3**2 - w2**2 - w4**2)   (nose right is positive yaw):
  rotors 1 and 3 spin counter-clockwise seen from above, rotors 2 and 4 clockwise.

Layout 'x' (``layout = "x"``) numbers the rotors as PX4's quadrotor X (airframe 4001 and SIH's
10040: ``CA_ROTOR0_PX/PY = (1, 1)``, ``CA_ROTOR1 = (-1, -1)``, ``CA_ROTOR2 = (1, -1)``,
``CA_ROTOR3 = (-1, 1)``, ``CA_ROTOR2_KM = CA_ROTOR3_KM = -0.05``, i.e. rotors 1 and 2 CCW): rotor 1
front-right, 2 back-left, 3 front-left, 4 back-right, each at ``arm_length_m`` from the geometric
centre along the diagonals (so the roll and pitch lever is ``l / sqrt(2)``, SIH's ``SIH_L_ROLL``):

* roll  tau_x = (l / sqrt 2) (T2 + T3 - T1 - T4)
* pitch tau_y = (l / sqrt 2) (T1 + T3 - T2 - T4)
* yaw   tau_z = drag_coeff (w1**2 + w2**2 - w3**2 - w4**2)

the same signs as SIH's ``generate_force_and_torques`` (``sih.cpp``: ``L_ROLL T_MAX (-u0 + u1 + u2
- u3)``, ``L_PITCH T_MAX (u0 - u1 + u2 - u3)``, ``Q_MAX (u0 + u1 - u2 - u3)``).

Motor command per rotor in [0, 1] is the fraction of that rotor's maximum thrust (thrust linear in the
command, PX4 ``THR_MDL_FAC = 0``), so the commanded rotor speed is ``w_max * sqrt(cmd)``.

Landing gear: four feet *under the arms*, foot i below rotor i, ``GEAR_RADIUS_M = 0.2`` m out from the
geometric centre along +x, +y, -x, -y and ``GEAR_DROP_M = 0.12`` m below it (body +z). Foot index
order equals rotor order (0 = front, 1 = right, 2 = back, 3 = left).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

GRAVITY_M_S2 = 9.80665  # m/s^2, standard gravity (acts along NED +z)

GEAR_RADIUS_M = 0.2  # m, horizontal distance of each foot from the geometric centre
GEAR_DROP_M = 0.12  # m, foot depth below the geometric centre along body +z

Vec3 = tuple[float, float, float]

LAYOUTS = ("+", "x")  # rotor layouts (see the module docstring)


def _vec3(value: object, name: str) -> Vec3:
    try:
        out = tuple(float(v) for v in value)  # type: ignore[union-attr]
    except TypeError as exc:
        raise ValueError(f"{name}: expected a 3-vector, got {value!r}") from exc
    if len(out) != 3:
        raise ValueError(f"{name}: expected 3 components instead of {len(out)}")
    if not all(math.isfinite(v) for v in out):
        raise ValueError(f"{name}: components must be finite, got {out}")
    return out  # type: ignore[return-value]


def _default_feet() -> tuple[Vec3, Vec3, Vec3, Vec3]:
    r, h = GEAR_RADIUS_M, GEAR_DROP_M
    return ((r, 0.0, h), (0.0, r, h), (-r, 0.0, h), (0.0, -r, h))


@dataclass(frozen=True)
class VehicleParams:
    """Rigid-body, rotor and landing-gear parameters of a '+' quadrotor (SI units).

    ``linear_drag_n_s_m`` may be given as a scalar (isotropic) or a body-axis 3-tuple; it is stored
    as a 3-tuple. Drag acts on the velocity relative to the air, in body axes.
    """

    mass_kg: float = 1.6  # kg
    arm_length_m: float = 0.28  # m, rotor hub distance from the geometric centre (paper's l)
    inertia_kg_m2: Vec3 = (0.0387, 0.0351, 0.0563)  # kg m^2, diagonal (Ix, Iy, Iz) about the CoM
    thrust_coeff: float = 4.109e-5  # N/(rad/s)^2, paper's b: T_i = b w_i^2
    drag_coeff: float = 6.0327e-7  # N m/(rad/s)^2, paper's d: rotor reaction torque d w_i^2
    rotor_speed_max_rad_s: float = 417.0  # rad/s, speed at command 1 (hover at ~55 % thrust)
    rotor_speed_min_rad_s: float = 0.0  # rad/s, lower speed clamp (0 = motors can stop)
    motor_tau_s: float = 0.025  # s, first-order motor (rotor speed) time constant
    linear_drag_n_s_m: Vec3 | float = (0.3, 0.3, 0.5)  # N s/m, body-axis linear drag coefficients
    com_offset_frd_m: Vec3 = (0.0, 0.0, 0.0)  # m, true CoM relative to the geometric centre, FRD
    # m, foot contact points rel. the geometric centre, FRD (order: front, right, back, left)
    gear_feet_frd_m: tuple[Vec3, Vec3, Vec3, Vec3] = field(default_factory=_default_feet)
    rangefinder_pos_frd_m: Vec3 = (0.0, 0.0, 0.05)  # m, mount rel. the geometric centre, FRD; looks along +z
    rotor_radius_m: float = 0.12  # m, rotor radius (ground-effect model)
    layout: str = "+"  # rotor layout: "+" (paper, eq. 2) or "x" (PX4 quadrotor X numbering); see module docstring

    def __post_init__(self) -> None:
        if self.layout not in LAYOUTS:
            raise ValueError(f"layout: expected one of {LAYOUTS}, got {self.layout!r}")
        for name in ("mass_kg", "arm_length_m", "thrust_coeff", "drag_coeff", "rotor_speed_max_rad_s",
                     "motor_tau_s", "rotor_radius_m"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name}: expected a finite positive number, got {v!r}")
        if not (0.0 <= self.rotor_speed_min_rad_s < self.rotor_speed_max_rad_s):
            raise ValueError(f"rotor_speed_min_rad_s: expected in [0, {self.rotor_speed_max_rad_s}), "
                             f"got {self.rotor_speed_min_rad_s!r}")
        inertia = _vec3(self.inertia_kg_m2, "inertia_kg_m2")
        if min(inertia) <= 0:
            raise ValueError(f"inertia_kg_m2: expected positive diagonal, got {inertia}")
        object.__setattr__(self, "inertia_kg_m2", inertia)
        drag = self.linear_drag_n_s_m
        drag = (float(drag),) * 3 if isinstance(drag, (int, float)) else _vec3(drag, "linear_drag_n_s_m")
        if min(drag) < 0:
            raise ValueError(f"linear_drag_n_s_m: expected non-negative, got {drag}")
        object.__setattr__(self, "linear_drag_n_s_m", drag)
        object.__setattr__(self, "com_offset_frd_m", _vec3(self.com_offset_frd_m, "com_offset_frd_m"))
        object.__setattr__(self, "rangefinder_pos_frd_m",
                           _vec3(self.rangefinder_pos_frd_m, "rangefinder_pos_frd_m"))
        feet = tuple(_vec3(f, f"gear_feet_frd_m[{i}]") for i, f in enumerate(self.gear_feet_frd_m))
        if len(feet) != 4:
            raise ValueError(f"gear_feet_frd_m: expected 4 feet instead of {len(feet)}")
        object.__setattr__(self, "gear_feet_frd_m", feet)

    @property
    def max_rotor_thrust_n(self) -> float:
        """Thrust of one rotor at full command (N)."""
        return self.thrust_coeff * self.rotor_speed_max_rad_s ** 2

    @property
    def max_total_thrust_n(self) -> float:
        """Collective thrust with all four rotors at full command (N)."""
        return 4.0 * self.max_rotor_thrust_n

    @property
    def hover_thrust_norm(self) -> float:
        """Normalised collective thrust (= per-rotor command) that balances gravity, m g / T_max."""
        return self.mass_kg * GRAVITY_M_S2 / self.max_total_thrust_n

    @property
    def hover_rotor_speed_rad_s(self) -> float:
        """Rotor speed at which four equal rotors balance gravity (rad/s)."""
        return math.sqrt(self.mass_kg * GRAVITY_M_S2 / (4.0 * self.thrust_coeff))

    @property
    def rotor_pos_frd_m(self) -> tuple[Vec3, Vec3, Vec3, Vec3]:
        """Rotor hub positions rel. the geometric centre, FRD (rotors 1..4; '+': front, right, back,
        left; 'x': front-right, back-left, front-left, back-right as PX4 numbers them)."""
        a = self.arm_length_m
        if self.layout == "x":
            c = a / math.sqrt(2.0)
            return ((c, c, 0.0), (-c, -c, 0.0), (c, -c, 0.0), (-c, c, 0.0))
        return ((a, 0.0, 0.0), (0.0, a, 0.0), (-a, 0.0, 0.0), (0.0, -a, 0.0))

    @property
    def rotor_yaw_sign(self) -> tuple[float, float, float, float]:
        """Sign of each rotor's reaction torque about body +z (+1 = spins counter-clockwise seen from
        above; PX4's sign of ``CA_ROTORn_KM``): '+' rotors 1, 3 and 'x' rotors 1, 2."""
        return (1.0, 1.0, -1.0, -1.0) if self.layout == "x" else (1.0, -1.0, 1.0, -1.0)

    def torque_matrix(self, com_frd_m: Vec3 | None = None) -> tuple[tuple[float, ...], ...]:
        """Body torque (roll, pitch, yaw; N m) per unit motor command of each rotor (rows x 4 rotors):
        levers about ``com_frd_m`` (default: this vehicle's true CoM), full-command thrust
        ``T_max`` and reaction torque ``(d / b) T_max``."""
        cx, cy, _cz = self.com_offset_frd_m if com_frd_m is None else com_frd_m
        t_max = self.max_rotor_thrust_n
        kq = self.drag_coeff / self.thrust_coeff
        pos, sign = self.rotor_pos_frd_m, self.rotor_yaw_sign
        return (tuple(-(y - cy) * t_max for (_x, y, _z) in pos),
                tuple((x - cx) * t_max for (x, _y, _z) in pos),
                tuple(s * kq * t_max for s in sign))


def paper_vehicle() -> VehicleParams:
    """The paper's airframe (Sec. IV-A): m = 1.6 kg, l = 0.28 m, Ix/Iy/Iz, b, d; gear as documented above."""
    return VehicleParams()


MISMATCH_COM_OFFSET_FRD_M: Vec3 = (0.0, 0.005, 0.0)  # m, paper-mismatch CoM shift: 5 mm to the right (+y)


def mismatch_paper(nominal: VehicleParams) -> VehicleParams:
    """The true plant for the paper's robustness case, from the nominal one the companion is told.

    Mass +20 %, inertia -15 % (every axis), thrust coefficient -10 %, and the centre of mass shifted
    5 mm to the right (body +y) of the nominal one: with equal rotor thrusts the vehicle then rolls
    right (positive roll torque m g * 5 mm ~ 0.09 N m). Rotor drag coefficient, limits, gear and
    rangefinder mount are unchanged.
    """
    com = tuple(c + dc for c, dc in zip(nominal.com_offset_frd_m, MISMATCH_COM_OFFSET_FRD_M))
    return replace(
        nominal,
        mass_kg=nominal.mass_kg * 1.2,
        inertia_kg_m2=tuple(i * 0.85 for i in nominal.inertia_kg_m2),  # type: ignore[arg-type]
        thrust_coeff=nominal.thrust_coeff * 0.9,
        com_offset_frd_m=com,  # type: ignore[arg-type]
    )


def px4_torque_acc_per_unit(vehicle: VehicleParams) -> tuple[float, float, float]:
    """Angular acceleration (roll, pitch, yaw; rad/s^2) that one unit of PX4's normalised torque
    gives ``vehicle``, were its mix normalised as PX4 normalises it.

    PX4 (``ControlAllocationPseudoInverse::updateControlAllocationMatrixScale``, ``MC_AIRMODE`` any)
    scales the pseudo-inverse's roll and pitch columns so that their squared norm over the rotors
    that take part is half their count (one scale for both, the larger), and the yaw column so that
    its largest entry is 1. Since effectiveness x mix = identity, one unit of normalised torque is
    then ``1 / scale`` N m. This is the value to put into the SITL's ``SIM_TQ_ACC_RP`` /
    ``SIM_TQ_ACC_Y`` for an airframe flown with PX4's gains as PX4 would fly it (the paper
    airframe's defaults 120 / 30 are a stand-in for PX4's Iris SITL instead: its own
    normalisation gives 73 / 7.5).
    """
    eff = np.zeros((4, 4))
    eff[:3] = vehicle.torque_matrix(com_frd_m=(0.0, 0.0, 0.0))
    eff[3] = vehicle.max_rotor_thrust_n
    mix = np.linalg.pinv(eff)

    def rp_scale(col: np.ndarray) -> float:
        used = np.abs(col) > 1e-6 * np.max(np.abs(col))
        return float(math.sqrt(float(col @ col) / (int(used.sum()) / 2.0)))

    s_rp = max(rp_scale(mix[:, 0]), rp_scale(mix[:, 1]))
    s_y = float(np.max(mix[:, 2]))
    ix, iy, iz = vehicle.inertia_kg_m2
    return (1.0 / s_rp / ix, 1.0 / s_rp / iy, 1.0 / s_y / iz)
