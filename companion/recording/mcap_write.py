"""What the recorder needs around mcap's ``Writer``: bounded summary memory and a no-file stand-in.

The mcap ``Writer`` keeps every chunk's index as Python objects until the summary is written;
:func:`pack_chunk_indexes` keeps them as the bytes the summary will hold instead, so a long flight's
recorder does not grow. :class:`NoFileWriter` and :class:`NoFile` let the recorder feed only a
live view, with no log file.
"""

from __future__ import annotations

from typing import Any

from mcap.data_stream import RecordBuilder
from mcap.records import ChunkIndex

__all__ = ["PackedRecords", "pack_chunk_indexes", "NoFileWriter", "NoFile"]


class PackedRecords:
    """Summary records already serialized: what the mcap ``Writer`` keeps per chunk, packed.

    The ``Writer`` keeps one :class:`mcap.records.ChunkIndex` per chunk for the summary (a
    dataclass with a dict of message-index offsets per channel: ~2.6 KB of Python objects per
    chunk with ~30 channels, ~0.4 MB per minute at the 2-3 chunks/s of a flight). Stored as the
    bytes the summary will hold it is ~0.4 KB. ``Writer.finish`` only calls ``write(builder)`` on
    each entry of its list, so one of these in place of the ChunkIndex objects writes the same
    summary, byte for byte.
    """

    __slots__ = ("data", "count")

    def __init__(self) -> None:
        self.data = bytearray()
        self.count = 0

    def write(self, stream: RecordBuilder) -> None:
        stream.write(bytes(self.data))


class NoFileWriter:
    """Stands in for the mcap ``Writer`` when only the live view is wanted (no ``--log``)."""

    def __init__(self) -> None:
        self._ids = 0

    def _next(self) -> int:
        self._ids += 1
        return self._ids

    def start(self, *a: Any, **k: Any) -> None:
        pass

    def register_schema(self, *a: Any, **k: Any) -> int:
        return self._next()

    def register_channel(self, *a: Any, **k: Any) -> int:
        return self._next()

    def add_message(self, *a: Any, **k: Any) -> None:
        pass

    add_metadata = add_attachment = flush = finish = add_message


class NoFile:
    """Stands in for the log file when there is none (``fileno`` raises: no fsync)."""

    def flush(self) -> None:
        pass

    def close(self) -> None:
        pass

    def fileno(self) -> int:
        raise OSError("no log file")


def pack_chunk_indexes(writer: Any, packed: PackedRecords) -> None:
    """Replace the Writer's per-chunk ChunkIndex objects by their serialized bytes (bounded
    memory: ~0.4 KB per chunk instead of ~2.6 KB). Leaves the list alone if it is not what
    mcap 1.x keeps there (another mcap version: correct output wins over memory)."""
    lst = getattr(writer, "_Writer__chunk_indices", None)
    if not isinstance(lst, list) or not lst:
        return
    new = lst[1:] if lst[0] is packed else lst
    if not new or not all(type(ci) is ChunkIndex for ci in new):
        return
    b = RecordBuilder()
    for ci in new:
        ci.write(b)
    packed.data += b.end()
    packed.count += len(new)
    lst[:] = [packed]
