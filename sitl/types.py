"""Data passed between the plant, the PX4-like autopilot and the MAVLink endpoint.

Frames: world NED (z down), body FRD; quaternions scalar-first (w, x, y, z), rotating NED -> FRD
vectors as MAVLink's ATTITUDE_QUATERNION does (i.e. q maps body vectors into NED: v_ned = R(q) v_frd).
Rotor layout '+' as the paper's eq. (2): rotor 1 front (+x), 2 right (+y), 3 back (-x), 4 left (-y);
or 'x' in PX4's quadrotor X numbering (``sitl.vehicle``).
Motor commands are normalised per rotor in [0, 1]: the fraction of that rotor's maximum thrust
(PX4 THR_MDL_FAC = 0, thrust linear in command).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, slots=True)
class SensorFrame:
    """Everything PX4's estimator would publish at ``t_s`` (noise, bias and latency applied).

    ``range_m`` is the downward rangefinder reading along body +z to the surface (NaN when out of
    range). ``acc_frd_m_s2`` is the specific force (what an accelerometer reads).
    """

    t_s: float
    q_wxyz: np.ndarray            # (4,)
    rates_frd_rad_s: np.ndarray   # (3,)
    acc_frd_m_s2: np.ndarray      # (3,)
    pos_ned_m: np.ndarray         # (3,)
    vel_ned_m_s: np.ndarray       # (3,)
    range_m: float
