"""Python :mod:`logging` into the log: records become ``/log`` messages (``foxglove.Log``)."""

from __future__ import annotations

import logging
from typing import Any

from companion.recording.schemas import fox_level

__all__ = ["McapLogHandler"]


class McapLogHandler(logging.Handler):
    """A :class:`logging.Handler` that forwards records to ``/log`` (foxglove.Log) of a recorder.

    Parameters
    ----------
    recorder : McapRecorder (or any object with ``log(topic, t_ns, fields)``)
    clock : object with ``now_ns()``, optional
        The application clock for log_time. Default: the newest ``t_ns`` the recorder has seen,
        which keeps log lines on the application's timeline without needing the clock.
    level : int
    """

    def __init__(self, recorder: Any, clock: Any = None, level: int = logging.NOTSET) -> None:
        super().__init__(level)
        self.recorder = recorder
        self.clock = clock

    def emit(self, record: logging.LogRecord) -> None:
        try:
            msg = self.format(record) if self.formatter is not None else record.getMessage()
            if record.exc_info and self.formatter is None:
                msg = f"{msg}\n{logging.Formatter().formatException(record.exc_info)}"
            if self.clock is not None:
                t_ns = self.clock.now_ns()
            else:
                t_ns = getattr(self.recorder, "last_t_ns", 0)
            self.recorder.log("/log", t_ns, {"level": fox_level(record.levelno), "message": msg,
                                             "name": record.name, "file": record.pathname or "",
                                             "line": record.lineno or 0})
        except Exception:  # noqa: BLE001 (logging must never raise)
            self.handleError(record)
