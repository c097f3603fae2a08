"""PX4 parameter store of the SITL autopilot: PX4 names, PX4 defaults, INT32 / REAL32 types.

Values drive behaviour: the commander, land detector, position/attitude/rate controllers read them
(they re-read their cached copies whenever :attr:`ParamStore.version` changes, i.e. after every
``PARAM_SET``), so a ``PARAM_SET COM_OF_LOSS_T 0.3`` changes the offboard-loss timeout at once.

Types follow PX4: every parameter is ``INT32`` (6) or ``REAL32`` (9). On the wire PX4 encodes
*byte-wise* (``MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE``): the 4 bytes of an INT32 are copied
into the float ``param_value`` (:func:`wire_encode` / :func:`wire_decode`).

PX4 does not enforce a parameter's min/max on ``PARAM_SET``; neither does this store (it only
refuses non-finite REAL32 values and non-integral INT32 values). The ``min``/``max`` kept per
parameter are documentation.

Defaults are PX4's (``src/modules/*/..._params.c`` / ``module.yaml``, v1.14-main), except:
``MPC_THR_HOVER`` defaults to the nominal vehicle's hover thrust, ``SYS_AUTOSTART`` names a '+'
quad airframe (5001), and the ``SIM_*`` parameters belong to this SITL only. Parameters marked
``modeled=False`` exist so a QGC/companion parameter check finds them, but change nothing here.
"""

from __future__ import annotations

import logging
import math
import os
import struct
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

from mavcommon.params_file import parse_params_file

__all__ = [
    "INT32", "REAL32", "ParamDef", "PARAM_DEFS", "ParamStore", "ParamError", "UnknownParamError",
    "wire_encode", "wire_decode",
]

log = logging.getLogger(__name__)

INT32 = 6  # MAV_PARAM_TYPE_INT32
REAL32 = 9  # MAV_PARAM_TYPE_REAL32


class ParamError(ValueError):
    """A parameter value is not acceptable (wrong type, not finite, not integral)."""


class UnknownParamError(ParamError, KeyError):
    """No parameter of that name exists in this autopilot."""

    def __str__(self) -> str:  # KeyError quotes its message; keep it readable
        return str(self.args[0]) if self.args else ""


@dataclass(frozen=True, slots=True)
class ParamDef:
    """One PX4 parameter: name (<= 16 chars), default, MAV_PARAM_TYPE, unit, one-line doc."""

    name: str
    default: int | float
    type: int
    unit: str = ""
    doc: str = ""
    min: float | None = None
    max: float | None = None
    modeled: bool = True

    def __post_init__(self) -> None:
        if not (1 <= len(self.name) <= 16):
            raise ValueError(f"parameter name {self.name!r}: expected 1..16 characters")
        if self.type not in (INT32, REAL32):
            raise ValueError(f"{self.name}: type {self.type} is neither INT32 (6) nor REAL32 (9)")


def _f32(x: float) -> float:
    return struct.unpack("<f", struct.pack("<f", x))[0]


def _r(name: str, default: float, unit: str = "", doc: str = "", lo: float | None = None,
       hi: float | None = None, modeled: bool = True) -> ParamDef:
    return ParamDef(name, _f32(float(default)), REAL32, unit, doc, lo, hi, modeled)


def _i(name: str, default: int, unit: str = "", doc: str = "", lo: float | None = None,
       hi: float | None = None, modeled: bool = True) -> ParamDef:
    return ParamDef(name, int(default), INT32, unit, doc, lo, hi, modeled)


#: Hover thrust used for MPC_THR_HOVER when no vehicle is given (PX4's own default).
PX4_DEFAULT_HOVER_THRUST = 0.5

