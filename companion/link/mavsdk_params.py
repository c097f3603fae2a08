"""Parameters of :class:`~companion.link.mavsdk_link.MavsdkLink` through MAVSDK's Param plugin.

The Param calls have no callback form, so each runs in the loop's default executor (which the
link enlarges at start). MAVSDK applies its own timeouts and retries and waits for the echoed
PARAM_VALUE; only INT32 and REAL32 parameters exist in its API.
"""

from __future__ import annotations

import asyncio
from typing import Any, Callable

from companion.errors import LinkError, LinkTimeout
from companion.link.link_core import LinkBase


class MavsdkParams(LinkBase):
    """Parameter reads, writes and the full list over ``self._param`` (a sync ``Param`` plugin)."""

    _loop: asyncio.AbstractEventLoop | None
    _param: Any

    async def _param_call(self, fn: Callable[..., Any], *args: Any, what: str) -> Any:
        from mavsdk.plugins.param import ParamError

        self._require_target()
        assert self._loop is not None
        try:
            return await self._loop.run_in_executor(None, fn, *args)
        except ParamError as exc:
            if exc.result.name == "TIMEOUT":
                raise LinkTimeout(f"{what}: timeout (MAVSDK)") from exc
            raise LinkError(f"{what}: {exc.result.name} (MAVSDK)") from exc

    async def param_read(self, name: str, timeout_s: float = 1.0) -> tuple[float | int, int]:
        """``get_param_int``, falling back to ``get_param_float`` on WRONG_TYPE -> (value, 6 or 9).

        MAVSDK applies its own timeout/retries; ``timeout_s`` is not used.
        """
        from mavsdk.plugins.param import ParamError

        self._require_target()
        assert self._loop is not None
        try:
            v = await self._loop.run_in_executor(None, self._param.get_param_int, name)
            return int(v), 6
        except ParamError as exc:
            if exc.result.name != "WRONG_TYPE":
                if exc.result.name == "TIMEOUT":
                    raise LinkTimeout(f"param_read({name}): timeout (MAVSDK)") from exc
                raise LinkError(f"param_read({name}): {exc.result.name} (MAVSDK)") from exc
        v = await self._param_call(self._param.get_param_float, name, what=f"param_read({name})")
        return float(v), 9

    async def param_set(self, name: str, value: float | int, param_type: int,
                        timeout_s: float = 1.0) -> float | int:
        """``set_param_int`` (MAV_PARAM_TYPE_INT32 = 6) or ``set_param_float`` (REAL32 = 9); MAVSDK
        waits for the echoed PARAM_VALUE. Returns the value read back."""
        if param_type == 6:
            if isinstance(value, float) and value != int(value):
                raise ValueError(f"INT32 parameter {name} needs an integer value, got {value!r}")
            await self._param_call(self._param.set_param_int, name, int(value), what=f"param_set({name})")
        elif param_type == 9:
            await self._param_call(self._param.set_param_float, name, float(value), what=f"param_set({name})")
        else:
            raise ValueError(f"MAVSDK backend supports MAV_PARAM_TYPE 6 (INT32) and 9 (REAL32), got {param_type}")
        self._notify_out("PARAM_SET", {"mavpackettype": "PARAM_SET", "param_id": name,
                                       "param_value": value, "param_type": param_type})
        echo, _ = await self.param_read(name)
        return echo

    async def param_fetch_all(self, timeout_s: float = 30.0) -> dict[str, tuple[float | int, int]]:
        """``Param.get_all_params`` -> name -> (value, MAV_PARAM_TYPE)."""
        ap = await self._param_call(self._param.get_all_params, what="get_all_params")
        out: dict[str, tuple[float | int, int]] = {p.name: (int(p.value), 6) for p in ap.int_params}
        out.update({p.name: (float(p.value), 9) for p in ap.float_params})
        return out
