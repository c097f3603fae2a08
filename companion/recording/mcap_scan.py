"""A fast walk over the records of an MCAP file (top level and inside chunks), tolerant of a cut tail.

:class:`McapScanner` is a hand-written record walk instead of ``mcap.stream_reader.StreamReader``:
the same records, but messages of unneeded channels are never looked at. A chunk whose Message
Index records follow it (the MCAP writers write one per channel per chunk) and whose channels are
all known is read through the index: only the wanted messages are sliced out (by offset, so the
call order is the recorded one), the others are just counted. Any other chunk (no or incomplete
index, a channel first seen in it, an index that does not match) is walked record by record. The
channels come from the summary when the file has one. Like the StreamReader recovery loop it stops
at the first incomplete record, so a crash-truncated file yields every complete chunk.

What a message means is the subclass's business: :meth:`McapScanner.channel` gives each channel a
handler code (:data:`H_IGNORE`: count only, :data:`H_RAW`: keep the payload in ``raw``, anything
else: hand it to :meth:`McapScanner.decode_batch` / :meth:`McapScanner.decode`).
"""

from __future__ import annotations

import io
import struct
from typing import Any

from mcap.data_stream import ReadDataStream
from mcap.records import Attachment, Header, Metadata

from companion.recording.errors import ReplayError

__all__ = ["MAGIC", "H_IGNORE", "H_RAW", "McapScanner"]

MAGIC = b"\x89MCAP0\r\n"
#: handler codes the walker itself acts on (a subclass numbers its own from 2 on)
H_IGNORE, H_RAW = 0, 1
_OP_HEADER, _OP_FOOTER, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK = 0x01, 0x02, 0x04, 0x05, 0x06
_OP_MESSAGE_INDEX, _OP_ATTACHMENT, _OP_METADATA, _OP_DATA_END = 0x07, 0x09, 0x0C, 0x0F
_MSG_HEAD = struct.Struct("<HIQQ")     # channel_id, sequence, log_time, publish_time
_CHUNK_HEAD = struct.Struct("<QQQI")   # message start/end time, uncompressed size, crc
_U16, _U32, _U64 = struct.Struct("<H"), struct.Struct("<I"), struct.Struct("<Q")
_OPLEN = struct.Struct("<BQ")
_IDX_ENTRY = struct.Struct("<QQ")      # message index entry: log_time, offset in the chunk
_FOOTER = struct.Struct("<BQQQI")      # opcode, length, summary start, summary offset start, crc


