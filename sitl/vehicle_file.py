"""Vehicle files: the SITL's true airframe and its PX4 parameters, in TOML.

A vehicle file describes one quadrotor as its owner measures it (``sitl/vehicles/*.toml`` are the
shipped examples, reachable by their short name: ``sitl --vehicle sih_quadx``)::

    name = "nominal"                    # -, short name (reported with the results)
    description = "..."                 # -, optional free text

    [body]
    mass_kg = 1.6                       # kg
    inertia_kg_m2 = [Ix, Iy, Iz]        # kg m^2, principal moments about the CoM
    com_offset_frd_m = [x, y, z]        # m, CoM rel. the geometric centre (rotor-plane centre), FRD
    linear_drag_n_s_m = [dx, dy, dz]    # N s/m, body-axis linear drag (or one number: isotropic)

    [rotors]
    layout = "+"                        # "+" (paper) or "x" (PX4 quadrotor X numbering)
    arm_length_m = 0.28                 # m, rotor hub distance from the geometric centre
    rotor_radius_m = 0.12               # m, propeller radius
    thrust_coeff = 4.109e-5             # N/(rad/s)^2, T = b w^2 per rotor
    drag_coeff = 6.0327e-7              # N m/(rad/s)^2, reaction torque Q = d w^2 per rotor
    rotor_speed_max_rad_s = 417.0       # rad/s, rotor speed at full command
    rotor_speed_min_rad_s = 0.0         # rad/s, lowest rotor speed when armed
    motor_tau_s = 0.025                 # s, first-order time constant of the rotor speed

    [gear]
    feet_frd_m = [[x, y, z], ...]       # m, the 4 feet's contact points rel. the geometric centre, FRD

    [rangefinder]
    pos_frd_m = [x, y, z]               # m, downward rangefinder mount rel. the geometric centre, FRD

    [px4]                               # optional: PX4 parameters of this airframe (name = value)
    MPC_THR_HOVER = 0.55

Every key of ``[body]``, ``[rotors]``, ``[gear]`` and ``[rangefinder]`` is required (a missing
one is an error, so a file never flies on a default it did not state); ``[px4]`` holds PX4
parameter names this SITL knows (:data:`sitl.params.PARAM_DEFS`). The SITL applies them on start
after ``--params`` (the airframe's own values win over a generic parameter file) and before
``--param``. Frames and the rotor numbering per layout are :mod:`sitl.vehicle`'s.

:func:`load_vehicle_file` reads a file, :func:`parse_vehicle_toml` its text (pure), and
:func:`resolve_vehicle` turns a short name or a path into a path. Every error is a
:class:`ValueError` that names the file and the key (``rotors.motor_tau_s: ...``).
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

from sitl.params import ParamError, ParamStore
from sitl.vehicle import GRAVITY_M_S2, LAYOUTS, VehicleParams, Vec3

__all__ = ["VehicleFile", "VEHICLES_DIR", "example_names", "is_path_spec", "load_vehicle",
           "load_vehicle_file", "parse_vehicle_toml", "resolve_vehicle"]

VEHICLES_DIR = "vehicles"  # directory of the shipped examples, inside the sitl package

# table -> {key in the file: VehicleParams field}; every key is required
_TABLES: dict[str, dict[str, str]] = {
    "body": {"mass_kg": "mass_kg", "inertia_kg_m2": "inertia_kg_m2",
             "com_offset_frd_m": "com_offset_frd_m", "linear_drag_n_s_m": "linear_drag_n_s_m"},
    "rotors": {"layout": "layout", "arm_length_m": "arm_length_m", "rotor_radius_m": "rotor_radius_m",
               "thrust_coeff": "thrust_coeff", "drag_coeff": "drag_coeff",
               "rotor_speed_max_rad_s": "rotor_speed_max_rad_s",
               "rotor_speed_min_rad_s": "rotor_speed_min_rad_s", "motor_tau_s": "motor_tau_s"},
    "gear": {"feet_frd_m": "gear_feet_frd_m"},
    "rangefinder": {"pos_frd_m": "rangefinder_pos_frd_m"},
}
_TOP_KEYS = ("name", "description", *_TABLES, "px4")
_MAX_MOTOR_TAU_S = 1.0  # s, a slower "motor" cannot fly a quadrotor (the rate loop runs at 100s of Hz)


@dataclass(frozen=True)
class VehicleFile:
    """One vehicle file, validated.

    Attributes
    ----------
    name : str
        Short name (the file's ``name``, else its stem).
    vehicle : sitl.vehicle.VehicleParams
        The airframe (the SITL's true plant; the companion is told it unless ``--mismatch``).
    px4_params : dict
        PX4 parameter name -> value the SITL's parameters take on start.
    description : str
    source : str
        Where it came from (a path or ``"<string>"``).
    """

    name: str
    vehicle: VehicleParams
    px4_params: dict[str, int | float] = field(default_factory=dict)
    description: str = ""
    source: str = "<string>"

    @property
    def hover_thrust_norm(self) -> float:
        """Collective command (0..1) that hovers the level airframe: m g / (4 b w_max^2)."""
        return self.vehicle.hover_thrust_norm


def _err(source: str, key: str, msg: str) -> ValueError:
    return ValueError(f"vehicle file {source}: {key}: {msg}")


def _number(source: str, key: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise _err(source, key, f"expected a number, got {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise _err(source, key, f"expected a finite number, got {value!r}")
    return v


def _vec3(source: str, key: str, value: Any) -> Vec3:
    if not isinstance(value, list):
        raise _err(source, key, f"expected [x, y, z], got {value!r}")
    if len(value) != 3:
        raise _err(source, key, f"expected 3 components instead of {len(value)}")
    return tuple(_number(source, f"{key}[{i}]", v) for i, v in enumerate(value))  # type: ignore[return-value]


def _positive(source: str, key: str, value: Any) -> float:
    v = _number(source, key, value)
    if v <= 0.0:
        raise _err(source, key, f"expected > 0, got {value!r}")
    return v


def _table(source: str, data: dict[str, Any], name: str) -> dict[str, Any]:
    if name not in data:
        raise _err(source, name, f"missing table [{name}] (keys {', '.join(_TABLES[name])})")
    tbl = data[name]
    if not isinstance(tbl, dict):
        raise _err(source, name, "expected a table")
    unknown = sorted(set(tbl) - set(_TABLES[name]))
    if unknown:
        raise _err(source, f"{name}.{unknown[0]}", f"unknown key; allowed in [{name}]: "
                   f"{', '.join(_TABLES[name])}")
    missing = [k for k in _TABLES[name] if k not in tbl]
    if missing:
        raise _err(source, f"{name}.{missing[0]}", "missing (every key of the table is required)")
    return tbl


def _body(source: str, tbl: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {"mass_kg": _positive(source, "body.mass_kg", tbl["mass_kg"])}
    inertia = _vec3(source, "body.inertia_kg_m2", tbl["inertia_kg_m2"])
    if min(inertia) <= 0.0:
        raise _err(source, "body.inertia_kg_m2", f"expected 3 positive moments, got {list(inertia)}")
    ix, iy, iz = inertia
    for a, b, c, axis in ((ix, iy, iz, "Iz"), (iy, iz, ix, "Ix"), (iz, ix, iy, "Iy")):
        if c > a + b + 1e-12:   # principal moments of any rigid body obey the triangle inequality
            raise _err(source, "body.inertia_kg_m2", f"{axis} = {c:g} exceeds the sum of the other two "
                       f"({a:g} + {b:g}): no rigid body has these principal moments")
    out["inertia_kg_m2"] = inertia
    out["com_offset_frd_m"] = _vec3(source, "body.com_offset_frd_m", tbl["com_offset_frd_m"])
    drag = tbl["linear_drag_n_s_m"]
    drag_v = _vec3(source, "body.linear_drag_n_s_m", drag) if isinstance(drag, list) else \
        (_number(source, "body.linear_drag_n_s_m", drag),) * 3
    if min(drag_v) < 0.0:
        raise _err(source, "body.linear_drag_n_s_m", f"expected >= 0, got {drag!r}")
    out["linear_drag_n_s_m"] = drag_v
    return out


def _rotors(source: str, tbl: dict[str, Any]) -> dict[str, Any]:
    layout = tbl["layout"]
    if layout not in LAYOUTS:
        raise _err(source, "rotors.layout", f"expected one of {', '.join(repr(x) for x in LAYOUTS)}, "
                   f"got {layout!r}")
    out: dict[str, Any] = {"layout": layout}
    for k in ("arm_length_m", "rotor_radius_m", "thrust_coeff", "drag_coeff", "rotor_speed_max_rad_s",
              "motor_tau_s"):
        out[k] = _positive(source, f"rotors.{k}", tbl[k])
    w_min = _number(source, "rotors.rotor_speed_min_rad_s", tbl["rotor_speed_min_rad_s"])
    if not 0.0 <= w_min < out["rotor_speed_max_rad_s"]:
        raise _err(source, "rotors.rotor_speed_min_rad_s",
                   f"expected in [0, rotor_speed_max_rad_s = {out['rotor_speed_max_rad_s']:g}), got {w_min:g}")
    out["rotor_speed_min_rad_s"] = w_min
    # neighbouring hubs are sqrt(2) l apart in both layouts: larger propellers would overlap
    r_max = out["arm_length_m"] / math.sqrt(2.0)
    if out["rotor_radius_m"] >= r_max:
        raise _err(source, "rotors.rotor_radius_m", f"{out['rotor_radius_m']:g} m: propellers of "
                   f"neighbouring rotors overlap (must be < arm_length_m / sqrt 2 = {r_max:.4g} m)")
    if out["motor_tau_s"] > _MAX_MOTOR_TAU_S:
        raise _err(source, "rotors.motor_tau_s", f"{out['motor_tau_s']:g} s: expected <= "
                   f"{_MAX_MOTOR_TAU_S:g} s (a rotor speed time constant is 10-100 ms)")
    return out


def _feet(source: str, value: Any) -> tuple[Vec3, Vec3, Vec3, Vec3]:
    key = "gear.feet_frd_m"
    if not isinstance(value, list) or len(value) != 4:
        n = len(value) if isinstance(value, list) else value
        raise _err(source, key, f"expected 4 feet [[x, y, z], ...], got {n!r}")
    feet = tuple(_vec3(source, f"{key}[{i}]", f) for i, f in enumerate(value))
    for i, (_x, _y, z) in enumerate(feet):
        if z <= 0.0:
            raise _err(source, f"{key}[{i}]", f"z = {z:g} m: a foot must be below the rotor plane "
                       "(body +z is down)")
    return feet  # type: ignore[return-value]


def _px4(source: str, value: Any) -> dict[str, int | float]:
    if not isinstance(value, dict):
        raise _err(source, "px4", "expected a table of PX4 parameters (NAME = value)")
    store = ParamStore()
    out: dict[str, int | float] = {}
    for name, v in value.items():
        if name not in store:
            raise _err(source, f"px4.{name}", "unknown PX4 parameter (this SITL knows the names of "
                       "sitl.params.PARAM_DEFS)")
        try:
            out[name] = store.set(name, v)
        except ParamError as exc:
            raise _err(source, f"px4.{name}", str(exc)) from None
    return out


def parse_vehicle_toml(text: str, source: str = "<string>", default_name: str = "vehicle") -> VehicleFile:
    """A :class:`VehicleFile` from TOML text (pure).

    Raises
    ------
    ValueError
        Bad TOML; an unknown, missing or mistyped key; an impossible value (inertia that no rigid
        body has, overlapping propellers, a foot above the rotor plane, a CoM outside the arms, an
        airframe that cannot hover, a PX4 parameter this SITL does not know). The message names
        the file and the key.
    """
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"vehicle file {source}: {exc}") from None
    unknown = sorted(set(data) - set(_TOP_KEYS))
    if unknown:
        raise _err(source, unknown[0], f"unknown key or table; allowed: {', '.join(_TOP_KEYS)}")
    name = data.get("name", default_name)
    if not isinstance(name, str) or not name:
        raise _err(source, "name", f"expected a non-empty string, got {name!r}")
    description = data.get("description", "")
    if not isinstance(description, str):
        raise _err(source, "description", f"expected a string, got {description!r}")
    kw: dict[str, Any] = {}
    kw.update(_body(source, _table(source, data, "body")))
    kw.update(_rotors(source, _table(source, data, "rotors")))
    kw["gear_feet_frd_m"] = _feet(source, _table(source, data, "gear")["feet_frd_m"])
    kw["rangefinder_pos_frd_m"] = _vec3(source, "rangefinder.pos_frd_m",
                                        _table(source, data, "rangefinder")["pos_frd_m"])
    com = kw["com_offset_frd_m"]
    if math.hypot(com[0], com[1]) >= 0.5 * kw["arm_length_m"]:
        raise _err(source, "body.com_offset_frd_m", f"{list(com)}: the CoM is more than half an arm "
                   f"({0.5 * kw['arm_length_m']:g} m) from the centre: the rotors cannot trim it")
    vehicle = VehicleParams(**kw)
    hover = vehicle.hover_thrust_norm
    if hover >= 1.0:
        raise _err(source, "rotors.thrust_coeff", f"4 b w_max^2 = {vehicle.max_total_thrust_n:.4g} N "
                   f"cannot lift m g = {vehicle.mass_kg * GRAVITY_M_S2:.4g} N (hover thrust {hover:.3g})")
    px4 = _px4(source, data.get("px4", {}))
    return VehicleFile(name=name, vehicle=vehicle, px4_params=px4, description=description, source=source)


def load_vehicle_file(path: str | Path) -> VehicleFile:
    """Read and validate the vehicle file at ``path`` (name defaults to the file's stem).

    Raises
    ------
    ValueError
        The file is missing or not UTF-8, or anything :func:`parse_vehicle_toml` raises.
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ValueError(f"vehicle file {p} not found") from None
    except UnicodeDecodeError:
        raise ValueError(f"vehicle file {p}: not UTF-8 text") from None
    return parse_vehicle_toml(text, str(p), default_name=p.stem)


def _examples_dir() -> Path:
    return Path(str(resources.files("sitl").joinpath(VEHICLES_DIR)))


def example_names() -> list[str]:
    """Short names of the shipped example vehicles (``sitl/vehicles/NAME.toml``), sorted."""
    return sorted(p.stem for p in _examples_dir().glob("*.toml"))


def is_path_spec(spec: str) -> bool:
    """Whether a vehicle ``spec`` names a file (a directory part or the ``.toml`` suffix), not a
    shipped example's short name."""
    return "/" in spec or "\\" in spec or spec.endswith(".toml")


def resolve_vehicle(spec: str | Path) -> Path:
    """The path of a vehicle given as a file path or the short name of a shipped example.

    A ``spec`` without a directory part and without the ``.toml`` suffix is a short name.

    Raises
    ------
    ValueError
        A short name that is not a shipped example (the message lists them).
    """
    s = str(spec)
    if is_path_spec(s):
        return Path(s)
    p = _examples_dir() / f"{s}.toml"
    if not p.is_file():
        raise ValueError(f"vehicle {s!r}: neither a file nor a shipped example "
                         f"({', '.join(example_names())}); give a path to a .toml file")
    return p


def load_vehicle(spec: str | Path) -> VehicleFile:
    """:func:`load_vehicle_file` of :func:`resolve_vehicle` (a path or a short name)."""
    return load_vehicle_file(resolve_vehicle(spec))
