"""Ctrl-C / SIGTERM while a mission flies: the first hands the vehicle to PX4, a second stops now."""

from __future__ import annotations

import asyncio
import signal
import sys

__all__ = ["stop_on_signals"]


def stop_on_signals(stop: asyncio.Event) -> None:
    """Install SIGINT/SIGTERM handlers on the running loop: the first sets ``stop`` (the mission
    hands the vehicle to PX4 and ends), a second cancels the calling task (stop now). Where the
    loop cannot take signal handlers (not the main thread, or the platform) nothing is installed."""
    loop = asyncio.get_running_loop()
    main_task = asyncio.current_task()
    presses = 0

    def on_sigint() -> None:
        nonlocal presses
        presses += 1
        if presses == 1:
            print("Ctrl-C: handing the vehicle to PX4 and stopping (press again to stop now)", file=sys.stderr)
            stop.set()
        elif main_task is not None:
            main_task.cancel()

    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            loop.add_signal_handler(sig, on_sigint)
        except (NotImplementedError, RuntimeError):
            pass