class McapScanner:
    """Walks MCAP records; the subclass says per channel what to do with its messages.

    ``raw`` (topic -> ``[(log_time, payload), ...]``) receives the :data:`H_RAW` messages;
    ``counts`` (channel id -> messages) counts all of them. Subclasses implement :meth:`channel`,
    :meth:`decode` and :meth:`decode_batch`, and may override the ``on_*`` hooks.
    """

    def __init__(self, raw: dict[str, list[tuple[int, bytes]]]) -> None:
        self.raw = raw
        self.handlers: dict[int, int] = {}
        self.topic_of: dict[int, str] = {}
        self.counts: dict[int, int] = {}
        self.n_messages = 0
        self.t_min: int | None = None
        self.t_max: int | None = None
        self.indexed_chunks = 0
        self.walked_chunks = 0

    # ----------------------------------------------------------- what the subclass decides
    def channel(self, cid: int, topic: str, encoding: str) -> None:
        """A channel record: set ``handlers[cid]`` (and ``topic_of``, ``counts``; see :meth:`add_channel`)."""
        raise NotImplementedError

    def decode(self, h: int, log_time: int, data: bytes) -> None:
        """One message of a decoded channel (handler ``h``)."""
        raise NotImplementedError

    def decode_batch(self, batch: list[tuple[int, int, bytes]]) -> None:
        """The decoded channels' messages of one chunk, ``(handler, log_time, payload)`` in file order."""
        raise NotImplementedError

    def on_metadata(self, name: str, values: dict[str, str]) -> None:
        """A top-level Metadata record."""

    def on_attachment(self, name: str, media_type: str, data: bytes) -> None:
        """A top-level Attachment record."""

    def on_header(self, library: str) -> None:
        """The Header record."""

    def on_chunk(self, offset: int) -> None:
        """After each chunk (``offset``: bytes of the file read so far)."""

    # ----------------------------------------------------------- the walk
    def add_channel(self, cid: int, topic: str, h: int) -> None:
        """Register channel ``cid`` of ``topic`` with handler ``h`` (for :meth:`channel`)."""
        self.topic_of[cid] = topic
        self.counts.setdefault(cid, 0)
        if h == H_RAW:
            self.raw.setdefault(topic, [])
        self.handlers[cid] = h

    def _times(self, t_lo: int, t_hi: int) -> None:
        if self.t_min is None or t_lo < self.t_min:
            self.t_min = t_lo
        if self.t_max is None or t_hi > self.t_max:
            self.t_max = t_hi

    def message(self, cid: int, log_time: int, data: bytes) -> None:
        """One top-level (unchunked) message."""
        h = self.handlers.get(cid)
        self.counts[cid] = self.counts.get(cid, 0) + 1
        self.n_messages += 1
        self._times(log_time, log_time)
        if h is None or h == H_IGNORE:     # (None: message before its channel)
            return
        if h == H_RAW:
            self.raw.setdefault(self.topic_of[cid], []).append((log_time, data))
            return
        self.decode(h, log_time, data)

    def records(self, buf: bytes | memoryview, off: int, n: int, top: bool) -> tuple[int, bool]:
        """Walk records in ``buf[off:n]``; returns (offset reached, data end seen).

        Raises ValueError if a record runs past ``n`` (inside a chunk: a damaged chunk). The
        messages of decoded channels found are handed over together at the end (one
        :meth:`decode_batch` call).
        """
        batch: list[tuple[int, int, bytes]] = []
        add = batch.append
        try:
            if top:
                return self._walk(buf, off, n, top, add)
            self._walk_chunk(buf, n, add)
            return n, False
        finally:
            if batch:
                self.decode_batch(batch)

    def _walk_chunk(self, buf: bytes, n: int, add: Any) -> None:
        """The hot loop: records of one decompressed chunk (messages, channels, schemas)."""
        unpack_oplen, unpack_head = _OPLEN.unpack_from, _MSG_HEAD.unpack_from
        handlers, counts, raw = self.handlers, self.counts, self.raw
        topic_of = self.topic_of
        off = 0
        while off + 9 <= n:
            op, length = unpack_oplen(buf, off)
            body = off + 9
            off = body + length
            if off > n:
                raise ValueError("record runs past the end of its chunk")
            if op == _OP_MESSAGE:
                cid, _seq, log_time, _pub = unpack_head(buf, body)
                h = handlers.get(cid)
                if h == H_IGNORE:
                    counts[cid] += 1
                elif h == H_RAW:
                    counts[cid] += 1
                    raw[topic_of[cid]].append((log_time, buf[body + 22:off]))
                elif h is None:                 # before its channel record: count only
                    counts[cid] = counts.get(cid, 0) + 1
                else:
                    counts[cid] += 1
                    add((h, log_time, buf[body + 22:off]))
            elif op == _OP_CHANNEL:
                self._channel_record(buf, body)

    def _walk(self, buf: bytes | memoryview, off: int, n: int, top: bool, add: Any) -> tuple[int, bool]:
        unpack_oplen, unpack_head = _OPLEN.unpack_from, _MSG_HEAD.unpack_from
        handlers, counts, raw = self.handlers, self.counts, self.raw
        topic_of = self.topic_of
        pending: tuple[int, int] | None = None    # a top-level chunk waiting for its message indexes
        index: dict[int, tuple[int, int]] = {}    # its indexes: channel id -> (entries offset, count)
        while off + 9 <= n:
            op, length = unpack_oplen(buf, off)
            body = off + 9
            end = body + length
            if end > n:
                if top:
                    if pending is not None:         # its index may be cut short: walk the chunk
                        self._chunk(buf, pending[0], pending[1], None)
                    return off, False
                raise ValueError("record runs past the end of its chunk")
            if top:
                if op == _OP_MESSAGE_INDEX and pending is not None:
                    (cid,) = _U16.unpack_from(buf, body)
                    (nbytes,) = _U32.unpack_from(buf, body + 2)
                    if 6 + nbytes <= length:
                        index[cid] = (body + 6, nbytes // 16)
                    off = end
                    continue
                if pending is not None:             # the chunk's index run is over: read the chunk
                    self._chunk(buf, pending[0], pending[1], index)
                    pending, index = None, {}
                if op == _OP_CHUNK:
                    pending = (body, end)
                    off = end
                    continue
            if op == _OP_MESSAGE and not top:
                cid, _seq, log_time, _pub = unpack_head(buf, body)
                h = handlers.get(cid)
                if h is None:                   # before its channel record: count only
                    counts[cid] = counts.get(cid, 0) + 1
                else:
                    counts[cid] += 1
                    if h == H_RAW:
                        raw.setdefault(topic_of[cid], []).append((log_time, buf[body + 22:end]))
                    elif h != H_IGNORE:
                        add((h, log_time, buf[body + 22:end]))
            elif op == _OP_MESSAGE:
                cid, _seq, log_time, _pub = unpack_head(buf, body)
                self.message(cid, log_time, bytes(buf[body + 22:end]))
            elif op == _OP_CHUNK:
                self._chunk(buf, body, end, None)
            elif op == _OP_CHANNEL:
                self._channel_record(buf, body)
            elif top and op in (_OP_DATA_END, _OP_FOOTER):
                return end, True
            elif top and op == _OP_METADATA:
                md = Metadata.read(ReadDataStream(io.BytesIO(bytes(buf[body:end]))))
                self.on_metadata(md.name, dict(md.metadata))
            elif top and op == _OP_ATTACHMENT:
                at = Attachment.read(ReadDataStream(io.BytesIO(bytes(buf[body:end]))))
                self.on_attachment(at.name, at.media_type, at.data)
            elif top and op == _OP_HEADER:
                hd = Header.read(ReadDataStream(io.BytesIO(bytes(buf[body:end]))))
                self.on_header(hd.library)
            off = end
        if pending is not None:
            self._chunk(buf, pending[0], pending[1], None)
        return off, False

    def _chunk(self, buf: bytes | memoryview, off: int, end: int,
               index: dict[int, tuple[int, int]] | None) -> None:
        t_start, t_end, usize, _crc = _CHUNK_HEAD.unpack_from(buf, off)
        off += 28
        comp, off = _read_str(buf, off)
        (clen,) = _U64.unpack_from(buf, off)
        off += 8
        if off + clen > end:
            raise ValueError("chunk data runs past its record")
        data = _decompress(comp, bytes(buf[off:off + clen]), usize)
        before = sum(self.counts.values())
        if not (index and self._chunk_indexed(buf, index, data)):
            self.walked_chunks += 1
            self.records(data, 0, len(data), top=False)
        got = sum(self.counts.values()) - before
        if got:
            self.n_messages += got
            self._times(t_start, t_end)
        self.on_chunk(end)

    def _chunk_indexed(self, buf: bytes | memoryview, index: dict[int, tuple[int, int]],
                       data: bytes) -> bool:
        """Read one decompressed chunk through its message indexes; False: walk it instead."""
        handlers = self.handlers
        if any(cid not in handlers for cid in index):
            return False        # a channel first seen here: its record is in this chunk, walk it
        n = len(data)
        unpack_oplen = _OPLEN.unpack_from
        iter_entries = _IDX_ENTRY.iter_unpack
        calls: list[tuple[int, int, int]] = []          # (offset, handler, log_time)
        raws: list[tuple[str, list[tuple[int, bytes]]]] = []
        counted: list[tuple[int, int]] = []
        try:
            for cid, (start, count) in index.items():
                counted.append((cid, count))
                h = handlers[cid]
                if h == H_IGNORE or count == 0:
                    continue
                entries = iter_entries(buf[start:start + 16 * count])
                if h == H_RAW:
                    got = []
                    for log_time, o in entries:
                        op, length = unpack_oplen(data, o)
                        e = o + 9 + length
                        if op != _OP_MESSAGE or e > n:
                            return False
                        got.append((o, log_time, data[o + 31:e]))
                    got.sort()
                    raws.append((self.topic_of[cid], [(t, d) for _, t, d in got]))
                else:
                    calls.extend((o, h, log_time) for log_time, o in entries)
            calls.sort()
            batch = []
            add = batch.append
            for o, h, log_time in calls:
                op, length = unpack_oplen(data, o)
                e = o + 9 + length
                if op != _OP_MESSAGE or e > n:
                    return False
                add((h, log_time, data[o + 31:e]))
        except struct.error:
            return False
        counts, raw = self.counts, self.raw
        for cid, count in counted:
            counts[cid] += count
        for topic, msgs in raws:
            raw[topic].extend(msgs)
        if batch:
            self.decode_batch(batch)
        self.indexed_chunks += 1
        return True

    def summary_channels(self, buf: bytes) -> None:
        """Register the channels of the summary section (a complete file), so that every chunk can
        be read through its index. A missing or unreadable summary is ignored (chunks are walked)."""
        n = len(buf)
        if n < len(MAGIC) * 2 + _FOOTER.size or buf[n - len(MAGIC):] != MAGIC:
            return
        try:
            op, length, start, _ofs, _crc = _FOOTER.unpack_from(buf, n - len(MAGIC) - _FOOTER.size)
            if op != _OP_FOOTER or length != 20 or start == 0 or not len(MAGIC) <= start < n:
                return
            off, stop = start, n - len(MAGIC) - _FOOTER.size
            while off + 9 <= stop:
                op, length = _OPLEN.unpack_from(buf, off)
                body = off + 9
                off = body + length
                if off > stop:
                    return
                if op == _OP_CHANNEL:
                    self._channel_record(buf, body)
        except (struct.error, UnicodeDecodeError):
            return

    def _channel_record(self, buf: bytes | memoryview, off: int) -> None:
        (cid,) = _U16.unpack_from(buf, off)
        off += 4                                  # id, schema id
        topic, off = _read_str(buf, off)
        enc, off = _read_str(buf, off)
        self.channel(cid, topic, enc)


def _read_str(buf: bytes, off: int) -> tuple[str, int]:
    (n,) = _U32.unpack_from(buf, off)
    off += 4
    return buf[off:off + n].decode("utf-8", "replace"), off + n


def _decompress(comp: str, data: bytes, usize: int) -> bytes:
    if comp == "":
        return data
    if comp == "zstd":
        import zstandard
        return zstandard.decompress(data, max_output_size=usize)
    if comp == "lz4":
        import lz4.frame
        return lz4.frame.decompress(data)
    raise ReplayError(f"unsupported chunk compression {comp!r}")

