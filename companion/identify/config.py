"""The ``[identify]`` table: amplitudes, durations, bounds and acceptance limits of ``companion identify``.

Units are in the key names. The defaults are sized for a 1-2 kg quadrotor hovering 1.5 m up:
about 20 s in OFFBOARD, at most ~10 deg of tilt and ~10 cm of height change from the excitation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from companion.errors import ConfigError


def _pos(name: str, v: float, hi: float = math.inf) -> None:
    if not (isinstance(v, (int, float)) and math.isfinite(v) and 0 < v <= hi):
        raise ConfigError(f"identify.{name} = {v!r}: allowed range (0, {hi}]")


@dataclass(frozen=True)
class IdentifyConfig:
    """Flight procedure and acceptance of ``companion identify`` (see :mod:`companion.identify`)."""

    ground_s: float = 2.0                 # s, rangefinder / IMU at rest on the ground before take-off
    hover_s: float = 3.0                  # s, steady hover in OFFBOARD (noise levels, hover thrust)
    settle_s: float = 1.0                 # s, hold in OFFBOARD before the first excitation and between blocks
    thrust_step_norm: float = 0.05        # -, collective step amplitude around the hover thrust (normalised)
    thrust_step_s: float = 0.35           # s, duration of each step (up, down, down, up: a doublet pair)
    thrust_cycles: int = 2                # -, thrust doublet pairs
    rate_amp_rad_s: tuple[float, float, float] = (0.6, 0.6, 0.6)   # rad/s, doublet amplitude (roll, pitch, yaw)
    rate_pulse_s: tuple[float, float, float] = (0.15, 0.15, 0.4)   # s, half-period of each doublet
    rate_doublets: int = 3                # -, doublets per axis
    rate_gap_s: float = 0.6               # s, hold between two doublets
    timesync_hz: float = 10.0             # Hz, TIMESYNC requests (round-trip latency) throughout
    imu_hz: float = 250.0                 # Hz, HIGHRES_IMU stream asked for during identify (thrust response)
    attitude_hz: float = 250.0            # Hz, ATTITUDE stream asked for (rate response)
    max_height_error_m: float = 0.3       # m, |height - hold height| beyond this -> Hold, stop
    max_tilt_deg: float = 15.0            # deg, tilt beyond this -> Hold, stop
    max_position_error_m: float = 0.6     # m, horizontal drift from the hold point beyond this -> Hold, stop
    max_yaw_error_deg: float = 30.0       # deg, yaw away from the hold heading beyond this -> Hold, stop
    hold_pos_kp_1_s2: float = 1.0         # 1/s^2, position hold: horizontal acceleration per m of error
    hold_pos_kd_1_s: float = 1.8          # 1/s, ... per m/s of velocity
    hold_att_kp_1_s: float = 6.0          # 1/s, attitude hold: rate command per rad of roll/pitch error
    hold_yaw_kp_1_s: float = 2.0          # 1/s, rate command per rad of yaw error
    hold_height_kp_1_s2: float = 4.0      # 1/s^2, height hold: vertical acceleration per m of error
    hold_height_kd_1_s: float = 4.0       # 1/s, ... per m/s
    hold_height_ki_1_s3: float = 1.5      # 1/s^3, ... integral (finds the hover thrust)
    min_r2: float = 0.8                   # -, a response fit explaining less of the output variance is refused
    max_rel_std: float = 0.2              # -, a fitted lag/gain more uncertain than this fraction is refused
    max_hover_rel_std: float = 0.01       # -, hover-thrust uncertainty (fraction) above this is refused
    max_rtt_s: float = 0.2                # s, a TIMESYNC round trip above this is refused (link unusable)
    result: Any = None                    # written by identify: [identify.result] (values, uncertainty, fit quality); ignored when flying

    def __post_init__(self) -> None:
        for n in ("ground_s", "hover_s", "settle_s", "thrust_step_s", "rate_gap_s"):
            _pos(n, getattr(self, n), 60.0)
        _pos("thrust_step_norm", self.thrust_step_norm, 0.2)
        for n in ("thrust_cycles", "rate_doublets"):
            v = getattr(self, n)
            if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= 20:
                raise ConfigError(f"identify.{n} = {v!r}: expected an integer in [0, 20]")
        for n, hi in (("rate_amp_rad_s", 2.0), ("rate_pulse_s", 2.0)):
            v = getattr(self, n)
            if len(v) != 3:
                raise ConfigError(f"identify.{n}: expected 3 values (roll, pitch, yaw) instead of {len(v)}")
            for x in v:
                _pos(n, x, hi)
        for n, hi in (("timesync_hz", 50.0), ("imu_hz", 1000.0), ("attitude_hz", 1000.0),
                      ("max_height_error_m", 5.0), ("max_tilt_deg", 45.0), ("max_position_error_m", 10.0),
                      ("max_yaw_error_deg", 90.0), ("hold_pos_kp_1_s2", 20.0), ("hold_pos_kd_1_s", 20.0),
                      ("hold_att_kp_1_s", 50.0), ("hold_yaw_kp_1_s", 20.0), ("hold_height_kp_1_s2", 50.0),
                      ("hold_height_kd_1_s", 50.0), ("min_r2", 1.0), ("max_rel_std", 1.0),
                      ("max_hover_rel_std", 1.0), ("max_rtt_s", 5.0)):
            _pos(n, getattr(self, n), hi)
        if not (math.isfinite(self.hold_height_ki_1_s3) and 0 <= self.hold_height_ki_1_s3 <= 50):
            raise ConfigError(f"identify.hold_height_ki_1_s3 = {self.hold_height_ki_1_s3!r}: allowed range [0, 50]")
        if self.result is not None and not isinstance(self.result, dict):
            raise ConfigError("identify.result: expected a table (written by companion identify)")
