"""A chunked MCAP writer that builds each chunk in bulk when it closes: the recorder's file
layer (:class:`~ammr.bridge.recorder.McapRecorder` encodes the messages, this writes them).

Why not mcap's ``Writer``: it builds a ``Message`` object, updates statistics and appends an
index entry per message in Python (~12 us per message on the shared box, at ~10,000
messages/s on a saturated bus). Here a message is one tuple appended to the open chunk; when
the chunk closes, its records, its message indexes and its statistics are made with numpy in a
few array operations. The file is what mcap's writer makes, record for record: the same record
types, in the same places, with every index (Foxglove's indexed reader needs the message
indexes; rosbag2's reader reads in file order, so the records of a chunk stay in arrival --
log-time -- order). The non-message records (header, schemas, channels, metadata,
attachments, the summary) are mcap's own record classes.

Differences from mcap's writer, all allowed by the MCAP spec: Schema and Channel records are
written to the data section when registered (mcap's writer puts them in the next chunk), so a
file cut short before its first chunk still names its channels; the zstd level is a parameter
(mcap's: zstandard's default, 3).

Messages: the caller appends ``(cid, seq, ns, 0, payload)`` to :attr:`ChunkWriter.pending`
for an encoded payload, ``(cid, seq, ns, arbitration_id, data)`` for a ``can_msgs/msg/Frame`` on
a channel declared with :meth:`~ChunkWriter.can_channel` (its CDR payload is packed at chunk
close: one structured array per channel); the caller decides when the chunk closes.
"""

from __future__ import annotations

import struct
import zlib
from collections import defaultdict
from collections.abc import Callable, Sequence
from operator import itemgetter
from typing import IO, Any

import numpy as np
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

__all__ = ["ChunkWriter", "MAGIC", "can_dtype", "gather"]

MAGIC = b"\x89MCAP0\r\n"
_MSG_HEAD = 1 + 8 + 2 + 4 + 8 + 8          # opcode, length, channel, sequence, log time, publish time
_CHUNK_HEAD = struct.Struct("<BQQQQI")      # opcode, length, start, end, uncompressed size, crc
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")
_IDX_HEAD = struct.Struct("<BQHI")          # MessageIndex: opcode, length, channel, byte length of entries
_IDX_ENTRY = np.dtype([("t", "<u8"), ("o", "<u8")])


def can_dtype(frame_id: bytes) -> np.dtype:
    """The Message record of a ``can_msgs/msg/Frame`` with ``header.frame_id = frame_id`` as one
    packed numpy record: record head, CDR encapsulation, stamp, frame_id (NUL-terminated, padded
    to 4), id, is_rtr, is_extended, is_error, dlc, data[8]."""
    n = len(frame_id) + 1
    pad = -(12 + n) % 4
    return np.dtype([("op", "u1"), ("len", "<u8"), ("cid", "<u2"), ("seq", "<u4"), ("lt", "<u8"), ("pt", "<u8"),
                     ("encap", "S4"), ("sec", "<i4"), ("nsec", "<u4"), ("slen", "<u4"), ("name", f"S{n + pad}"),
                     ("id", "<u4"), ("rtr", "u1"), ("ext", "u1"), ("err", "u1"), ("dlc", "u1"), ("data", "S8")])


def gather(values: Sequence, idx: np.ndarray) -> tuple:
    """``values[i] for i in idx`` as a tuple (``operator.itemgetter``: no Python loop)."""
    k = len(idx)
    if k == 0:
        return ()
    if k == 1:
        return (values[int(idx[0])],)
    return itemgetter(*idx.tolist())(values)


