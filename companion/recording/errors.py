"""The two errors of the recording package: a log that cannot be written, one that cannot be replayed."""

from __future__ import annotations

from companion.errors import CompanionError

__all__ = ["RecordingError", "ReplayError"]


class RecordingError(CompanionError, OSError):
    """The log file cannot be created or written."""


class ReplayError(CompanionError):
    """The log cannot be replayed (missing, empty, not MCAP, or without the needed topics)."""
