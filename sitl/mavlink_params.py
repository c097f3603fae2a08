"""Parameter protocol of the SITL autopilot: PARAM_REQUEST_LIST / _READ, PARAM_SET, PARAM_VALUE.

Follows src/modules/mavlink/mavlink_parameters.cpp of PX4-Autopilot: values are byte-wise encoded
(INT32 as its bits in the float field), a PARAM_SET is answered with PARAM_VALUE on every port (also
when rejected: the current value), unknown names and type mismatches get a STATUSTEXT. The list is
sent a few values per physics step (:meth:`sitl.mavlink_port.Port._emit_params`).
"""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING, Any

from pymavlink.dialects.v20 import common as mavlink

if TYPE_CHECKING:
    from sitl.mavlink_port import Port

__all__ = ["ParamProtocol"]

log = logging.getLogger("sitl.mavlink_endpoint")  # the endpoint's logger: one name for its records

M = mavlink


class ParamProtocol:
    """Mixin of :class:`sitl.mavlink_endpoint.MavlinkEndpoint`: the parameter protocol."""

    def param_value_msg(self, name: str):
        ps = self.ctx.params
        return M.MAVLink_param_value_message(name.encode("ascii"), ps.wire_value(name),
                                             ps.type_of(name), len(ps), ps.index_of(name))

    def _param_name(self, raw: Any) -> str:
        if isinstance(raw, bytes):
            raw = raw.split(b"\x00", 1)[0].decode("ascii", "replace")
        return str(raw).split("\x00", 1)[0]

    def _on_param_request_list(self, port: Port, m) -> None:
        if not self._for_us(m.target_system, m.target_component):
            self.stats["ignored_other_target"] += 1
            return
        port._param_queue.clear()
        port._param_queue.extend(range(len(self.ctx.params)))

    def _on_param_request_read(self, port: Port, m) -> None:
        if not self._for_us(m.target_system, m.target_component):
            self.stats["ignored_other_target"] += 1
            return
        ps = self.ctx.params
        idx = int(m.param_index)
        if idx >= 0:
            if idx >= len(ps):
                self.statustext(6, f"[pm] unknown param index: {idx}")
                return
            name = ps.name_at(idx)
        else:
            name = self._param_name(m.param_id)
            if name not in ps:
                self.statustext(6, f"[pm] unknown param: {name}"[:50])
                return
        port.send(self.param_value_msg(name))

    def _on_param_set(self, port: Port, m) -> None:
        if not self._for_us(m.target_system, m.target_component):
            self.stats["ignored_other_target"] += 1
            return
        ps = self.ctx.params
        name = self._param_name(m.param_id)
        if name not in ps:
            self.statustext(6, f"[pm] unknown param: {name}"[:50])
            return
        if int(m.param_type) != ps.type_of(name):
            self.statustext(6, f"[pm] param types mismatch param: {name}"[:50])
            return
        try:
            ps.set_from_wire(name, float(m.param_value), int(m.param_type))
        except ValueError as exc:
            self.statustext(4, f"[pm] rejected {name}"[:50])
            log.warning("PARAM_SET %s rejected: %s", name, exc)
        self.broadcast(self.param_value_msg(name))