class ChunkWriter:
    """See the module docstring. ``compression``: "zstd", "lz4" or "" (none). Not thread-safe:
    the caller serialises (the recorder holds its lock)."""

    def __init__(self, stream: IO[bytes], *, compression: str = "zstd", zstd_level: int = 3,
                 chunk_size: int = 1 << 20) -> None:
        self._stream = stream
        self.compression = compression
        self._compress: Callable[[bytes], bytes] | None
        if compression == "zstd":
            import zstandard

            self._compress = zstandard.ZstdCompressor(level=zstd_level).compress
        elif compression == "lz4":
            import lz4.frame

            self._compress = lz4.frame.compress
        elif compression == "":
            self._compress = None
        else:
            raise ValueError(f"compression {compression!r}")
        self.chunk_size = chunk_size
        self._rb = RecordBuilder()
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self._can: dict[int, tuple[np.dtype, bytes]] = {}   # channel id -> (record dtype, frame_id bytes)
        self.chunk_indexes: list[ChunkIndex] = []
        self._attachment_indexes: list[AttachmentIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self.message_count = 0
        self.channel_counts: dict[int, int] = defaultdict(int)
        self.start_ns = 0
        self.end_ns = 0
        self.metadata_count = 0
        self.attachment_count = 0
        #: The open chunk: one tuple per message, in arrival order -- (cid, seq, ns, 0, payload)
        #: or, for a CAN channel, (cid, seq, ns, arbitration_id, data).
        self.pending: list[tuple] = []

    # -- the data section ---------------------------------------------------------------------
    def _put(self) -> None:
        self._stream.write(self._rb.end())

    def start(self, profile: str, library: str) -> None:
        self._stream.write(MAGIC)
        Header(profile=profile, library=library).write(self._rb)
        self._put()

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        sid = len(self.schemas) + 1
        s = self.schemas[sid] = Schema(id=sid, name=name, encoding=encoding, data=data)
        s.write(self._rb)
        self._put()
        return sid

    def register_channel(self, topic: str, message_encoding: str, schema_id: int,
                         metadata: dict[str, str] | None = None) -> int:
        cid = len(self.channels) + 1
        c = self.channels[cid] = Channel(id=cid, topic=topic, message_encoding=message_encoding,
                                         schema_id=schema_id, metadata=dict(metadata or {}))
        c.write(self._rb)
        self._put()
        return cid

    def can_channel(self, cid: int, frame_id: str) -> int:
        """Declare channel ``cid`` a can_msgs/Frame channel whose frames carry ``frame_id``:
        returns the size of its Message records."""
        name = frame_id.encode()
        dt = can_dtype(name)
        self._can[cid] = (dt, name)
        return dt.itemsize

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        offset = self._stream.tell()
        Metadata(name=name, metadata=data).write(self._rb)
        self._metadata_indexes.append(MetadataIndex(offset=offset, length=self._rb.count, name=name))
        self.metadata_count += 1
        self._put()

    def add_attachment(self, *, create_time: int, log_time: int, name: str, media_type: str, data: bytes) -> None:
        offset = self._stream.tell()
        Attachment(create_time=create_time, log_time=log_time, name=name, media_type=media_type,
                   data=data).write(self._rb)
        self._attachment_indexes.append(AttachmentIndex(offset=offset, length=self._rb.count, create_time=create_time,
                                                        log_time=log_time, data_size=len(data), name=name,
                                                        media_type=media_type))
        self.attachment_count += 1
        self._put()

    # -- chunks -------------------------------------------------------------------------------
    def close_chunk(self) -> bool:
        """Write the open chunk (its records built here, in arrival order) and its message
        indexes. Returns whether there was one."""
        rows = self.pending
        if not rows:
            return False
        self.pending = []
        n = len(rows)
        cols = list(zip(*rows, strict=True))             # cid, seq, ns, fid (0), data (payload)
        cid = np.fromiter(cols[0], np.uint16, n)
        seq = np.fromiter(cols[1], np.uint32, n)
        ns = np.fromiter(cols[2], np.uint64, n)
        c4 = cols[4]
        is_can = np.zeros(n, bool)
        for c in self._can:
            is_can |= cid == c
        can_idx = np.flatnonzero(is_can)
        other_idx = np.flatnonzero(~is_can)
        size = np.empty(n, np.uint64)
        # the CAN frames: one structured array per channel, its records in arrival order
        blocks: dict[int, tuple[memoryview, int]] = {}
        rank = np.zeros(n, np.int64)                  # a CAN frame's place in its channel's block
        if len(can_idx):
            fids = np.fromiter(cols[3], np.uint32, n)
            for c, (dt, name) in self._can.items():
                sel = can_idx[cid[can_idx] == c]
                if not len(sel):
                    continue
                m = len(sel)
                a = np.zeros(m, dt)
                a["op"] = Opcode.MESSAGE
                a["len"] = dt.itemsize - 9
                a["cid"] = c
                a["seq"] = seq[sel]
                t = ns[sel]
                a["lt"] = t
                a["pt"] = t
                a["encap"] = b"\x00\x01\x00\x00"
                a["sec"] = t // 1_000_000_000
                a["nsec"] = t % 1_000_000_000
                a["slen"] = len(name) + 1
                a["name"] = name
                fid = fids[sel]
                a["id"] = fid
                a["ext"] = fid > 0x7FF
                datas = gather(c4, sel)
                a["dlc"] = np.fromiter(map(len, datas), np.uint8, m)
                try:
                    a["data"] = datas
                except (TypeError, ValueError):       # bytearray / memoryview payloads
                    a["data"] = [bytes(x) for x in datas]
                size[sel] = dt.itemsize
                rank[sel] = np.arange(m)
                blocks[c] = (memoryview(a.tobytes()), dt.itemsize)
        # the encoded payloads: a record head each
        payloads = gather(c4, other_idx)
        plen = np.fromiter(map(len, payloads), np.uint64, len(payloads))
        size[other_idx] = plen + _MSG_HEAD
        heads = memoryview(b"")                       # (no encoded message in this chunk)
        if len(other_idx):
            head = np.zeros(len(other_idx), np.dtype([("op", "u1"), ("len", "<u8"), ("cid", "<u2"), ("seq", "<u4"),
                                                       ("lt", "<u8"), ("pt", "<u8")]))
            head["op"] = Opcode.MESSAGE
            head["len"] = plen + (_MSG_HEAD - 9)
            head["cid"] = cid[other_idx]
            head["seq"] = seq[other_idx]
            head["lt"] = head["pt"] = ns[other_idx]
            heads = memoryview(head.tobytes())
            rank[other_idx] = np.arange(len(other_idx))
        end = np.cumsum(size)
        offset = end - size
        total = int(end[-1])
        # the chunk in arrival order: runs of consecutive frames of one CAN channel are slices of
        # its block; each encoded message is its head and its payload
        brk = np.ones(n, bool)
        brk[1:] = (cid[1:] != cid[:-1]) | ~is_can[1:] | ~is_can[:-1]
        starts = np.flatnonzero(brk).tolist()
        pieces: list[Any] = []
        put = pieces.append
        cl, rl, cn = cid.tolist(), rank.tolist(), is_can.tolist()
        for s0, s1 in zip(starts, starts[1:] + [n], strict=True):
            r = rl[s0]
            if cn[s0]:
                mv, sz = blocks[cl[s0]]
                put(mv[r * sz: (r + s1 - s0) * sz])
            else:
                put(heads[r * _MSG_HEAD: (r + 1) * _MSG_HEAD])
                put(payloads[r])
        data = b"".join(pieces)
        t_start, t_end = int(ns.min()), int(ns.max())
        crc = zlib.crc32(data)
        comp = self._compress(data) if self._compress is not None else data
        cname = self.compression.encode()
        stream = self._stream
        chunk_start = stream.tell()
        body = 8 + 8 + 8 + 4 + 4 + len(cname) + 8 + len(comp)
        stream.write(_CHUNK_HEAD.pack(Opcode.CHUNK, body, t_start, t_end, total, crc))
        stream.write(_U32.pack(len(cname)) + cname + _U64.pack(len(comp)))
        stream.write(comp)
        chunk_len = 9 + body
        # the message indexes, one per channel in the chunk (channel order, as mcap's writer's
        # first-seen order does not matter to readers: each names its channel)
        idx_start = chunk_start + chunk_len
        parts = []
        offsets: dict[int, int] = {}
        pos = idx_start
        order = np.argsort(cid, kind="stable")
        cs = cid[order]
        bounds = np.flatnonzero(np.diff(cs)) + 1
        for grp in np.split(order, bounds):
            c = int(cid[grp[0]])
            e = np.empty(len(grp), _IDX_ENTRY)
            e["t"] = ns[grp]
            e["o"] = offset[grp]
            raw = e.tobytes()
            rec = _IDX_HEAD.pack(Opcode.MESSAGE_INDEX, 2 + 4 + len(raw), c, len(raw)) + raw
            offsets[c] = pos
            pos += len(rec)
            parts.append(rec)
            self.channel_counts[c] += len(grp)
        stream.write(b"".join(parts))
        self.chunk_indexes.append(ChunkIndex(
            message_start_time=t_start, message_end_time=t_end, chunk_start_offset=chunk_start,
            chunk_length=chunk_len, message_index_offsets=offsets, message_index_length=pos - idx_start,
            compression=self.compression, compressed_size=len(comp), uncompressed_size=total))
        if self.message_count == 0 or t_start < self.start_ns:
            self.start_ns = t_start
        self.end_ns = max(self.end_ns, t_end)
        self.message_count += n
        return True

    # -- the summary --------------------------------------------------------------------------
    def finish(self) -> None:
        """Close the open chunk, then DataEnd, the summary (schemas, channels, statistics, chunk,
        attachment and metadata indexes, summary offsets) and the footer, as mcap's writer."""
        self.close_chunk()
        DataEnd(data_section_crc=0).write(self._rb)
        self._put()
        stream = self._stream
        summary_start = stream.tell()
        sb = RecordBuilder()
        offsets: list[SummaryOffset] = []

        def group(opcode: int, records: Any) -> None:
            start = sb.count
            for r in records:
                r.write(sb)
            offsets.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + start,
                                         group_length=sb.count - start))

        group(Opcode.SCHEMA, self.schemas.values())
        group(Opcode.CHANNEL, self.channels.values())
        group(Opcode.STATISTICS, [Statistics(
            message_count=self.message_count, schema_count=len(self.schemas), channel_count=len(self.channels),
            attachment_count=self.attachment_count, metadata_count=self.metadata_count,
            chunk_count=len(self.chunk_indexes), message_start_time=self.start_ns, message_end_time=self.end_ns,
            channel_message_counts=dict(self.channel_counts))])
        group(Opcode.CHUNK_INDEX, self.chunk_indexes)
        group(Opcode.ATTACHMENT_INDEX, self._attachment_indexes)
        group(Opcode.METADATA_INDEX, self._metadata_indexes)
        summary_offset_start = summary_start + sb.count
        for o in offsets:
            o.write(sb)
        summary = sb.end()
        crc = zlib.crc32(summary)
        crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 8 + 8 + 4, summary_start, summary_offset_start), crc)
        stream.write(summary)
        Footer(summary_start=summary_start, summary_offset_start=summary_offset_start, summary_crc=crc).write(self._rb)
        self._put()
        stream.write(MAGIC)