PARAM_DEFS: tuple[ParamDef, ...] = (
    # --- commander: arming, failsafe, modes -----------------------------------------------------
    _r("COM_OF_LOSS_T", 1.0, "s", "offboard signal considered lost after this time", 0, 60),
    _i("COM_OBL_RC_ACT", 0, "", "offboard loss action: 0 Position, 1 Altitude, 2 Stabilized, "
       "3 Return, 4 Land, 5 Hold, 6 Terminate, 7 Disarm", 0, 7),
    _r("COM_DISARM_LAND", 2.0, "s", "auto-disarm this long after landing (<= 0 disables)", -1, 20),
    _r("COM_DISARM_PRFLT", 10.0, "s", "auto-disarm if no takeoff this long after arming (<= 0 off)",
       -1, 20),
    _i("COM_RC_IN_MODE", 0, "", "manual control source; 4 = stick input disabled (no manual "
       "control: manual modes unavailable, manual fallbacks use NAV_RCL_ACT)", 0, 4),
    _r("COM_RC_LOSS_T", 0.5, "s", "manual control loss timeout", 0, 35, modeled=False),
    _i("COM_RCL_EXCEPT", 0, "", "RC loss exceptions bitmask (4 = Offboard)", 0, 31, modeled=False),
    _i("COM_ARM_WO_GPS", 1, "", "allow arming without GPS", 0, 2, modeled=False),
    _r("COM_FAIL_ACT_T", 5.0, "s", "failsafe reaction delay (not modeled: reactions are immediate)",
       0, 25, modeled=False),
    _i("NAV_RCL_ACT", 2, "", "manual-control loss action: 0 Disabled (-> Land), 1 Hold, 2 Return, "
       "3 Land, 5 Terminate, 6 Disarm", 0, 6),
    _i("NAV_DLL_ACT", 0, "", "GCS data link loss action", 0, 6, modeled=False),
    _r("NAV_MC_ALT_RAD", 0.8, "m", "altitude acceptance radius (takeoff complete)", 0.05, 200),
    # --- MAVLink / system ---------------------------------------------------------------------
    _i("MAV_SYS_ID", 1, "", "MAVLink system id (this SITL always uses 1)", 1, 250, modeled=False),
    _i("MAV_COMP_ID", 1, "", "MAVLink component id (always 1)", 1, 250, modeled=False),
    _i("MAV_TYPE", 2, "", "MAV_TYPE reported in HEARTBEAT (2 = quadrotor)", 0, 22, modeled=False),
    _i("MAV_FWDEXTSP", 1, "", "forward external setpoint messages (0 = SET_ATTITUDE_TARGET ignored)",
       0, 1),
    _i("MAV_0_CONFIG", 101, "", "serial port of MAVLink instance 0", modeled=False),
    _i("MAV_0_MODE", 0, "", "mode of MAVLink instance 0", modeled=False),
    _i("MAV_0_RATE", 1200, "B/s", "data rate of MAVLink instance 0", modeled=False),
    _i("MAV_1_CONFIG", 0, "", "serial port of MAVLink instance 1 (102 = TELEM2)", modeled=False),
    _i("MAV_1_MODE", 2, "", "mode of MAVLink instance 1 (2 = Onboard)", modeled=False),
    _i("MAV_1_RATE", 0, "B/s", "data rate of MAVLink instance 1 (0 = half the baud rate)",
       modeled=False),
    _i("MAV_1_FORWARD", 0, "", "forward messages of instance 1", modeled=False),
    _i("SER_TEL2_BAUD", 921600, "", "TELEM2 baud rate", modeled=False),
    _i("SYS_AUTOSTART", 5001, "", "airframe (5001 = generic quad '+')", modeled=False),
    _i("SYS_HAS_MAG", 1, "", "magnetometer present", modeled=False),
    _i("CA_ROTOR_COUNT", 4, "", "rotor count of the control allocator", modeled=False),
    _i("CA_AIRFRAME", 0, "", "control allocation airframe (0 = multirotor)", modeled=False),
    # --- multicopter position control ------------------------------------------------------------
    _r("MPC_THR_HOVER", PX4_DEFAULT_HOVER_THRUST, "norm", "hover thrust (default here: the nominal "
       "vehicle's m g / T_max)", 0.1, 0.8),
    _i("MPC_USE_HTE", 1, "", "hover thrust estimator (not modeled: the velocity integrator absorbs "
       "hover-thrust errors)", 0, 1, modeled=False),
    _r("MPC_THR_MIN", 0.12, "norm", "minimum collective thrust in position/altitude control", 0.05,
       1),
    _r("MPC_THR_MAX", 1.0, "norm", "maximum collective thrust in position/altitude control", 0, 1),
    _r("MPC_MANTHR_MIN", 0.08, "norm", "minimum manual thrust (rate-mode land detector threshold "
       "is this + 0.01)", 0, 1),
    _r("MPC_THR_XY_MARG", 0.3, "norm", "horizontal thrust margin kept when prioritising vertical",
       0, 0.5),
    _r("MPC_XY_P", 0.95, "1/s", "horizontal position gain", 0, 2),
    _r("MPC_Z_P", 1.0, "1/s", "vertical position gain", 0, 2),
    _r("MPC_XY_VEL_P_ACC", 1.8, "1/s", "horizontal velocity P gain (acceleration per m/s)", 1.2, 5),
    _r("MPC_XY_VEL_I_ACC", 0.4, "1/s^2", "horizontal velocity I gain", 0, 60),
    _r("MPC_XY_VEL_D_ACC", 0.2, "", "horizontal velocity D gain", 0.1, 2),
    _r("MPC_Z_VEL_P_ACC", 4.0, "1/s", "vertical velocity P gain", 2, 15),
    _r("MPC_Z_VEL_I_ACC", 2.0, "1/s^2", "vertical velocity I gain", 0.2, 3),
    _r("MPC_Z_VEL_D_ACC", 0.0, "", "vertical velocity D gain", 0, 2),
    _r("MPC_XY_VEL_MAX", 12.0, "m/s", "maximum horizontal velocity", 0, 20),
    _r("MPC_XY_CRUISE", 5.0, "m/s", "horizontal cruise speed in auto modes (RTL)", 3, 20),
    _r("MPC_Z_VEL_MAX_UP", 3.0, "m/s", "maximum climb rate", 0.5, 8),
    _r("MPC_Z_VEL_MAX_DN", 1.5, "m/s", "maximum descent rate", 0.5, 4),
    _r("MPC_TILTMAX_AIR", 45.0, "deg", "maximum tilt in position control", 20, 89),
    _r("MPC_LAND_SPEED", 0.7, "m/s", "landing descent rate (below MPC_LAND_ALT2)", 0.6, 10),
    _r("MPC_LAND_ALT1", 10.0, "m", "above this the landing descends at MPC_Z_VEL_MAX_DN", 0, 122),
    _r("MPC_LAND_ALT2", 5.0, "m", "below this the landing descends at MPC_LAND_SPEED", 0, 122),
    _r("MPC_TKO_SPEED", 1.5, "m/s", "takeoff climb rate", 1, 5),
    _r("MPC_TKO_RAMP_T", 3.0, "s", "takeoff climb-rate ramp time", 0, 5),
    _r("MPC_VELD_LP", 5.0, "Hz", "low-pass cutoff of the velocity derivative (D term)", 0, 10),
    _r("MIS_TAKEOFF_ALT", 2.5, "m", "takeoff altitude above home", 0, 80),
    _r("RTL_RETURN_ALT", 60.0, "m", "return altitude above home", 0, 150),
    # --- multicopter attitude control ------------------------------------------------------------
    _r("MC_ROLL_P", 6.5, "1/s", "roll attitude gain", 0, 12),
    _r("MC_PITCH_P", 6.5, "1/s", "pitch attitude gain", 0, 12),
    _r("MC_YAW_P", 2.8, "1/s", "yaw attitude gain", 0, 5),
    _r("MC_YAW_WEIGHT", 0.4, "", "yaw weight in the reduced-attitude controller", 0, 1),
    _r("MC_ROLLRATE_MAX", 220.0, "deg/s", "roll rate limit of the attitude controller", 0, 1800),
    _r("MC_PITCHRATE_MAX", 220.0, "deg/s", "pitch rate limit of the attitude controller", 0, 1800),
    _r("MC_YAWRATE_MAX", 200.0, "deg/s", "yaw rate limit of the attitude controller", 0, 1800),
    # --- multicopter rate control -------------------------------------------------------------
    _r("MC_ROLLRATE_P", 0.15, "", "roll rate P gain", 0.01, 0.5),
    _r("MC_ROLLRATE_I", 0.2, "", "roll rate I gain", 0, 1),
    _r("MC_ROLLRATE_D", 0.003, "", "roll rate D gain (on the measured angular acceleration)", 0,
       0.01),
    _r("MC_ROLLRATE_FF", 0.0, "", "roll rate feed-forward", 0, 0.1),
    _r("MC_ROLLRATE_K", 1.0, "", "roll rate controller gain (multiplies P, I, D)", 0.01, 5),
    _r("MC_RR_INT_LIM", 0.3, "", "roll rate integrator limit", 0, 1),
    _r("MC_PITCHRATE_P", 0.15, "", "pitch rate P gain", 0.01, 0.6),
    _r("MC_PITCHRATE_I", 0.2, "", "pitch rate I gain", 0, 1),
    _r("MC_PITCHRATE_D", 0.003, "", "pitch rate D gain", 0, 0.01),
    _r("MC_PITCHRATE_FF", 0.0, "", "pitch rate feed-forward", 0, 0.1),
    _r("MC_PITCHRATE_K", 1.0, "", "pitch rate controller gain", 0.01, 5),
    _r("MC_PR_INT_LIM", 0.3, "", "pitch rate integrator limit", 0, 1),
    _r("MC_YAWRATE_P", 0.2, "", "yaw rate P gain", 0, 0.6),
    _r("MC_YAWRATE_I", 0.1, "", "yaw rate I gain", 0, 1),
    _r("MC_YAWRATE_D", 0.0, "", "yaw rate D gain", 0, 0.01),
    _r("MC_YAWRATE_FF", 0.0, "", "yaw rate feed-forward", 0, 0.1),
    _r("MC_YAWRATE_K", 1.0, "", "yaw rate controller gain", 0, 5),
    _r("MC_YR_INT_LIM", 0.3, "", "yaw rate integrator limit", 0, 1),
    _r("MC_YAW_TQ_CUTOFF", 2.0, "Hz", "low-pass cutoff of the yaw torque output", 0, 10),
    _i("MC_AIRMODE", 0, "", "airmode (only 0 = disabled is modeled)", 0, 2),
    _i("MC_BAT_SCALE_EN", 0, "", "battery scaling of the rate controller output", 0, 1,
       modeled=False),
    _r("THR_MDL_FAC", 0.0, "", "thrust model factor: rel_thrust = f s^2 + (1 - f) s", 0, 1),
    # --- sensors ------------------------------------------------------------------------------
    _r("IMU_GYRO_CUTOFF", 40.0, "Hz", "gyro low-pass (2nd-order Butterworth) for control", 0, 1000),
    _r("IMU_DGYRO_CUTOFF", 30.0, "Hz", "angular-acceleration low-pass for the rate D term", 0, 1000),
    _i("IMU_GYRO_RATEMAX", 400, "Hz", "rate-loop rate; the loop period is the physics step "
       "multiple nearest to 1/IMU_GYRO_RATEMAX (400 Hz -> 2 ms at a 1 ms step)", 100, 2000),
    # --- land detector ------------------------------------------------------------------------
    # (the parameters current PX4 main has: land_detector_params_mc.yaml and the SIH build's
    # `param show LNDMC*`. LNDMC_TRIG_TIME was removed by PX4 PR #25251 (its 1 s default is now
    # fixed, sitl.land_detector); LNDMC_ALT_MAX, LNDMC_FFALL_THR/_TTRI no longer exist either)
    _r("LNDMC_Z_VEL_MAX", 0.25, "m/s", "max vertical speed when landed (PX4 lowers it to "
       "MPC_LAND_SPEED if above)", 0, 10),
    _r("LNDMC_XY_VEL_MAX", 1.5, "m/s", "max horizontal speed when landed", 0, 10),
    _r("LNDMC_ROT_MAX", 20.0, "deg/s", "max roll/pitch rate when landed", 0.1, 180),
    _r("LNDMC_ALT_GND", 2.0, "m", "height below which ground effect disturbs the baro (-1: none)",
       -1, 10000, modeled=False),
    # --- estimator / rangefinder (reported for parameter checks only) --------------------------
    _i("EKF2_HGT_REF", 1, "", "height reference: 0 baro, 1 GPS, 2 range, 3 vision", 0, 3,
       modeled=False),
    _i("EKF2_RNG_CTRL", 1, "", "rangefinder use: 0 off, 1 conditional, 2 always", 0, 2,
       modeled=False),
    _r("EKF2_RNG_A_HMAX", 5.0, "m", "max height for conditional range aiding", 1, 10, modeled=False),
    _r("EKF2_RNG_A_VMAX", 1.0, "m/s", "max speed for conditional range aiding", 0.1, 2,
       modeled=False),
    _r("EKF2_RNG_DELAY", 5.0, "ms", "rangefinder delay", 0, 300, modeled=False),
    _r("EKF2_RNG_NOISE", 0.05, "m", "rangefinder noise", 0.01, 1, modeled=False),
    _r("EKF2_RNG_SFE", 0.01, "m/m", "rangefinder range-dependent noise", 0, 0.2, modeled=False),
    _r("EKF2_RNG_GATE", 5.0, "SD", "rangefinder innovation gate", 1, 10, modeled=False),
    _r("EKF2_RNG_PITCH", 0.0, "rad", "rangefinder pitch offset", -0.75, 0.75, modeled=False),
    _r("EKF2_MIN_RNG", 0.1, "m", "expected rangefinder reading on ground", 0.01, 1, modeled=False),
    _r("EKF2_RNG_POS_X", 0.0, "m", "rangefinder position, body x", -10, 10, modeled=False),
    _r("EKF2_RNG_POS_Y", 0.0, "m", "rangefinder position, body y", -10, 10, modeled=False),
    _r("EKF2_RNG_POS_Z", 0.0, "m", "rangefinder position, body z", -10, 10, modeled=False),
    _i("EKF2_BARO_CTRL", 1, "", "barometer height fusion: 0 off, 1 on", 0, 1, modeled=False),
    # --- battery ------------------------------------------------------------------------------
    _i("BAT1_N_CELLS", 4, "", "battery cells in series", 1, 14),
    _r("BAT1_CAPACITY", 5000.0, "mAh", "battery capacity", -1, 100000),
    _r("BAT1_V_CHARGED", 4.05, "V", "cell voltage when full", 0, 5),
    _r("BAT1_V_EMPTY", 3.6, "V", "cell voltage when empty", 0, 5),
    # --- this SITL only ---------------------------------------------------------------------------
    _r("SIM_TQ_ACC_RP", 120.0, "rad/s^2", "SITL: roll/pitch angular acceleration per unit "
       "normalised torque (sets the rate-loop bandwidth; see sitl.rate_control)", 1, 2000),
    _r("SIM_TQ_ACC_Y", 30.0, "rad/s^2", "SITL: yaw angular acceleration per unit normalised torque",
       1, 2000),
)

