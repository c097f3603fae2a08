"""A SITL vehicle file as the companion's configuration: what a user writes from the spec sheet.

``companion demo --vehicle FILE|NAME`` and a campaign with ``[run] vehicle = ...`` fly the SITL's
true airframe from a vehicle file (:mod:`sitl.vehicle_file`). The companion is told what its owner
would copy from the same sheet, :func:`companion_overrides`:

* ``controller.vehicle.mass_kg``, ``.inertia_kg_m2``, ``.arm_length_m`` -- as written;
* ``controller.vehicle.hover_thrust_norm`` -- ``m g / (4 b w_max^2)`` from the thrust constants,
  to 3 decimals (as one writes it by hand; 0.549 for the paper airframe);
* ``gear.radius_m``, ``gear.height_m``, ``gear.layout`` -- from the four feet, about the CoM, to
  0.1 mm (the companion's gear model is four feet symmetric about the CoM: anything else is refused);
* ``estimator.rangefinder_pos_frd_m`` -- the mount, relative to the CoM.

What the sheet does not say -- the rate-loop lags, the latencies, the thrust delay -- keeps the
configuration's defaults unless ``--config FILE`` gives it (that is where ``companion identify``'s
output goes). Precedence, lowest first: defaults, the vehicle file, ``--config``, ``--set`` and the
command's own options (:func:`layered_overrides`).
"""

from __future__ import annotations

import math
from typing import Any

from companion.config import read_toml_file
from companion.errors import ConfigError
from sitl.vehicle import GRAVITY_M_S2
from sitl.vehicle_file import VehicleFile

__all__ = ["companion_overrides", "gear_geometry", "layered_overrides", "HOVER_THRUST_DECIMALS"]

HOVER_THRUST_DECIMALS = 3   # hover thrust as a user writes it (MPC_THR_HOVER is given to 2-3 digits)
_SYMMETRY_TOL_M = 1e-3      # m, feet farther than this from a symmetric set are not the companion's model
_LENGTH_DECIMALS = 4        # gear radius and depth to 0.1 mm, as measured with a ruler


def gear_geometry(vf: VehicleFile) -> tuple[float, float, str]:
    """``(radius_m, height_m, layout)`` of the file's feet about its CoM: horizontal distance, depth
    below the CoM along body z, ``"+"`` (a foot on the body x axis) or ``"x"`` (on the diagonals).

    Raises
    ------
    ConfigError
        The feet are not 4 points at one radius and one depth, 90 deg apart on the axes or the
        diagonals (within 1 mm): the companion's ``[gear]`` cannot describe them.
    """
    v = vf.vehicle
    cx, cy, cz = v.com_offset_frd_m
    rel = [(x - cx, y - cy, z - cz) for (x, y, z) in v.gear_feet_frd_m]
    radii = [math.hypot(x, y) for (x, y, _z) in rel]
    depths = [z for (_x, _y, z) in rel]
    r, h = round(sum(radii) / 4.0, _LENGTH_DECIMALS), round(sum(depths) / 4.0, _LENGTH_DECIMALS)
    ok = max(radii) - min(radii) <= _SYMMETRY_TOL_M and max(depths) - min(depths) <= _SYMMETRY_TOL_M
    layout = ""
    for name, off in (("+", 0.0), ("x", math.pi / 4.0)):
        want = [(r * math.cos(off + k * math.pi / 2.0), r * math.sin(off + k * math.pi / 2.0)) for k in range(4)]
        if all(min(math.hypot(x - wx, y - wy) for (wx, wy) in want) <= _SYMMETRY_TOL_M for (x, y, _z) in rel):
            layout = name
    if not ok or not layout:
        raise ConfigError(f"vehicle file {vf.source}: gear.feet_frd_m: the companion's [gear] describes 4 feet "
                          "at one radius and depth about the CoM, on the body axes ('+') or the diagonals "
                          "('x'); these are not: write [gear] in --config by hand")
    return r, h, layout


def companion_overrides(vf: VehicleFile) -> dict[str, Any]:
    """``section.key -> value`` of the companion's configuration from a vehicle file (module docstring)."""
    v = vf.vehicle
    radius, height, layout = gear_geometry(vf)
    cx, cy, cz = v.com_offset_frd_m
    rx, ry, rz = v.rangefinder_pos_frd_m
    hover = round(v.mass_kg * GRAVITY_M_S2 / v.max_total_thrust_n, HOVER_THRUST_DECIMALS)
    return {
        "controller.vehicle.mass_kg": v.mass_kg,
        "controller.vehicle.inertia_kg_m2": list(v.inertia_kg_m2),
        "controller.vehicle.arm_length_m": v.arm_length_m,
        "controller.vehicle.hover_thrust_norm": hover,
        "gear.radius_m": radius,
        "gear.height_m": height,
        "gear.layout": layout,
        "estimator.rangefinder_pos_frd_m": [rx - cx, ry - cy, rz - cz],
    }


def _has_dotted(data: dict[str, Any], key: str) -> bool:
    node: Any = data
    for part in key.split("."):
        if not isinstance(node, dict) or part not in node:
            return False
        node = node[part]
    return True


def layered_overrides(vf: VehicleFile, config_path: str | None, later: dict[str, Any]) -> dict[str, Any]:
    """The overrides for ``load_config(config_path, ...)`` that put the vehicle file's values under
    the file at ``config_path`` and under ``later`` (the ``--set`` and command-line overrides):
    each derived key is dropped where either of them gives it, then ``later`` is applied on top.

    Raises
    ------
    ConfigError
        ``config_path`` cannot be read, or the feet are not the companion's gear model.
    """
    given = read_toml_file(config_path) if config_path else {}
    out: dict[str, Any] = {}
    for key, value in companion_overrides(vf).items():
        if _has_dotted(given, key) or key in later:
            continue
        out[key] = value
    out.update(later)
    return out
