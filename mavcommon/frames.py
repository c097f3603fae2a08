"""Wire size of MAVLink 2 frames and the byte rate of a serial line: the arithmetic of a link budget.

A MAVLink 2 frame is 10 header bytes + payload + 2 CRC bytes, plus a 13-byte signature when signed.
MAVLink 2 trims trailing zero bytes of the payload; a budget cannot count on that, so it uses the
full payload (extensions included) as the worst case. A UART sends 10 bits per byte (8N1: start,
8 data, stop).
"""

from __future__ import annotations

from pymavlink.dialects.v20 import common as _common

__all__ = ["HEADER_CRC_BYTES", "SIGNATURE_BYTES", "BITS_PER_BYTE", "payload_bytes", "frame_bytes",
           "line_bytes_s"]

HEADER_CRC_BYTES = 12
SIGNATURE_BYTES = 13
BITS_PER_BYTE = 10


def payload_bytes(msg_id: int) -> int:
    """Full (untrimmed) payload length of message ``msg_id``, extensions included (KeyError if unknown)."""
    return int(_common.mavlink_map[msg_id].unpacker.size)


def frame_bytes(msg_id: int, signed: bool = False) -> int:
    """Worst-case MAVLink 2 frame length of ``msg_id`` on the wire, bytes."""
    return payload_bytes(msg_id) + HEADER_CRC_BYTES + (SIGNATURE_BYTES if signed else 0)


def line_bytes_s(baud: int) -> float:
    """Bytes per second one direction of an 8N1 serial line carries at ``baud``."""
    return baud / BITS_PER_BYTE