_DEFS_BY_NAME: dict[str, ParamDef] = {d.name: d for d in PARAM_DEFS}
if len(_DEFS_BY_NAME) != len(PARAM_DEFS):  # pragma: no cover - guards the table above
    raise RuntimeError("duplicate parameter names in PARAM_DEFS")


def wire_encode(value: int | float, ptype: int) -> float:
    """``param_value`` field for a value (byte-wise: INT32 bits copied into the float32)."""
    if ptype == INT32:
        return struct.unpack("<f", struct.pack("<i", int(value)))[0]
    return _f32(float(value))


def wire_decode(f: float, ptype: int) -> int | float:
    """Inverse of :func:`wire_encode`; raises :class:`ParamError` if ``f`` is not a float32."""
    try:
        raw = struct.pack("<f", float(f))
    except (OverflowError, TypeError, ValueError) as exc:
        raise ParamError(f"param_value {f!r} is not a float32") from exc
    if ptype == INT32:
        return struct.unpack("<i", raw)[0]
    return struct.unpack("<f", raw)[0]


class ParamStore:
    """The autopilot's parameters (PX4 names and defaults), indexed alphabetically as PX4 lists them.

    Parameters
    ----------
    hover_thrust_norm : float, optional
        Default for ``MPC_THR_HOVER`` (the nominal vehicle's hover thrust); PX4's 0.5 if None.
    overrides : mapping, optional
        ``name -> value`` applied after the defaults (unknown names raise).

    Raises
    ------
    UnknownParamError, ParamError
        From ``overrides``.
    """

    def __init__(self, hover_thrust_norm: float | None = None,
                 overrides: Mapping[str, int | float] | None = None) -> None:
        self._values: dict[str, int | float] = {d.name: d.default for d in PARAM_DEFS}
        if hover_thrust_norm is not None:
            if not (math.isfinite(hover_thrust_norm) and 0.0 < hover_thrust_norm < 1.0):
                raise ParamError(f"hover_thrust_norm: expected in (0, 1), got {hover_thrust_norm!r}")
            self._values["MPC_THR_HOVER"] = _f32(float(hover_thrust_norm))
        self._defaults = dict(self._values)
        self._names = sorted(self._values)
        self._index = {n: i for i, n in enumerate(self._names)}
        self.version = 0  #: incremented on every change; consumers re-read their caches on change
        if overrides:
            for name, value in overrides.items():
                self.set(name, value)

    # --- lookup ---------------------------------------------------------------------------------
    def __contains__(self, name: object) -> bool:
        return name in self._values

    def __getitem__(self, name: str) -> int | float:
        try:
            return self._values[name]
        except KeyError:
            raise UnknownParamError(f"unknown parameter {name!r}") from None

    def __len__(self) -> int:
        return len(self._names)

    def get(self, name: str, default: int | float | None = None) -> int | float | None:
        return self._values.get(name, default)

    def type_of(self, name: str) -> int:
        """MAV_PARAM_TYPE of ``name`` (6 INT32 or 9 REAL32)."""
        try:
            return _DEFS_BY_NAME[name].type
        except KeyError:
            raise UnknownParamError(f"unknown parameter {name!r}") from None

    def definition(self, name: str) -> ParamDef:
        try:
            return _DEFS_BY_NAME[name]
        except KeyError:
            raise UnknownParamError(f"unknown parameter {name!r}") from None

    def default_of(self, name: str) -> int | float:
        return self._defaults[name]

    def names(self) -> list[str]:
        """All names in PARAM_VALUE index order (alphabetical)."""
        return list(self._names)

    def index_of(self, name: str) -> int:
        try:
            return self._index[name]
        except KeyError:
            raise UnknownParamError(f"unknown parameter {name!r}") from None

    def name_at(self, index: int) -> str:
        if not 0 <= index < len(self._names):
            raise UnknownParamError(f"parameter index {index} out of range 0..{len(self._names) - 1}")
        return self._names[index]

    def as_dict(self) -> dict[str, int | float]:
        return dict(self._values)

    # --- change ---------------------------------------------------------------------------------
    def set(self, name: str, value: int | float) -> int | float:
        """Set ``name``; returns the stored value (INT32 as int, REAL32 rounded to float32).

        Raises
        ------
        UnknownParamError
            ``name`` does not exist.
        ParamError
            INT32 given a non-integral value, REAL32 a non-finite one, or not a number.
        """
        ptype = self.type_of(name)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ParamError(f"{name}: expected a number, got {value!r}")
        if ptype == INT32:
            if isinstance(value, float):
                if not (math.isfinite(value) and value.is_integer()):
                    raise ParamError(f"{name} is INT32: expected an integral value, got {value!r}")
                value = int(value)
            if not -(2 ** 31) <= value < 2 ** 31:
                raise ParamError(f"{name} is INT32: {value} out of range")
            stored: int | float = int(value)
        else:
            fv = float(value)
            if not math.isfinite(fv) or abs(fv) > 3.4028234663852886e38:
                raise ParamError(f"{name} is REAL32: expected a finite float32, got {value!r}")
            stored = _f32(fv)
        if self._values[name] != stored or type(self._values[name]) is not type(stored):
            self._values[name] = stored
            self.version += 1
            log.debug("param %s = %r", name, stored)
        return stored

    def wire_value(self, name: str) -> float:
        """The value as PARAM_VALUE carries it (byte-wise)."""
        return wire_encode(self[name], self.type_of(name))

    def set_from_wire(self, name: str, param_value: float, param_type: int) -> int | float:
        """Apply a PARAM_SET as PX4 does: the types must match, then decode byte-wise and set.

        Raises
        ------
        UnknownParamError
            ``name`` does not exist.
        ParamError
            ``param_type`` differs from the parameter's type, or the value is not acceptable.
        """
        ptype = self.type_of(name)
        if param_type != ptype:
            raise ParamError(f"{name}: param types mismatch (sent {param_type}, is {ptype})")
        return self.set(name, wire_decode(param_value, ptype))

    def reset_to_defaults(self) -> None:
        self._values = dict(self._defaults)
        self.version += 1

    def load_entries(self, entries: Iterable[object], sysid: int = 1, compid: int = 1
                     ) -> tuple[int, list[str]]:
        """Apply parameter rows (objects with ``sysid, compid, name, value, type``).

        Rows for another system/component are skipped; rows whose name is unknown or whose type
        differs from ours are skipped and returned (PX4/QGC behave the same: "parameter not
        loaded"). Returns ``(applied_count, skipped_descriptions)``.
        """
        applied, skipped = 0, []
        for e in entries:
            name = getattr(e, "name")
            if getattr(e, "sysid", sysid) != sysid or getattr(e, "compid", compid) != compid:
                skipped.append(f"{name}: for {getattr(e, 'sysid')}/{getattr(e, 'compid')}")
                continue
            if name not in self._values:
                skipped.append(f"{name}: unknown parameter")
                continue
            etype = getattr(e, "type")
            if etype != self.type_of(name):
                skipped.append(f"{name}: type {etype} differs from {self.type_of(name)}")
                continue
            try:
                self.set(name, getattr(e, "value"))
            except ParamError as exc:
                skipped.append(f"{name}: {exc}")
                continue
            applied += 1
        for s in skipped:
            log.warning("params: skipped %s", s)
        return applied, skipped

    def load_file(self, path: str | os.PathLike[str]) -> tuple[int, list[str]]:
        """Load a QGC/PX4 ``.params`` text file (parsed by :mod:`mavcommon.params_file`)."""
        return self.load_entries(parse_params_file(path))
