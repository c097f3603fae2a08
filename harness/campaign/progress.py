"""A text progress bar with rate and ETA on stderr (redrawn in place on a terminal, one line every
few seconds otherwise)."""

from __future__ import annotations

import sys
import time
from typing import TextIO


def format_duration(seconds: float) -> str:
    if not seconds == seconds or seconds == float("inf"):
        return "--"
    s = int(round(seconds))
    h, rem = divmod(s, 3600)
    m, s = divmod(rem, 60)
    return f"{h}h{m:02d}m" if h else (f"{m}m{s:02d}s" if m else f"{s}s")


class Progress:
    """``update(ok)`` once per finished run; ``close()`` ends the line.

    Parameters
    ----------
    total : int
    stream : text stream, default stderr
    enabled : bool
    label : str
    min_interval_s : float
        Redraw at most this often on a terminal; on a pipe, one line per ``10 * min_interval_s``.
    """

    def __init__(self, total: int, stream: TextIO | None = None, enabled: bool = True,
                 label: str = "campaign", min_interval_s: float = 0.5,
                 clock=time.monotonic) -> None:
        self.total, self.label, self.enabled = total, label, enabled
        self.stream = stream if stream is not None else sys.stderr
        self.clock = clock
        self.t0 = clock()
        self.done = self.ok = 0
        self._tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._interval = min_interval_s if self._tty else 10 * min_interval_s
        self._last = -1e9

    def rate_per_min(self) -> float:
        dt = self.clock() - self.t0
        return 60.0 * self.done / dt if dt > 0 else float("nan")

    def eta_s(self) -> float:
        dt = self.clock() - self.t0
        return dt / self.done * (self.total - self.done) if self.done else float("nan")

    def line(self, width: int = 24) -> str:
        frac = self.done / self.total if self.total else 1.0
        fill = int(round(frac * width))
        bar = "#" * fill + "." * (width - fill)
        return (f"{self.label} [{bar}] {self.done}/{self.total} {100 * frac:3.0f}%  ok {self.ok}  "
                f"failed {self.done - self.ok}  {self.rate_per_min():.1f} landings/min  "
                f"elapsed {format_duration(self.clock() - self.t0)}  ETA {format_duration(self.eta_s())}")

    def update(self, ok: bool) -> None:
        self.done += 1
        self.ok += bool(ok)
        now = self.clock()
        if self.enabled and (now - self._last >= self._interval or self.done == self.total):
            self._last = now
            self._draw()

    def _draw(self) -> None:
        if self._tty:
            self.stream.write("\r" + self.line() + "\x1b[K")
        else:
            self.stream.write(self.line() + "\n")
        self.stream.flush()

    def close(self) -> None:
        if self.enabled and self._tty:
            self.stream.write("\n")
            self.stream.flush()
