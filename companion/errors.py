"""Exception tree of the companion. Only ``companion.cli.main`` turns these into exit codes.

The root and :class:`ConfigError` live in :mod:`mavcommon.errors` because the shared signing-key and
``.params`` file code raises them too.
"""

from __future__ import annotations

from mavcommon.errors import CompanionError, ConfigError

__all__ = ["CompanionError", "ConfigError", "DimensionError", "LinkError", "LinkTimeout",
           "CommandRejected", "FailsafeError"]


class DimensionError(CompanionError, ValueError):
    """A matrix or vector has the wrong shape; the message says expected vs actual."""


class LinkError(CompanionError):
    """The MAVLink link failed (cannot open, peer gone, malformed URL)."""


class LinkTimeout(LinkError, TimeoutError):
    """A request over the link got no answer in time."""


class CommandRejected(LinkError):
    """The autopilot answered a COMMAND_LONG with a result other than ACCEPTED."""

    def __init__(self, command: int, result: int, text: str = "") -> None:
        self.command = command
        self.result = result
        super().__init__(text or f"command {command} rejected with MAV_RESULT {result}")


class FailsafeError(CompanionError):
    """The mission was aborted by a failsafe; ``reason`` says which."""

    def __init__(self, reason: str) -> None:
        self.reason = reason
        super().__init__(reason)
