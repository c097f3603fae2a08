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
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sitl.dynamics import aligned_euler_from_normal, quat_from_euler

SLOPE_LIMIT_DEG = 45.0  # deg, largest accepted |slope_roll_deg| and |slope_pitch_deg|


@dataclass(frozen=True)
class SlopeWorld:
    """Flat ground at down = 0 and an inclined planar patch around the landing point."""

    slope_roll_deg: float = 0.0  # deg, patch inclination as a vehicle roll (positive: falls to east)
    slope_pitch_deg: float = 0.0  # deg, patch inclination as a vehicle pitch (positive: rises to north)
    landing_point_ne_m: tuple[float, float] = (0.0, 0.0)  # m, patch centre = landing point (north, east)
    patch_size_m: tuple[float, float] = (4.0, 4.0)  # m, horizontal patch extent (north, east)
    patch_down_offset_m: float = -0.5  # m, down coordinate of the plane at the landing point

    def __post_init__(self) -> None:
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

    def in_patch(self, north: float, east: float) -> bool:
        """True if (north, east) lies within the patch's horizontal extent."""
        hn, he = self._half  # type: ignore[attr-defined]
        n0, e0 = self.landing_point_ne_m
        return abs(north - n0) <= hn and abs(east - e0) <= he

    def on_plane(self, north: float, east: float) -> bool:
        """True if the surface at (north, east) is the inclined plane (not the ground)."""
        return self.in_patch(north, east) and self.plane_down(north, east) < 0.0

    def surface_height_below(self, north: float, east: float) -> float:
        """Down coordinate of the world surface at (north, east), m (0 on the ground, < 0 on the patch)."""
        if self.in_patch(north, east):
            return min(0.0, self.plane_down(north, east))
        return 0.0

    def surface_normal(self, north: float, east: float) -> np.ndarray:
        """Upward unit normal of the world surface at (north, east), NED, shape (3,)."""
        if self.on_plane(north, east):
            return np.array(self._n)  # type: ignore[attr-defined]
        return np.array([0.0, 0.0, -1.0])

    def height_above_surface(self, pos_ned_m) -> float:
        """Signed distance of a point above the surface below it, along that surface's normal (m)."""
        n, e, d = (float(v) for v in pos_ned_m)
        if self.on_plane(n, e):
            nn, ne, nd = self._n  # type: ignore[attr-defined]
            return -nd * (self.plane_down(n, e) - d)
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

    def aligned_euler_rad(self, yaw_rad: float = 0.0) -> tuple[float, float, float]:
        """ZYX Euler (roll, pitch, yaw) of the attitude sitting flat on the plane with yaw ``yaw_rad``.

        Body z = -n_up and yaw kept; at yaw 0 this is exactly (slope_roll, slope_pitch, 0) in rad.
        """
        return aligned_euler_from_normal(self._n, yaw_rad)  # type: ignore[attr-defined]

    def aligned_q_wxyz(self, yaw_rad: float = 0.0) -> np.ndarray:
        """Attitude sitting flat on the plane with yaw ``yaw_rad`` (scalar-first quaternion, (4,))."""
        return np.array(quat_from_euler(*self.aligned_euler_rad(yaw_rad)))
