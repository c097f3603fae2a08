"""What the application hands to a recorder. ``McapRecorder`` (recording/mcap_recorder.py) writes it.

Topics the application uses (one schema per topic):
- ``/link/in/<MSG>``, ``/link/out/<MSG>``: every MAVLink message, decoded fields + raw frame bytes
  (hex) + ``t_ns`` of receipt/sending on the companion clock.
- ``/core/sample``: every call of FlightCore.on_sample (kind + fields + t_ns) — the replay input.
- ``/core/command``: every FlightCore.command (name, args, t_ns) — replay input.
- ``/core/tick``: every FlightCore.tick deadline t_ns — replay input.
- ``/estimate``, ``/control/diag``, ``/control/setpoint``: outputs of each tick.
- ``/loop/timing``: deadline, start, end, overruns.
- ``/mission/state``, ``/failsafe``: state changes and failsafe events. ``/log``: text log lines.
"""

from __future__ import annotations

from typing import Any, Protocol


class Recorder(Protocol):
    def log(self, topic: str, t_ns: int, fields: dict[str, Any]) -> None:
        """Queue one message; must not block (bounded queue, drops counted)."""

    def log_mavlink(self, direction: str, msg_name: str, fields: dict[str, Any], raw: bytes,
                    t_ns: int) -> None: ...

    def attach(self, name: str, media_type: str, data: bytes) -> None: ...

    def metadata(self, name: str, values: dict[str, str]) -> None: ...

    def close(self) -> None: ...


class NullRecorder:
    """Records nothing (used when no log is asked for, and as the baseline in benchmarks)."""

    def log(self, topic: str, t_ns: int, fields: dict[str, Any]) -> None:
        pass

    def log_mavlink(self, direction: str, msg_name: str, fields: dict[str, Any], raw: bytes,
                    t_ns: int) -> None:
        pass

    def attach(self, name: str, media_type: str, data: bytes) -> None:
        pass

    def metadata(self, name: str, values: dict[str, str]) -> None:
        pass

    def close(self) -> None:
        pass
