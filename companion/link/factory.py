"""One entry point that picks a link backend: ``open_link(url, backend=...)``."""

from __future__ import annotations

from typing import Any

from companion.clock import Clock
from companion.errors import LinkError
from companion.link.base import AutopilotLink
from companion.link.transport import Transport

BACKENDS = ("pymavlink", "mavsdk")


def open_link(url: str | Transport, backend: str = "pymavlink", clock: Clock | None = None,
              **kw: Any) -> AutopilotLink:
    """Build (not start) an :class:`AutopilotLink`; ``await link.start()`` opens it.

    Parameters
    ----------
    url : str or Transport
        MAVSDK-style URL; the pymavlink backend also takes a Transport (e.g. MemoryTransport).
    backend : "pymavlink" or "mavsdk"
    clock : Clock, optional
        Injected clock (default MonotonicClock).
    **kw
        Passed to :class:`~companion.link.pymavlink_link.PymavlinkLink` or
        :class:`~companion.link.mavsdk_link.MavsdkLink` (sysid, compid, stream_rates, ...).

    Raises
    ------
    LinkError
        Unknown backend, malformed URL, or a Transport given to the MAVSDK backend.
    """
    if backend == "pymavlink":
        from companion.link.pymavlink_link import PymavlinkLink

        return PymavlinkLink(url, clock=clock, **kw)
    if backend == "mavsdk":
        if not isinstance(url, str):
            raise LinkError("the MAVSDK backend takes a URL, not a Transport object")
        from companion.link.mavsdk_link import MavsdkLink

        return MavsdkLink(url, clock=clock, **kw)
    raise LinkError(f"unknown link backend {backend!r} (expected one of {', '.join(BACKENDS)})")
