"""The world the plant lands in: flat ground plus a raised, inclined planar landing patch.

Coordinates are NED (down positive); "surface height" is the *down* coordinate of the surface
(negative = above the flat ground at down = 0).

Slope definition (the controller relies on it): the patch plane's upward unit normal equals
``-(body z axis)`` of a vehicle at attitude (roll = slope_roll, pitch = slope_pitch, yaw = 0), ZYX
Euler angles. With ``phi = slope_roll``, ``theta = slope_pitch``::

    n_up = (-cos(phi) sin(theta), sin(phi), -cos(phi) cos(theta))        (NED)
    plane_down(N, E) = d0 - tan(theta) (N - N0) + tan(phi) / cos(theta) (E - E0)

so a positive pitch slope rises towards north (a nose-up vehicle at yaw 0 sits flat on it) and a
positive roll slope falls towards east. The plane passes through the landing point (N0, E0, d0),
``d0 = patch_down_offset_m`` (default -0.5 m: 0.5 m above the ground).

The patch is a block/ramp of horizontal extent ``patch_size_m`` (north x east) centred on the
landing point: inside it the surface is ``min(0, plane_down)`` (the plane, or the ground where the
plane would dip below it, so there is never a hole); outside it the surface is the ground. The
block's vertical side walls are not modelled as surfaces (a foot over the patch sees the plane, a
foot beside it the ground), and the ray cast ignores them too.

Relief (issue 18: surfaces the companion must refuse). Inside the patch an optional height field is
added to the plane (``relief_kind``; heights up, i.e. subtracted from the down coordinate), with
``s`` = horizontal distance from the landing point along the azimuth ``relief_azimuth_deg`` (from
north towards east) minus ``relief_offset_m``:

* ``"step"``: ``relief_height_m`` where ``s > 0`` (an edge across the azimuth);
* ``"ridge"``: ``relief_height_m * max(0, 1 - |s| / relief_width_m)`` (a triangular ridge line);
* ``"bump"``: a raised cosine ``relief_height_m * (1 + cos(pi rho / relief_width_m)) / 2`` within
  ``rho < relief_width_m`` of the point ``relief_offset_m`` along the azimuth;
* roughness: ``roughness_amplitude_m * sin(2 pi N / L + 1) * sin(2 pi E / L + 2)`` with
  ``L = roughness_wavelength_m`` (deterministic, any kind).

Without relief (the default) every query is the planar one, bit for bit. With relief the normal is
the height field's (central differences, 1 mm) and the ray cast marches the field (2 cm steps, then
bisection to 1e-6 m).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sitl.dynamics import aligned_euler_from_normal, quat_from_euler

SLOPE_LIMIT_DEG = 45.0  # deg, largest accepted |slope_roll_deg| and |slope_pitch_deg|
RELIEF_KINDS = ("none", "step", "ridge", "bump")
_FD_M = 1e-3  # m, central-difference half step of the relief normal
_MARCH_M = 0.02  # m, ray-march step over relief


@dataclass(frozen=True)
class SlopeWorld:
    """Flat ground at down = 0 and an inclined planar patch around the landing point."""

    slope_roll_deg: float = 0.0  # deg, patch inclination as a vehicle roll (positive: falls to east)
    slope_pitch_deg: float = 0.0  # deg, patch inclination as a vehicle pitch (positive: rises to north)
    landing_point_ne_m: tuple[float, float] = (0.0, 0.0)  # m, patch centre = landing point (north, east)
    patch_size_m: tuple[float, float] = (4.0, 4.0)  # m, horizontal patch extent (north, east)
    patch_down_offset_m: float = -0.5  # m, down coordinate of the plane at the landing point
    relief_kind: str = "none"  # "none" | "step" | "ridge" | "bump", see the module docstring
    relief_height_m: float = 0.0  # m, step / ridge / bump height above the plane (negative: a dip)
    relief_offset_m: float = 0.0  # m, edge / ridge line / bump centre from the landing point along the azimuth
    relief_azimuth_deg: float = 90.0  # deg, from north towards east: the direction across the edge / ridge
    relief_width_m: float = 0.3  # m, ridge half-width / bump radius
    roughness_amplitude_m: float = 0.0  # m, amplitude of the sinusoidal roughness on the patch
    roughness_wavelength_m: float = 0.2  # m, its wavelength

    def __post_init__(self) -> None:
        if self.relief_kind not in RELIEF_KINDS:
            raise ValueError(f"relief_kind: expected one of {RELIEF_KINDS}, got {self.relief_kind!r}")
        for name in ("relief_height_m", "relief_offset_m", "relief_azimuth_deg", "roughness_amplitude_m"):
            v = float(getattr(self, name))
            if not math.isfinite(v):
                raise ValueError(f"{name}: expected finite, got {v!r}")
            object.__setattr__(self, name, v)
        for name in ("relief_width_m", "roughness_wavelength_m"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name}: expected finite > 0, got {v!r}")
            object.__setattr__(self, name, v)
        if self.roughness_amplitude_m < 0:
            raise ValueError(f"roughness_amplitude_m: expected >= 0, got {self.roughness_amplitude_m}")
        az = math.radians(self.relief_azimuth_deg)
        object.__setattr__(self, "_az", (math.cos(az), math.sin(az)))
        object.__setattr__(self, "_relief", (self.relief_kind != "none" and self.relief_height_m != 0.0)
                           or self.roughness_amplitude_m > 0.0)
        for name in ("slope_roll_deg", "slope_pitch_deg"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and abs(v) <= SLOPE_LIMIT_DEG):
                raise ValueError(f"{name}: expected within +-{SLOPE_LIMIT_DEG} deg, got {v!r}")
            object.__setattr__(self, name, v)
        lp = tuple(float(v) for v in self.landing_point_ne_m)
        size = tuple(float(v) for v in self.patch_size_m)
        if len(lp) != 2 or len(size) != 2:
            raise ValueError(f"landing_point_ne_m / patch_size_m: expected 2 components, got {lp}, {size}")
        if not (all(map(math.isfinite, lp)) and all(math.isfinite(s) and s > 0 for s in size)):
            raise ValueError(f"landing_point_ne_m must be finite and patch_size_m positive, got {lp}, {size}")
        if not math.isfinite(self.patch_down_offset_m):
            raise ValueError(f"patch_down_offset_m: expected finite, got {self.patch_down_offset_m!r}")
        object.__setattr__(self, "landing_point_ne_m", lp)
        object.__setattr__(self, "patch_size_m", size)
        phi, theta = math.radians(self.slope_roll_deg), math.radians(self.slope_pitch_deg)
        # Derived constants used by the plant's hot path (plain floats).
        object.__setattr__(self, "_n", (-math.cos(phi) * math.sin(theta), math.sin(phi),
                                        -math.cos(phi) * math.cos(theta)))
        object.__setattr__(self, "_grad", (-math.tan(theta), math.tan(phi) / math.cos(theta)))
        object.__setattr__(self, "_half", (0.5 * size[0], 0.5 * size[1]))

    # ----- constants for fast callers ------------------------------------------------------------
    @property
    def plane_normal_ned(self) -> tuple[float, float, float]:
        """Upward unit normal of the patch plane, NED."""
        return self._n  # type: ignore[attr-defined]

    @property
    def plane_gradient(self) -> tuple[float, float]:
        """(d plane_down / d north, d plane_down / d east)."""
        return self._grad  # type: ignore[attr-defined]

    @property
    def has_relief(self) -> bool:
        """True if the patch is not one plane (a relief or roughness is configured)."""
        return self._relief  # type: ignore[attr-defined]

    @property
    def patch_half_size_m(self) -> tuple[float, float]:
        return self._half  # type: ignore[attr-defined]

    @property
    def landing_point_ned_m(self) -> np.ndarray:
        """The landing point on the surface, NED (m), shape (3,)."""
        n0, e0 = self.landing_point_ne_m
        return np.array([n0, e0, self.surface_height_below(n0, e0)])

    # ----- queries ---------------------------------------------------------------------------------
    def plane_down(self, north: float, east: float) -> float:
        """Down coordinate of the (unbounded) patch plane at (north, east), m."""
        gn, ge = self._grad  # type: ignore[attr-defined]
        n0, e0 = self.landing_point_ne_m
        return self.patch_down_offset_m + gn * (north - n0) + ge * (east - e0)

    def relief_up(self, north: float, east: float) -> float:
        """Height of the relief above the plane at (north, east), m (0 without relief)."""
        if not self._relief:  # type: ignore[attr-defined]
            return 0.0
        n0, e0 = self.landing_point_ne_m
        dn, de = north - n0, east - e0
        ca, sa = self._az  # type: ignore[attr-defined]
        s = dn * ca + de * sa - self.relief_offset_m
        h, w, kind = self.relief_height_m, self.relief_width_m, self.relief_kind
        up = 0.0
        if kind == "step":
            up = h if s > 0.0 else 0.0
        elif kind == "ridge":
            up = h * max(0.0, 1.0 - abs(s) / w)
        elif kind == "bump":
            rho = math.hypot(dn - self.relief_offset_m * ca, de - self.relief_offset_m * sa)
            up = 0.5 * h * (1.0 + math.cos(math.pi * rho / w)) if rho < w else 0.0
        a = self.roughness_amplitude_m
        if a > 0.0:
            k = 2.0 * math.pi / self.roughness_wavelength_m
            up += a * math.sin(k * north + 1.0) * math.sin(k * east + 2.0)
        return up

    def patch_down(self, north: float, east: float) -> float:
        """Down coordinate of the patch's top (plane + relief) at (north, east), m, unbounded."""
        if not self._relief:  # type: ignore[attr-defined]
            return self.plane_down(north, east)
        return self.plane_down(north, east) - self.relief_up(north, east)

    def in_patch(self, north: float, east: float) -> bool:
        """True if (north, east) lies within the patch's horizontal extent."""
        hn, he = self._half  # type: ignore[attr-defined]
        n0, e0 = self.landing_point_ne_m
        return abs(north - n0) <= hn and abs(east - e0) <= he

    def on_plane(self, north: float, east: float) -> bool:
        """True if the surface at (north, east) is the inclined plane (not the ground)."""
        return self.in_patch(north, east) and self.patch_down(north, east) < 0.0

    def surface_height_below(self, north: float, east: float) -> float:
        """Down coordinate of the world surface at (north, east), m (0 on the ground, < 0 on the patch)."""
        if self.in_patch(north, east):
            return min(0.0, self.patch_down(north, east))
        return 0.0

    def surface_normal(self, north: float, east: float) -> np.ndarray:
        """Upward unit normal of the world surface at (north, east), NED, shape (3,)."""
        if self.on_plane(north, east):
            if self._relief:  # type: ignore[attr-defined]
                return np.array(self._relief_normal(north, east))
            return np.array(self._n)  # type: ignore[attr-defined]
        return np.array([0.0, 0.0, -1.0])

    def _relief_normal(self, north: float, east: float) -> tuple[float, float, float]:
        f, h = self.patch_down, _FD_M
        gn = (f(north + h, east) - f(north - h, east)) / (2.0 * h)
        ge = (f(north, east + h) - f(north, east - h)) / (2.0 * h)
        k = 1.0 / math.sqrt(1.0 + gn * gn + ge * ge)
        return (gn * k, ge * k, -k)

    def surface_at(self, north: float, east: float) -> tuple[float, float, float, float, bool]:
        """``(surface down, nN, nE, nD, on_patch)`` at (north, east): the generic (relief) query."""
        if self.in_patch(north, east):
            sd = self.patch_down(north, east)
            if sd < 0.0:
                nn, ne, nd = self._relief_normal(north, east) if self._relief else self._n  # type: ignore
                return sd, nn, ne, nd, True
        return 0.0, 0.0, 0.0, -1.0, False

    def height_above_surface(self, pos_ned_m) -> float:
        """Signed distance of a point above the surface below it, along that surface's normal (m)."""
        n, e, d = (float(v) for v in pos_ned_m)
        if self.on_plane(n, e):
            nn, ne, nd = self.surface_normal(n, e) if self._relief else self._n  # type: ignore
            return -nd * (self.patch_down(n, e) - d)
        return -d

    def raycast(self, origin_ned_m, direction_ned) -> float:
        """Distance along the unit ``direction_ned`` from ``origin_ned_m`` to the surface (m); inf if none.

        Hits the plane where it is the surface (inside the patch, above the ground) and the ground
        elsewhere; the block's side walls are ignored.
        """
        on, oe, od = (float(v) for v in origin_ned_m)
        dn, de, dd = (float(v) for v in direction_ned)
        return self._raycast(on, oe, od, dn, de, dd)

    def _raycast(self, on: float, oe: float, od: float, dn: float, de: float, dd: float) -> float:
        if self._relief:  # type: ignore[attr-defined]
            return self._raycast_relief(on, oe, od, dn, de, dd)
        # in_patch / on_plane inlined (the plant calls this on every sensor sample)
        best = math.inf
        nn, ne, nd = self._n  # type: ignore[attr-defined]
        den = nn * dn + ne * de + nd * dd
        n0, e0 = self.landing_point_ne_m
        hn_, he_ = self._half  # type: ignore[attr-defined]
        if den < 0.0:  # ray goes into the plane's upper side
            t = -(nn * (on - n0) + ne * (oe - e0) + nd * (od - self.patch_down_offset_m)) / den
            if t >= 0.0:
                hn, he = on + t * dn, oe + t * de
                if abs(hn - n0) <= hn_ and abs(he - e0) <= he_ and od + t * dd < 0.0:
                    best = t
        if dd > 0.0:  # ground
            t = -od / dd
            if 0.0 <= t < best:
                hn, he = on + t * dn, oe + t * de
                if not (abs(hn - n0) <= hn_ and abs(he - e0) <= he_ and self.plane_down(hn, he) < 0.0):
                    best = t
        return best

    def _raycast_relief(self, on: float, oe: float, od: float, dn: float, de: float, dd: float) -> float:
        """Ray march over the height field (plane + relief inside the patch, ground outside)."""
        if dd <= 0.0:
            return math.inf
        hn, he = self._half  # type: ignore[attr-defined]
        gn, ge = self._grad  # type: ignore[attr-defined]
        top = (self.patch_down_offset_m - (abs(gn) * hn + abs(ge) * he)
               - abs(self.relief_height_m) - self.roughness_amplitude_m)  # highest possible surface
        t_end = -od / dd  # the ground plane: nothing is below it
        if t_end < 0.0:
            return math.inf
        t = max(0.0, (top - od) / dd)

        def above(tt: float) -> bool:
            return od + tt * dd < self.surface_height_below(on + tt * dn, oe + tt * de)

        if not above(t):
            return t
        while t < t_end:
            t1 = min(t + _MARCH_M, t_end)
            if not above(t1):
                lo, hi = t, t1
                while hi - lo > 1e-6:
                    mid = 0.5 * (lo + hi)
                    if above(mid):
                        lo = mid
                    else:
                        hi = mid
                return hi
            t = t1
        return t_end

    def aligned_euler_rad(self, yaw_rad: float = 0.0) -> tuple[float, float, float]:
        """ZYX Euler (roll, pitch, yaw) of the attitude sitting flat on the plane with yaw ``yaw_rad``.

        Body z = -n_up and yaw kept; at yaw 0 this is exactly (slope_roll, slope_pitch, 0) in rad.
        """
        return aligned_euler_from_normal(self._n, yaw_rad)  # type: ignore[attr-defined]

    def aligned_q_wxyz(self, yaw_rad: float = 0.0) -> np.ndarray:
        """Attitude sitting flat on the plane with yaw ``yaw_rad`` (scalar-first quaternion, (4,))."""
        return np.array(quat_from_euler(*self.aligned_euler_rad(yaw_rad)))
