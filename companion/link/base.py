"""The one interface both link backends (pymavlink, MAVSDK 4) implement.

The control loop and the mission only talk to :class:`AutopilotLink`. Telemetry is delivered by
callbacks registered with :meth:`AutopilotLink.add_sample_listener` (typed samples from
``companion.types``), and every raw MAVLink message in and out is offered to the listeners of
:meth:`AutopilotLink.add_message_listener` (for the MCAP recorder).
"""

from __future__ import annotations

from typing import Any, Callable, Protocol

from companion.types import (AttitudeSample, DistanceSample, ImuSample, LocalPositionSample,
                             RateThrustSetpoint, VehicleStatus)
from mavcommon.px4 import (PX4_AUTO_LAND, PX4_AUTO_LOITER, PX4_AUTO_TAKEOFF,  # noqa: F401 - re-exported
                           PX4_MAIN_AUTO, PX4_MAIN_OFFBOARD, PX4_MAIN_POSCTL)

Sample = AttitudeSample | ImuSample | LocalPositionSample | DistanceSample | VehicleStatus

#: ``fn(direction, msg_name, fields, raw_bytes, t_ns)``; direction is "in" or "out";
#: ``raw_bytes`` may be empty for the MAVSDK backend (it does not expose frames).
MessageListener = Callable[[str, str, dict[str, Any], bytes, int], None]
SampleListener = Callable[[Sample, int], None]


class AutopilotLink(Protocol):
    """A connection to one PX4 autopilot."""

    async def start(self, timeout_s: float = 10.0) -> None:
        """Open the URL, wait for the autopilot's HEARTBEAT, start our heartbeat, request streams."""

    async def close(self) -> None:
        """Stop our tasks and close the transport. Idempotent."""

    def add_sample_listener(self, fn: SampleListener) -> None: ...

    def add_message_listener(self, fn: MessageListener) -> None: ...

    @property
    def status(self) -> VehicleStatus | None:
        """Last HEARTBEAT/EXTENDED_SYS_STATE, or None before the first."""

    def send_rates(self, sp: RateThrustSetpoint, t_boot_ms: int) -> None:
        """Queue SET_ATTITUDE_TARGET (type_mask 128) now; never blocks, never awaits."""

    async def arm(self, force: bool = False) -> None: ...

    async def disarm(self, force: bool = False) -> None: ...

    async def set_px4_mode(self, main_mode: int, sub_mode: int = 0) -> None:
        """DO_SET_MODE (176) with param2 = main, param3 = sub; raise CommandRejected/LinkTimeout."""

    async def command_long(self, command: int, *params: float, timeout_s: float = 1.5,
                           retries: int = 3) -> int:
        """Send COMMAND_LONG, wait for its COMMAND_ACK; return MAV_RESULT or raise."""

    async def set_message_interval(self, msg_id: int, rate_hz: float) -> None: ...

    async def param_read(self, name: str, timeout_s: float = 1.0) -> tuple[float | int, int]:
        """PARAM_REQUEST_READ -> (value, MAV_PARAM_TYPE); INT32 decoded byte-wise."""

    async def param_set(self, name: str, value: float | int, param_type: int,
                        timeout_s: float = 1.0) -> float | int:
        """PARAM_SET (byte-wise INT32), verified by the echoed PARAM_VALUE; returns the echo."""
