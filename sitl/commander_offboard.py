"""Offboard input of the SITL commander: SET_ATTITUDE_TARGET as setpoint and proof of life.

Follows the SET_ATTITUDE_TARGET handler of src/modules/mavlink/mavlink_receiver.cpp and the offboard
signal check of src/modules/commander/HealthAndArmingChecks/checks/offboardCheck.cpp (PX4-Autopilot):
the signal is fresh while ``t < t_last + COM_OF_LOSS_T``; on loss in OFFBOARD the ``COM_OBL_RC_ACT``
action runs once (``Commander._apply_action``) until the next accepted message.
"""

from __future__ import annotations

import logging
import math

from mavcommon.px4 import ATTITUDE_IGNORE as _ATTITUDE_IGNORE
from mavcommon.px4 import BODY_PITCH_RATE_IGNORE as _BODY_PITCH_RATE_IGNORE
from mavcommon.px4 import BODY_ROLL_RATE_IGNORE as _BODY_ROLL_RATE_IGNORE
from mavcommon.px4 import BODY_YAW_RATE_IGNORE as _BODY_YAW_RATE_IGNORE
from mavcommon.px4 import THROTTLE_IGNORE as _THROTTLE_IGNORE
from mavcommon.px4 import THRUST_BODY_SET as _THRUST_BODY_SET
from sitl.flight_control import q_normalize
from sitl.px4_modes import Mode

__all__ = ["OffboardInput"]

log = logging.getLogger("sitl.commander")

_NAN = math.nan



class OffboardInput:
    """Mixin of :class:`sitl.commander.Commander`: the offboard setpoint stream and its loss."""

    def offboard_signal_fresh(self, t: float | None = None) -> bool:
        t = self.t_s if t is None else t
        return self._ocm_t is not None and t < self._ocm_t + float(self.params["COM_OF_LOSS_T"])

    def on_attitude_target(self, t: float, type_mask: int, q, roll_rate: float, pitch_rate: float,
                           yaw_rate: float, thrust: float) -> bool:
        """A SET_ATTITUDE_TARGET addressed to us (target ids and MAV_FWDEXTSP already checked).

        Returns True if it was accepted as an offboard signal. Rules (mavlink_receiver.cpp):
        attitude = !(mask & 128); body_rates = !(mask & 1) && !(mask & 2); a message with neither
        is no signal; with THROTTLE_IGNORE (64) and no THRUST_BODY_SET (32) it is no signal either
        (PX4 PR #27627). The setpoint is used only while in OFFBOARD. Non-finite thrust, an
        infinite rate, or (attitude) a non-unit quaternion reject the message.
        """
        use_att = not (type_mask & _ATTITUDE_IGNORE)
        use_rates = not (type_mask & _BODY_ROLL_RATE_IGNORE) and not (type_mask & _BODY_PITCH_RATE_IGNORE)
        if not (use_att or use_rates):
            return False
        if (type_mask & _THROTTLE_IGNORE) and not (type_mask & _THRUST_BODY_SET):
            return False
        if type_mask & _THROTTLE_IGNORE:
            thr = 0.0
        else:
            if not math.isfinite(thrust):
                self.messages_rejected += 1
                log.warning("SET_ATTITUDE_TARGET rejected: thrust %r", thrust)
                return False
            thr = 0.0 if thrust < 0.0 else (1.0 if thrust > 1.0 else thrust)
        rates = [roll_rate, pitch_rate, yaw_rate]
        for i, bit in enumerate((_BODY_ROLL_RATE_IGNORE, _BODY_PITCH_RATE_IGNORE,
                                 _BODY_YAW_RATE_IGNORE)):
            r = rates[i]
            if type_mask & bit:
                rates[i] = _NAN
            elif r in (math.inf, -math.inf):
                self.messages_rejected += 1
                log.warning("SET_ATTITUDE_TARGET rejected: infinite body rate")
                return False
        qq = None
        if use_att:
            if type(q) is tuple and len(q) == 4:  # the endpoint's case: the line below, unrolled
                c0, c1, c2, c3 = q  # (as sum() adds them on CPython 3.11: in order, from int 0)
                isfinite = math.isfinite
                n2 = (0 + c0 * c0 + c1 * c1 + c2 * c2 + c3 * c3
                      if isfinite(c0) and isfinite(c1) and isfinite(c2) and isfinite(c3) else -1.0)
            else:
                n2 = sum(c * c for c in q) if all(math.isfinite(c) for c in q) else -1.0
            if not (0.81 < n2 < 1.21):
                self.messages_rejected += 1
                log.warning("SET_ATTITUDE_TARGET rejected: quaternion %r not unit", q)
                return False
            qq = q_normalize(tuple(q))
        self._ocm_t = t
        self._of_lost_latched = False
        if self.mode is Mode.OFFBOARD:
            if qq is not None:
                self.att_sp_q = qq
                self._att_sp_thrust = thr
                self._att_yaw_ff = rates[2] if rates[2] == rates[2] else 0.0
                self._of_sp = "att"
            else:
                self.rate_sp = rates
                self.thrust_sp = thr
                self._of_sp = "rates"
        return True

    def _offboard_lost(self) -> None:
        self._of_lost_latched = True
        action = int(self.params["COM_OBL_RC_ACT"])
        if action in (0, 1, 2) and not self.manual_control_available:
            action = self._rc_loss_action()
        self._apply_action(action, "offboard signal lost")
