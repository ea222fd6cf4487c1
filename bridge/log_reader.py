"""Reading field-session logs: an MCAP file written by :class:`~ammr.bridge.recorder.McapRecorder`
(or any ros2msg MCAP file), its CAN frames decoded with the spec's codec, and the offline replay
of a session through a fresh :class:`~ammr.bridge.core.BridgeCore` -- the library beside the
writer; ``ammr log`` (tools/log_cmd.py) is its command line.

A log that did not finish (the robot lost power) has no summary: the reader then reads it
linearly as far as it goes and says so.

Raw frames come in either of the recorder's layouts: one ``can_msgs/msg/Frame`` per frame
(``/can/<bus>/rx|tx``) or ``ammr_msgs/msg/CanFrameBatch`` (``/can/<bus>/rx|tx/batch``, the
recorder's ``can_layout="batch"``); :func:`iter_can_frames`, :func:`replay` and
:func:`iter_decoded_lines` give the same frames from both.
"""

from __future__ import annotations

import itertools
import json
import math
import struct
import sys
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, NamedTuple, Self

import numpy as np

from ammr.errors import InputError

MCAP_MAGIC = b"\x89MCAP0\r\n"
#: Replay by nearest time (a sniffer's log): the share of recorded /odom samples that must pair.
NEAREST_COVERAGE = 0.95


def _format_message(msg: Any) -> str:
    parts = []
    for f in fields(msg):
        v = getattr(msg, f.name)
        if hasattr(v, "name") and hasattr(v, "value"):   # enum
            v = v.name
        elif isinstance(v, float):
            v = repr(v)
        parts.append(f"{f.name}={v}")
    return f"{type(msg).__name__}(" + ", ".join(parts) + ")"


@dataclass
class TopicInfo:
    topic: str
    schema: str
    encoding: str
    count: int = 0
    first_ns: int | None = None
    last_ns: int | None = None


class LogFile:
    """An MCAP log opened for reading (see the module docstring). Use as a context manager."""

    def __init__(self, path: str | Path) -> None:
        from mcap.reader import make_reader

        self.path = Path(path)
        if not self.path.exists():
            raise InputError(f"{self.path}: no such file", field="FILE", value=str(self.path))
        if self.path.is_dir():
            raise InputError(f"{self.path}: is a directory, not an MCAP file", field="FILE", value=str(self.path))
        self._f = open(self.path, "rb")  # noqa: SIM115 - closed by close() / __exit__
        try:
            magic = self._f.read(len(MCAP_MAGIC))
            if magic != MCAP_MAGIC:
                raise InputError(f"{self.path}: not an MCAP file (it does not start with the MCAP magic bytes)",
                                 field="FILE", value=str(self.path))
            self._f.seek(0)
            self.reader = make_reader(self._f)
            # one mcap_ros2 decoder per channel and its schema's name, made on first use (decode_payload)
            self._decoders: dict[int, tuple[Any, str]] = {}
            self._decoder_factory: Any = None
            try:
                self.header = self.reader.get_header()
            except Exception as exc:  # noqa: BLE001 - mcap raises several kinds on a bad header
                raise InputError(f"{self.path}: not a readable MCAP file ({exc})", field="FILE",
                                 value=str(self.path)) from None
            try:
                self.summary = self.reader.get_summary()
                self.finished = True
            except Exception:  # noqa: BLE001 - no footer: the recording did not finish
                self.summary = None
                self.finished = False
            self.truncated_at: int | None = None
            self._schemas: dict | None = None
            self._topics: dict[str, TopicInfo] | None = None
            self.metadata = self._read_metadata()
        except BaseException:
            self._f.close()
            raise
        rec = self.metadata.get("ammr.recording", {})
        try:
            self.t0_ns: int | None = int(rec["t0_unix_ns"])
        except (KeyError, ValueError):
            self.t0_ns = None

    def close(self) -> None:
        self._f.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- records ----------------------------------------------------------------------------
    def _linear(self, decode: bool, topics: list[str] | None) -> Iterator[tuple[Any, Any, Any, Any]]:
        """Records in file order, up to where an unfinished file ends."""
        from mcap.reader import NonSeekingReader

        self._f.seek(0)
        r = NonSeekingReader(self._f)
        try:
            for schema, channel, message in r.iter_messages(topics, log_time_order=False):
                yield schema, channel, message, self.decode(schema, channel, message) if decode else None
        except InputError:       # a message that does not decode: not where the file ends
            raise
        except Exception:  # noqa: BLE001 - the unfinished end of the file
            self.truncated_at = self._f.tell()

    def decode(self, schema: Any, channel: Any, message: Any) -> Any:
        """One message decoded with mcap_ros2 (:meth:`decode_payload`)."""
        return self.decode_payload(channel, message.log_time, message.data, schema)

    def decode_payload(self, channel: Any, log_time: int, data: bytes, schema: Any = None) -> Any:
        """``data``, a message of ``channel`` at ``log_time``, decoded with mcap_ros2 (one decoder
        per channel, made on first use; ``schema``: the channel's, else looked up). A message that
        does not decode, or a channel nothing decodes, is an :class:`InputError` naming the file,
        the topic and the log time (mcap_ros2 raises struct, index or unicode errors)."""
        entry = self._decoders.get(channel.id)
        if entry is None:
            from mcap_ros2.decoder import DecoderFactory

            if schema is None:
                schema = self.schema_of(channel)
            if self._decoder_factory is None:
                self._decoder_factory = DecoderFactory()
            dec = self._decoder_factory.decoder_for(channel.message_encoding, schema)
            if dec is None:
                raise InputError(f"{self.path}: topic {channel.topic} cannot be decoded (message encoding "
                                 f"{channel.message_encoding!r}, schema encoding "
                                 f"{schema.encoding if schema is not None else None!r}; ROS 2 CDR is read)",
                                 field="FILE", value=str(self.path))
            entry = self._decoders[channel.id] = (dec, schema.name)
        try:
            return entry[0](data)
        except Exception as exc:  # noqa: BLE001 - mcap_ros2 raises several kinds
            raise InputError(f"{self.path}: a {channel.topic} message at log time {log_time} does not "
                             f"decode as {entry[1]} ({exc or type(exc).__name__})", field="FILE",
                             value=str(self.path)) from None

    def _read_metadata(self) -> dict[str, dict[str, str]]:
        out: dict[str, dict[str, str]] = {}
        if self.summary is not None:
            for m in self.reader.iter_metadata():
                out[m.name] = dict(m.metadata)
            return out
        from mcap.records import Metadata
        from mcap.stream_reader import StreamReader

        self._f.seek(0)
        try:
            for rec in StreamReader(self._f).records:
                if isinstance(rec, Metadata):
                    out[rec.name] = dict(rec.metadata)
        except Exception:  # noqa: BLE001, S110 - the unfinished end of the file: keep what was read
            pass
        return out

    def messages(self, topics: list[str] | None = None, *, decode: bool = True) -> Iterator[tuple[Any, Any, Any, Any]]:
        """``(schema, channel, message, decoded or None)`` in log-time order (file order for an
        unfinished file)."""
        if self.summary is None:
            yield from self._linear(decode, topics)
            return
        try:
            for schema, channel, message in self.reader.iter_messages(topics, log_time_order=True):
                yield schema, channel, message, self.decode(schema, channel, message) if decode else None
        except InputError:
            raise
        except Exception as exc:  # noqa: BLE001 - mcap, zstandard and lz4 raise their own kinds
            raise InputError(f"{self.path}: a chunk does not read ({type(exc).__name__}: {exc}; "
                             "`ammr log repair` keeps the chunks that read)", field="FILE",
                             value=str(self.path)) from None

    def topics(self) -> dict[str, TopicInfo]:
        """Every channel with its schema and message count (and first/last log time). Counted
        once per open file (an unfinished one is read to its end for it)."""
        if self._topics is None:
            self._topics = self._count_topics()
        return dict(self._topics)

    def _count_topics(self) -> dict[str, TopicInfo]:
        out: dict[str, TopicInfo] = {}
        if self.summary is not None:
            stats = self.summary.statistics
            counts = stats.channel_message_counts if stats is not None else {}
            for cid, ch in sorted(self.summary.channels.items()):
                sch = self.summary.schemas.get(ch.schema_id)
                out[ch.topic] = TopicInfo(ch.topic, sch.name if sch else "", sch.encoding if sch else "",
                                          counts.get(cid, 0))
            if stats is None:
                for _, ch, msg, _ in self.messages(decode=False):
                    out[ch.topic].count += 1
            return out
        for sch, ch, msg, _ in self.messages(decode=False):
            ti = out.get(ch.topic)
            if ti is None:
                ti = out[ch.topic] = TopicInfo(ch.topic, sch.name if sch else "", sch.encoding if sch else "")
            ti.count += 1
            ti.first_ns = msg.log_time if ti.first_ns is None else min(ti.first_ns, msg.log_time)
            ti.last_ns = msg.log_time if ti.last_ns is None else max(ti.last_ns, msg.log_time)
        return out

    def schema_of(self, channel: Any) -> Any:
        """The Schema record of ``channel``."""
        if self.summary is not None:
            return self.summary.schemas.get(channel.schema_id)
        if self._schemas is None:
            from mcap.records import Schema
            from mcap.stream_reader import StreamReader

            self._schemas = {}
            self._f.seek(0)
            try:
                for rec in StreamReader(self._f).records:
                    if isinstance(rec, Schema):
                        self._schemas[rec.id] = rec
            except Exception:  # noqa: BLE001, S110 - the unfinished end of the file
                pass
        return self._schemas.get(channel.schema_id)

    def check_topics(self, wanted: list[str] | None) -> list[str] | None:
        if not wanted:
            return None
        have = self.topics()
        for t in wanted:
            if t not in have:
                raise InputError(f"topic {t!r} is not in {self.path} (topics: {', '.join(have) or 'none'})",
                                 field="topic", value=t)
        return wanted

    def t_s(self, ns: int) -> float:
        """Runner time of a log time (``t0_unix_ns`` from the metadata; else the first message)."""
        if self.t0_ns is None:
            self.t0_ns = self._first_ns()
        return (ns - self.t0_ns) / 1e9

    def _first_ns(self) -> int:
        if self.summary is not None and self.summary.statistics is not None:
            return self.summary.statistics.message_start_time
        for _, _, msg, _ in self.messages(decode=False):
            return msg.log_time
        return 0

    def warn_truncated(self) -> None:
        if not self.finished:
            where = f" (readable up to byte {self.truncated_at})" if self.truncated_at else ""
            print(f"warning: {self.path} did not finish (no summary): read linearly{where}", file=sys.stderr)


def to_dict(obj: Any) -> Any:
    """A decoded ROS 2 message (mcap_ros2's generated classes) -> plain dicts and lists."""
    slots = getattr(type(obj), "__slots__", None)
    if slots and not isinstance(obj, (str, bytes)):
        return {k: to_dict(getattr(obj, k)) for k in slots}
    if isinstance(obj, (bytes, bytearray, memoryview)):
        return list(bytes(obj))
    if isinstance(obj, (list, tuple)):
        return [to_dict(x) for x in obj]
    return obj


def _is_can(topic: str, schema_name: str) -> bool:
    """A raw-frame topic of either layout: can_msgs/Frame (one frame per message) or
    ammr_msgs/CanFrameBatch (the recorder's ``can_layout="batch"``)."""
    return schema_name in _CAN_SCHEMAS or schema_name in _BATCH_SCHEMAS


def _is_batch(schema_name: str) -> bool:
    return schema_name in _BATCH_SCHEMAS


def _direction(topic: str) -> str:
    """rx/tx of ``/can/<bus>/rx`` or ``/can/<bus>/rx/batch``."""
    parts = topic.rsplit("/", 2)
    return parts[-2] if parts[-1] == "batch" and len(parts) == 3 else parts[-1]


_CAN_SCHEMAS = ("can_msgs/msg/Frame", "can_msgs/Frame")
_BATCH_SCHEMAS = ("ammr_msgs/msg/CanFrameBatch", "ammr_msgs/CanFrameBatch")
_CAN_HEAD = struct.Struct("<4siII")
_CAN_TAIL = struct.Struct("<I???B8s")


def parse_can_frame(data: bytes) -> tuple[str, int, bool, bool, bool, int, bytes]:
    """A ``can_msgs/msg/Frame`` CDR payload -> ``(frame_id, id, is_rtr, is_extended, is_error,
    dlc, data[:dlc])``. Written out by hand (two struct unpacks) rather than mcap_ros2's
    interpreted decoder, which costs ~15x more per frame: replay, export and play read every frame
    of a log. Raises ``ValueError`` on a payload that is not one (the caller falls back)."""
    if len(data) < 28 or data[1] != 1:       # little-endian plain CDR only
        raise ValueError("not a little-endian CDR can_msgs/Frame")
    _, _, _, n = _CAN_HEAD.unpack_from(data, 0)
    end = 16 + n
    off = end + (-(end - 4) % 4)
    fid, rtr, ext, err, dlc, payload = _CAN_TAIL.unpack_from(data, off)
    if n == 0 or data[end - 1] != 0:
        raise ValueError("bad frame_id string")
    return data[16:end - 1].decode(), fid, rtr, ext, err, dlc, payload[:dlc]


def decode_can_frame(log: "LogFile", channel: Any, log_time: int,
                     payload: bytes) -> tuple[str, int, bool, bool, bool, int, bytes]:
    """:func:`parse_can_frame`, else mcap_ros2's decoder (big-endian CDR, a writer's other
    layout: :meth:`LogFile.decode_payload`), else an :class:`InputError` that names the file, the
    topic and the log time."""
    try:
        return parse_can_frame(payload)
    except (ValueError, struct.error, UnicodeDecodeError):
        pass
    d = log.decode_payload(channel, log_time, payload)
    try:
        dlc = int(d.dlc)
        return (d.header.frame_id, int(d.id), bool(d.is_rtr), bool(d.is_extended), bool(d.is_error), dlc,
                bytes(d.data)[:dlc])
    except Exception as exc:  # noqa: BLE001 - decoded, but not a frame's fields (another schema)
        raise InputError(f"{log.path}: a {channel.topic} message at log time {log_time} is not a "
                         f"can_msgs/Frame ({exc or type(exc).__name__})", field="FILE",
                         value=str(log.path)) from None


class CanRecord(NamedTuple):
    """One raw frame of a log: ``t_s`` on the recording's clock, ``log_time_ns``, the bus
    (``header.frame_id``, else the channel's ``bus`` metadata), rx/tx (the topic's last part).
    A named tuple: built in C, ~5x cheaper than a frozen dataclass, for every frame of a log."""

    t_s: float
    log_time_ns: int
    bus: str
    direction: str
    arbitration_id: int
    data: bytes
    is_extended: bool
    is_remote: bool
    is_error: bool
    dlc: int


def can_topics(log: "LogFile", direction: str | None = None) -> list[str]:
    """The raw CAN topics of ``log`` (can_msgs/Frame or ammr_msgs/CanFrameBatch), optionally
    only ``rx`` or ``tx``."""
    return [t for t, ti in log.topics().items() if _is_can(t, ti.schema)
            and (direction is None or _direction(t) == direction)]


_MSG_HEAD = struct.Struct("<HIQQ")
_REC_HEAD = struct.Struct("<BQ")
_CHUNK_HEAD = struct.Struct("<QQQII")


def iter_can_frames(log: "LogFile", topics: list[str] | None = None) -> Iterator[CanRecord]:
    """Every raw CAN frame of ``topics`` (default: all CAN topics, of either layout: one
    can_msgs/Frame per frame or ammr_msgs/CanFrameBatch) in log-time order (file order for an
    unfinished log)."""
    if topics is None:
        topics = can_topics(log)
    if not topics:
        return
    if log.t0_ns is None:
        log.t0_ns = log._first_ns()
    frames, batched = _split_layouts(log, topics)
    if batched:
        got = _records_of(log, _batch_groups(log, batched))
        if not frames:
            yield from got
            return
        import heapq

        yield from heapq.merge(iter_can_frames(log, frames), got, key=_log_time)
        return
    fast = _fast_frames(log, topics)
    if fast is not None:
        yield from fast
        return
    yield from _frames_via_mcap(log, topics)


def _log_time(r: CanRecord) -> int:
    return r.log_time_ns


def _split_layouts(log: "LogFile", topics: list[str]) -> tuple[list[str], list[str]]:
    """``topics`` as (one frame per message, batches)."""
    info = log.topics()
    batched = [t for t in topics if t in info and _is_batch(info[t].schema)]
    return [t for t in topics if t not in batched], batched


def _can_groups(log: "LogFile", topics: list[str]) -> Iterator[tuple] | None:
    """The frames of ``topics`` in log-time order as numpy-made batches (:func:`_can_batches`'s
    tuples) when they are all of one layout and the fast path reads them; else None."""
    frames, batched = _split_layouts(log, topics)
    if batched and not frames:
        return _batch_groups(log, batched)
    if frames and not batched:
        return _can_batches(log, frames)
    return None


def parse_can_batch(data: bytes) -> tuple[int, str, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                                          np.ndarray, np.ndarray]:
    """An ``ammr_msgs/msg/CanFrameBatch`` CDR payload -> ``(stamp_ns, frame_id, times_ns (int64,
    stamp + cumulative dt_ns), id, dlc, data (n x 8 uint8), is_rtr, is_extended, is_error)``
    with numpy (mcap_ros2's interpreted decoder reads the arrays element by element). Raises
    ``ValueError`` on a payload that is not one in little-endian CDR (the caller falls back)."""
    if len(data) < 48 or data[1] != 1:
        raise ValueError("not a little-endian CDR CanFrameBatch")
    sec, nsec, k = struct.unpack_from("<iII", data, 4)
    end = 16 + k
    if k == 0 or end > len(data) or data[end - 1] != 0:
        raise ValueError("bad frame_id string")
    name = data[16:end - 1].decode()
    o = end
    out = []
    n = None
    for dtype, per in (("<u4", 1), ("<u4", 1), ("u1", 1), ("u1", 8), ("u1", 1), ("u1", 1), ("u1", 1)):
        o += -o % 4                     # (the 4-byte encapsulation header keeps CDR's alignment)
        (m,) = _U32.unpack_from(data, o)
        o += 4
        if n is None:
            n = m
        if m != n * per:
            raise ValueError(f"array of {m} elements for {n} frames")
        width = np.dtype(dtype).itemsize
        if o + m * width > len(data):
            raise ValueError("cut short")
        out.append(np.frombuffer(data, dtype, m, o))
        o += m * width
    dt, fid, dlc, d, rtr, ext, err = out
    stamp = sec * 1_000_000_000 + nsec
    times = stamp + np.cumsum(dt, dtype=np.int64)
    return stamp, name, times, fid, dlc, d.reshape(-1, 8), rtr != 0, ext != 0, err != 0


def _batch_arrays(log: "LogFile", channel: Any, log_time: int, payload: bytes) -> tuple:
    """One batch message -> ``(times, id, dlc, data, rtr, ext, err, bus)``."""
    try:
        _, name, *arrays = parse_can_batch(payload)
    except (ValueError, struct.error, UnicodeDecodeError):
        d = log.decode_payload(channel, log_time, payload)
        try:
            n = len(d.dt_ns)
            data = np.frombuffer(bytes(d.data), np.uint8)
            if not (len(d.id) == len(d.dlc) == len(d.is_rtr) == len(d.is_extended) == len(d.is_error) == n
                    and len(data) == 8 * n):
                raise ValueError(f"arrays of {len(d.dt_ns)}, {len(d.id)}, {len(d.dlc)}, {len(data)} (data) elements")
        except Exception as exc:  # noqa: BLE001 - decoded, but not a batch's fields or lengths
            raise InputError(f"{log.path}: a {channel.topic} message at log time {log_time} is not a "
                             f"CanFrameBatch of 8 data bytes per frame ({exc})", field="FILE",
                             value=str(log.path)) from None
        stamp = d.header.stamp.sec * 1_000_000_000 + d.header.stamp.nanosec
        name = d.header.frame_id
        arrays = [stamp + np.cumsum(np.array(d.dt_ns, np.int64)), np.array(d.id, np.uint32),
                  np.array(d.dlc, np.uint8), data.reshape(-1, 8), np.array(d.is_rtr, bool),
                  np.array(d.is_extended, bool), np.array(d.is_error, bool)]
    return (*arrays, name or channel.metadata.get("bus", "can0"))


def _batch_groups(log: "LogFile", topics: list[str]) -> Iterator[tuple]:
    """The frames of the CanFrameBatch topics ``topics`` in log-time order, in :func:`_can_batches`'s
    tuples: the batches (through the message indexes, else mcap's reader: an unfinished file)
    expanded with numpy, those that overlap in time merged frame by frame (a stable sort: ties
    keep the batches' order)."""
    group: list[tuple] = []
    group_end = -1
    for channel, log_time, payload in _batch_messages(log, topics):
        arrays = _batch_arrays(log, channel, log_time, payload)
        if not len(arrays[0]):
            continue
        if group and int(arrays[0][0]) >= group_end:
            yield _merge_batch_group(group)
            group = []
        group_end = max(group_end, int(arrays[0].max()))
        group.append((*arrays, _direction(channel.topic)))
    if group:
        yield _merge_batch_group(group)


def _batch_messages(log: "LogFile", topics: list[str]) -> Iterator[tuple[Any, int, bytes]]:
    """``(channel, log_time, payload)`` of the batch topics ``topics`` in log-time order."""
    raw = _indexed_raw(log, topics, _BATCH_SCHEMAS)
    if raw is not None:
        return raw
    return ((ch, m.log_time, m.data) for _, ch, m, _ in log.messages(topics, decode=False))


def _merge_batch_group(group: list[tuple]) -> tuple:
    if len(group) == 1:
        times, fid, dlc, data, rtr, ext, err, bus, direction = group[0]
        order = None if bool((np.diff(times) >= 0).all()) else np.argsort(times, kind="stable")
        n = len(times)
        buses, dirs = [bus] * n, [direction] * n
    else:
        cols = [np.concatenate([g[k] for g in group]) for k in range(7)]
        times, fid, dlc, data, rtr, ext, err = cols
        buses = [g[7] for g in group for _ in range(len(g[0]))]
        dirs = [g[8] for g in group for _ in range(len(g[0]))]
        order = np.argsort(times, kind="stable")
    if order is not None:
        times, fid, dlc, data, rtr, ext, err = (a[order] for a in (times, fid, dlc, data, rtr, ext, err))
        ol = order.tolist()
        buses, dirs = [buses[i] for i in ol], [dirs[i] for i in ol]
    data = np.ascontiguousarray(data).view("V8").ravel().tolist()
    return (times.astype(np.uint64), fid.tolist(), dlc.tolist(), data, rtr.tolist(), ext.tolist(), err.tolist(),
            buses, dirs)


def batch_frame_counts(log: "LogFile") -> dict[str, int]:
    """Frames per CanFrameBatch topic (each batch's count read from its payload)."""
    topics = [t for t, ti in log.topics().items() if _is_batch(ti.schema)]
    out = dict.fromkeys(topics, 0)
    if topics:
        for channel, log_time, payload in _batch_messages(log, topics):
            out[channel.topic] += len(_batch_arrays(log, channel, log_time, payload)[0])
    return out


def _fast_frames(log: "LogFile", topics: list[str]) -> Iterator[CanRecord] | None:
    """The frames of a finished file through :func:`_can_batches` (else :func:`_fast_raw`;
    None: use mcap's reader)."""
    batches = _can_batches(log, topics)
    if batches is not None:
        return _records_of(log, batches)
    raw = _fast_raw(log, topics, ("can_msgs/msg/Frame", "can_msgs/Frame"))
    if raw is None:
        return None
    return _fast_can(log, raw)


def _records_of(log: "LogFile", batches: Iterator[tuple]) -> Iterator[CanRecord]:
    t0 = log.t0_ns
    for lt, fid, dlc, data, rtr, ext, err, bus, direction in batches:
        ts = ((lt.astype(np.int64) - t0) / 1e9).tolist()
        for t, ln, i, n, d, r, x, e, b, dr in zip(ts, lt.tolist(), fid, dlc, data, rtr, ext, err, bus, direction,
                                                  strict=True):
            yield CanRecord(t, ln, b, dr, i, d if n == 8 else d[:n], x, r, e, n)


def _can_batches(log: "LogFile", topics: list[str]) -> Iterator[tuple] | None:
    """The can_msgs/Frame messages of ``topics`` in log-time order, in batches (a chunk, or chunks
    that overlap in time), parsed with numpy through the message indexes: replay reads every rx
    frame, and a Python loop over every record of every chunk (:func:`_fast_gen`) cost more than
    the bridge core itself. Each batch: ``(log_time array, id, dlc, data (8 bytes), is_rtr,
    is_extended, is_error, bus, direction)`` lists. A chunk whose records are not the simple
    layout (a frame_id of another length, big-endian CDR) is parsed record by record instead.
    None when the file has no message indexes or is not the simple case of :func:`_fast_raw`."""
    found = _readable_chunks(log, topics, _CAN_SCHEMAS)
    return None if found is None else _can_batch_gen(log, *found)


def _gather(b: np.ndarray, offs: np.ndarray, width: int, dtype: str) -> np.ndarray:
    """The ``width``-byte little-endian values at byte offsets ``offs`` of ``b``."""
    return b[offs[:, None] + np.arange(width)].view(dtype).ravel()


def _lazy_zstd() -> Callable[[], Any]:
    """A zstd decompressor made on first use (a file without zstd chunks never imports it)."""
    dec: list[Any] = []

    def zd() -> Any:
        if not dec:
            import zstandard

            dec.append(zstandard.ZstdDecompressor())
        return dec[0]

    return zd


def _chunk_records(log: "LogFile", ci: Any, zd: Any) -> bytes:
    """The records of the chunk ``ci`` points at, decompressed and checked against its CRC. A
    chunk that is not one, or does not decompress, is an :class:`InputError` naming its offset."""
    f = log._f
    f.seek(ci.chunk_start_offset)
    rec = f.read(ci.chunk_length)
    try:
        if len(rec) < 9 + 32 or rec[0] != 6:          # the Chunk opcode
            raise ValueError("no chunk record there")
        _, _, usize, crc, clen = _CHUNK_HEAD.unpack_from(rec, 9)
        comp = rec[9 + 32: 9 + 32 + clen].decode()
        (rlen,) = struct.unpack_from("<Q", rec, 9 + 32 + clen)
        body = rec[9 + 40 + clen: 9 + 40 + clen + rlen]
        if comp == "zstd":
            buf = zd().decompress(body, max_output_size=usize)
        elif comp == "lz4":
            import lz4.frame

            buf = lz4.frame.decompress(body)
        else:
            buf = body
    except Exception as exc:  # noqa: BLE001 - struct, zstandard and lz4 raise their own kinds
        raise InputError(f"{log.path}: chunk at byte {ci.chunk_start_offset} is corrupt ({exc or type(exc).__name__}; "
                         "`ammr log repair` keeps the chunks that read)", field="FILE", value=str(log.path)) from None
    if crc:
        import zlib

        if zlib.crc32(buf) != crc:
            raise InputError(f"{log.path}: chunk at byte {ci.chunk_start_offset} fails its CRC", field="FILE",
                             value=str(log.path))
    return buf


def _can_batch_gen(log: "LogFile", chunks: list, want: dict) -> Iterator[tuple]:
    f = log._f
    zd = _lazy_zstd()
    group: list[tuple] = []
    group_end = -1
    for ci in chunks:
        cids = [c for c in want if c in ci.message_index_offsets]
        if not cids:
            continue
        if group and ci.message_start_time >= group_end:
            yield _merge(group)
            group = []
        group_end = max(group_end, ci.message_end_time)
        buf = _chunk_records(log, ci, zd)
        b = np.frombuffer(buf, np.uint8)
        for cid in cids:
            f.seek(ci.message_index_offsets[cid])
            head = f.read(15)
            op, _, c, nbytes = struct.unpack("<BQHI", head)
            if op != 7 or c != cid:
                raise InputError(f"{log.path}: bad message index at byte {ci.message_index_offsets[cid]}",
                                 field="FILE", value=str(log.path))
            e = np.frombuffer(f.read(nbytes), np.dtype([("t", "<u8"), ("o", "<u8")]))
            ch = want[cid]
            group.append(_parse_can(log, b, buf, e, ch, ci.chunk_start_offset))
    if group:
        yield _merge(group)


def _parse_can(log: "LogFile", b: np.ndarray, buf: bytes, e: np.ndarray, ch: Any, chunk_off: int) -> tuple:
    """One channel's frames of one chunk: ``(lt, pos, id, dlc, data, rtr, ext, err, bus, direction)``."""
    lt = e["t"].copy()
    o = e["o"].astype(np.int64)
    n = len(o)
    pos = (chunk_off, o)
    direction = _direction(ch.topic)
    ok = n > 0 and int(o.max()) + 31 + 28 <= len(buf)
    if ok:
        p = o + 31                                     # the payloads
        sl = _gather(b, p + 12, 4, "<u4")             # frame_id length (with its NUL)
        k = int(sl[0])
        ok = (bool((b[o] == 5).all()) and bool((_gather(b, o + 9, 2, "<u2") == ch.id).all())
              and bool((_gather(b, o + 15, 8, "<u8") == lt).all()) and bool((b[p + 1] == 1).all())
              and bool((sl == k).all()) and k > 0 and int(o.max()) + 31 + 16 + k + 3 + 16 <= len(buf))
    if ok:
        tail = 16 + k + (-(16 + k - 4) % 4)           # id, is_rtr, is_extended, is_error, dlc, data[8]
        name = buf[int(p[0]) + 16: int(p[0]) + 16 + k]
        ok = name.endswith(b"\0") and bool((b[p + 16 + k - 1] == 0).all())
        if ok:
            same = b[p[:, None] + 16 + np.arange(k)]
            ok = bool((same == np.frombuffer(name, np.uint8)).all())
    if ok:
        t = p + tail
        bus = name[:-1].decode() or ch.metadata.get("bus", "can0")
        data = b[t[:, None] + 8 + np.arange(8)].view("V8").ravel().tolist()
        return (lt, pos, _gather(b, t, 4, "<u4").tolist(), b[t + 7].tolist(), data, b[t + 4].astype(bool).tolist(),
                b[t + 5].astype(bool).tolist(), b[t + 6].astype(bool).tolist(), [bus] * n, [direction] * n)
    # not the simple layout: record by record
    cols: list[list] = [[] for _ in range(8)]
    for off, t_ns in zip(o.tolist(), lt.tolist(), strict=True):
        if off + 31 > len(buf) or buf[off] != 5:
            raise InputError(f"{log.path}: a message index entry of chunk {chunk_off} points at no message "
                             f"record ({ch.topic}, log time {t_ns})", field="FILE", value=str(log.path))
        payload = buf[off + 31: off + 9 + int.from_bytes(buf[off + 1: off + 9], "little")]
        bus_, fid, rtr, ext, err, dlc, d = decode_can_frame(log, ch, t_ns, payload)
        for col, v in zip(cols, (fid, dlc, d.ljust(8, b"\0"), rtr, ext, err,
                                 bus_ or ch.metadata.get("bus", "can0"), direction), strict=True):
            col.append(v)
    return (lt, pos, *cols)


def _merge(group: list[tuple]) -> tuple:
    """Batches of one or more chunks that overlap in time, in log-time order (ties: file order,
    as mcap's reader)."""
    if len(group) == 1 and len(group[0][0]) and bool((np.diff(group[0][0].astype(np.int64)) >= 0).all()):
        lt, _, *rest = group[0]
        return (lt, *rest)
    lt = np.concatenate([g[0] for g in group])
    chunk = np.concatenate([np.full(len(g[0]), g[1][0], np.int64) for g in group])
    moff = np.concatenate([g[1][1] for g in group])
    order = np.lexsort((moff, chunk, lt))
    ol = order.tolist()
    out = [lt[order]]
    for k in range(2, 10):
        col = [x for g in group for x in g[k]]
        out.append([col[i] for i in ol])
    return tuple(out)


def _fast_can(log: "LogFile", raw: Iterator[tuple[Any, int, bytes]], make: Any = None) -> Iterator[Any]:
    """CanRecords (or ``make(fid, data, t_s, bus)`` for each frame: replay builds its Frames
    directly) from raw can_msgs/Frame payloads."""
    t0 = log.t0_ns
    names: dict[tuple[int, bytes], tuple[str, str]] = {}
    head, tail = _CAN_HEAD.unpack_from, _CAN_TAIL.unpack_from
    for ch, lt, data in raw:
        try:
            if len(data) < 28 or data[1] != 1:        # little-endian plain CDR only, as parse_can_frame
                raise ValueError
            sl = head(data, 0)[3]
            e = 16 + sl
            fid, rtr, ext, err, dlc, payload = tail(data, e + (-(e - 4) % 4))
            if sl == 0 or data[e - 1] != 0:
                raise ValueError
            key = (ch.id, data[16: e - 1])
        except (ValueError, struct.error):            # another byte order, or no frame at all
            bus, fid, rtr, ext, err, dlc, payload = decode_can_frame(log, ch, lt, data)
            key = (ch.id, bus.encode())
        nd = names.get(key)
        if nd is None:
            nd = names[key] = (key[1].decode() or ch.metadata.get("bus", "can0"), _direction(ch.topic))
        if make is not None:
            yield make(fid, payload[:dlc], (lt - t0) / 1e9, nd[0])
        else:
            yield CanRecord((lt - t0) / 1e9, lt, nd[0], nd[1], fid, payload[:dlc], ext, rtr, err, dlc)


def _fast_raw(log: "LogFile", topics: list[str], schemas: tuple[str, ...]) -> Iterator[tuple[Any, int, bytes]] | None:
    """``(channel, log_time, payload)`` of ``topics`` in log-time order, read chunk by chunk
    with struct: replay, export and play read every frame, and mcap's reader builds a record
    object for every message of every topic and merges chunks through a heap -- several times the
    bridge core's own cost per frame. Chunks that overlap in time are merged (a stable sort: file
    order among equal times, like mcap's reader). None when the file is not the simple case --
    unfinished, unchunked, a compression or schema not listed -- and mcap's reader is used."""
    found = _readable_chunks(log, topics, schemas, indexed=False)
    return None if found is None else _fast_gen(log, *found)


def _fast_gen(log: "LogFile", chunks: list, want: dict) -> Iterator[tuple[Any, int, bytes]]:
    zd = _lazy_zstd()
    mhead, u64 = _MSG_HEAD.unpack_from, struct.Struct("<Q").unpack_from
    pending: list[tuple[int, Any, bytes]] = []
    pending_end = -1
    for ci in chunks:
        if ci.message_index_offsets and not any(cid in ci.message_index_offsets for cid in want):
            continue                      # no message of these topics in this chunk
        if ci.message_start_time >= pending_end and pending:
            pending.sort(key=_first)      # stable: file order among equal times, as mcap's reader
            for lt, ch, data in pending:
                yield ch, lt, data
            pending = []
        pending_end = max(pending_end, ci.message_end_time)
        buf = _chunk_records(log, ci, zd)
        off, n = 0, len(buf)
        try:
            while off < n:
                op = buf[off]
                (ln,) = u64(buf, off + 1)
                b0 = off + 9
                off = b0 + ln
                if op != 5:                   # a Message record
                    continue
                cid, _seq, lt, _pt = mhead(buf, b0)
                ch = want.get(cid)
                if ch is not None:
                    pending.append((lt, ch, buf[b0 + 22: off]))
        except struct.error as exc:           # (a chunk without a CRC can hold anything)
            raise InputError(f"{log.path}: chunk at byte {ci.chunk_start_offset} is corrupt ({exc})", field="FILE",
                             value=str(log.path)) from None
    pending.sort(key=_first)
    for lt, ch, data in pending:
        yield ch, lt, data


def _first(item: tuple) -> Any:
    return item[0]


def _indexed_raw(log: "LogFile", topics: list[str], schemas: tuple[str, ...]) -> Iterator[tuple[Any, int, bytes]] | None:
    """:func:`_fast_raw` through the message indexes: only the records of ``topics`` are touched
    (/odom is ~4 % of a log's messages). None when the file has no message indexes (or is not
    the simple case)."""
    found = _readable_chunks(log, topics, schemas)
    return None if found is None else _indexed_gen(log, *found)


def _readable_chunks(log: "LogFile", topics: list[str], schemas: tuple[str, ...], *,
                     indexed: bool = True) -> tuple[list, dict] | None:
    """The chunks in file order and the wanted channels ``{id: channel}`` of ``topics``, where
    every chunk has a compression we read (and, if ``indexed``, message indexes) and every wanted
    channel has one of ``schemas``; None otherwise (the caller falls back to mcap's reader)."""
    sm = log.summary
    if sm is None or not sm.chunk_indexes:
        return None
    want = {cid: ch for cid, ch in sm.channels.items() if ch.topic in topics}
    if not want or any(getattr(sm.schemas.get(ch.schema_id), "name", "") not in schemas for ch in want.values()):
        return None
    chunks = sorted(sm.chunk_indexes, key=lambda c: c.chunk_start_offset)
    if any(c.compression not in ("", "zstd", "lz4") or (indexed and not c.message_index_offsets) for c in chunks):
        return None
    return chunks, want


def _indexed_gen(log: "LogFile", chunks: list, want: dict) -> Iterator[tuple[Any, int, bytes]]:
    f = log._f
    zd = _lazy_zstd()
    pending: list[tuple[int, int, int, Any, bytes]] = []
    pending_end = -1
    u64 = struct.Struct("<Q").unpack_from
    for ci in chunks:
        cids = [c for c in want if c in ci.message_index_offsets]
        if not cids:
            continue
        if pending and ci.message_start_time >= pending_end:
            pending.sort(key=_order)
            for lt, _, _, ch, data in pending:
                yield ch, lt, data
            pending = []
        pending_end = max(pending_end, ci.message_end_time)
        buf = _chunk_records(log, ci, zd)
        for cid in cids:
            f.seek(ci.message_index_offsets[cid])
            op, _, c, nbytes = struct.unpack("<BQHI", f.read(15))
            if op != 7 or c != cid:
                raise InputError(f"{log.path}: bad message index at byte {ci.message_index_offsets[cid]}",
                                 field="FILE", value=str(log.path))
            e = np.frombuffer(f.read(nbytes), np.dtype([("t", "<u8"), ("o", "<u8")]))
            ch = want[cid]
            for lt, off in zip(e["t"].tolist(), e["o"].tolist(), strict=True):
                (ln,) = u64(buf, off + 1)
                if buf[off] != 5:
                    raise InputError(f"{log.path}: a message index entry of chunk {ci.chunk_start_offset} points "
                                     "at no message", field="FILE", value=str(log.path))
                pending.append((lt, ci.chunk_start_offset, off, ch, buf[off + 31: off + 9 + ln]))
    pending.sort(key=_order)
    for lt, _, _, ch, data in pending:
        yield ch, lt, data


def _order(item: tuple) -> Any:
    return item[0], item[1], item[2]


_ODOM_POSE = struct.Struct("<7d")


def _odom_poses(log: "LogFile") -> Iterator[tuple[int, float, float, float]]:
    """``(log_time, x, y, yaw)`` of every ``/odom`` message (nav_msgs/Odometry): parsed by hand
    from the fast path's payloads (header stamp, frame_id, child_frame_id, then the pose's 7
    float64), else through mcap_ros2's decoder."""
    raw = (_indexed_raw(log, ["/odom"], ("nav_msgs/msg/Odometry", "nav_msgs/Odometry"))
           or _fast_raw(log, ["/odom"], ("nav_msgs/msg/Odometry", "nav_msgs/Odometry")))
    if raw is not None:
        u32 = _U32.unpack_from
        out = []
        for _, lt, d in raw:
            if d[1] != 1:             # not little-endian CDR: mcap_ros2 reads it
                break
            (n1,) = u32(d, 12)
            o = 16 + n1
            o += -(o - 4) % 4
            (n2,) = u32(d, o)
            o += 4 + n2
            o += -(o - 4) % 8
            px, py, _pz, _qx, _qy, qz, qw = _ODOM_POSE.unpack_from(d, o)
            out.append((lt, px, py, 2.0 * math.atan2(qz, qw) if (qz or qw) else 0.0))
        else:
            yield from out
            return
    for _, _, message, dd in log.messages(["/odom"]):
        p = dd.pose.pose
        q = p.orientation
        yield message.log_time, p.position.x, p.position.y, (2.0 * math.atan2(q.z, q.w) if (q.z or q.w) else 0.0)


_U32 = struct.Struct("<I")


def _frames_via_mcap(log: "LogFile", topics: list[str]) -> Iterator[CanRecord]:
    t0 = log.t0_ns
    for _, channel, message, _ in log.messages(topics, decode=False):
        bus, fid, rtr, ext, err, dlc, data = decode_can_frame(log, channel, message.log_time, message.data)
        yield CanRecord((message.log_time - t0) / 1e9, message.log_time, bus or channel.metadata.get("bus", "can0"),
                        _direction(channel.topic), fid, bytes(data), ext, rtr, err, dlc)


class CanDecoder:
    """Decodes one topic's frames as a listener on the bus: E2E sequences judged in order; a
    frame rejected for its sequence is still shown (decoded without the sequence check)."""

    def __init__(self, spec) -> None:
        from ammr.protocol.codec import Codec

        self.spec = spec
        self.codec = Codec(spec)
        self.passive = Codec(spec)

    def line(self, fid: int, data: bytes, t_s: float) -> str:
        from ammr.errors import AmmrError, SequenceError

        fs = self.spec.by_id.get(fid)
        name = fs.name if fs is not None else "?"
        head = f"0x{fid:03X} {name:<16}"
        try:
            return f"{head} {_format_message(self.codec.decode(fid, data, t_s))}"
        except SequenceError as exc:
            self.passive.reset_e2e([name])
            try:
                msg = self.passive.decode(fid, data, t_s)
            except AmmrError:
                return f"{head} [{len(data)}] {data.hex(' ')}  rejected: {type(exc).__name__}: {exc}"
            return f"{head} {_format_message(msg)}  rejected: {type(exc).__name__}: {exc}"
        except AmmrError as exc:
            return f"{head} [{len(data)}] {data.hex(' ')}  rejected: {type(exc).__name__}: {exc}"


#: ``ammr log decode``: strings longer than this (the URDF on /robot_description) are cut short.
MAX_STRING = 120


def abbreviate(obj: Any, max_chars: int) -> Any:
    """``obj`` (plain dicts, lists, values) with every string longer than ``max_chars`` cut to
    its first ``max_chars`` characters and a note of its full length."""
    if isinstance(obj, str):
        return obj if len(obj) <= max_chars else f"{obj[:max_chars]}... ({len(obj)} chars in all)"
    if isinstance(obj, dict):
        return {k: abbreviate(v, max_chars) for k, v in obj.items()}
    if isinstance(obj, list):
        return [abbreviate(v, max_chars) for v in obj]
    return obj


def iter_decoded_lines(log: LogFile, spec, topics: list[str] | None = None, *,
                       max_string: int | None = None) -> Iterator[str]:
    """One line per message (see ``ammr log decode``); a CanFrameBatch (``can_layout="batch"``)
    gives one line per frame, at the frame's own time among the other messages. ``max_string``:
    cut longer strings (None: print them whole)."""
    import heapq

    decoders: dict[str, CanDecoder] = {}
    waiting: list[tuple[int, int, str, int, bytes]] = []   # batched frames not printed yet (a heap)
    k = 0

    def frame_line(ns: int, topic: str, fid: int, data: bytes) -> str:
        t = log.t_s(ns)
        dec = decoders.get(topic)
        if dec is None:
            dec = decoders[topic] = CanDecoder(spec)
        return f"{t:12.6f}  {topic}  {dec.line(fid, data, t)}"

    for schema, channel, message, decoded in log.messages(topics):
        # a batch's frames span its chunk: each is printed once no later message is earlier
        while waiting and waiting[0][0] <= message.log_time:
            ns, _, wt, fid, data = heapq.heappop(waiting)
            yield frame_line(ns, wt, fid, data)
        t = log.t_s(message.log_time)
        topic = channel.topic
        if schema is not None and _is_batch(schema.name):
            times, fid, dlc, data, *_ = _batch_arrays(log, channel, message.log_time, message.data)
            for ns, i, n, d in zip(times.tolist(), fid.tolist(), dlc.tolist(), data, strict=True):
                heapq.heappush(waiting, (ns, k, topic, i, d[:n].tobytes()))
                k += 1
        elif schema is not None and _is_can(topic, schema.name) and decoded is not None:
            dec = decoders.get(topic)
            if dec is None:
                dec = decoders[topic] = CanDecoder(spec)
            data = bytes(decoded.data)[: decoded.dlc]
            yield f"{t:12.6f}  {topic}  {dec.line(decoded.id, data, t)}"
        elif decoded is not None:
            d = to_dict(decoded)
            if max_string is not None:
                d = abbreviate(d, max_string)
            yield f"{t:12.6f}  {topic}  {json.dumps(d, separators=(', ', ': '))}"
        else:
            yield f"{t:12.6f}  {topic}  ({len(message.data)} bytes, schema {schema.name if schema else 'none'}: " \
                  "not decodable)"
    while waiting:
        ns, _, wt, fid, data = heapq.heappop(waiting)
        yield frame_line(ns, wt, fid, data)


@dataclass
class ReplayResult:
    frames: int = 0                       # rx frames fed to the bridge
    odometry: list = field(default_factory=list)   # (t_s, x, y, yaw, vx, vy, wz) replayed
    recorded: int = 0                     # /odom messages in the log
    compared: int = 0                     # replayed samples with a recorded /odom at the same stamp
    max_position_error_m: float = 0.0
    max_yaw_error_rad: float = 0.0
    unmatched: int = 0                    # replayed samples without a recorded one (or the reverse)
    outside: int = 0                      # replayed samples before the first / after the last recorded one
    nearest: int = 0                      # no stamp in common: pairs matched by nearest time instead
    nearest_max_dt_s: float = 0.0
    nearest_max_position_error_m: float = 0.0
    rx: dict = field(default_factory=dict)
    events: list = field(default_factory=list)
    joints: int = 0
    imu: int = 0
    dose: int = 0
    method: str = "exact"

    @property
    def final_pose(self) -> tuple[float, float, float] | None:
        return self.odometry[-1][1:4] if self.odometry else None


def replay(log: LogFile, spec=None) -> ReplayResult:
    """Feed the recorded rx frames of ``log`` into a fresh BridgeCore (its options from the
    ``ammr.bridge`` metadata) at their recorded times, and compare its odometry with ``/odom``."""
    from ammr.bridge.core import BridgeCore, BridgeOptions
    from ammr.protocol.frame import Frame

    if spec is None:
        from ammr.firmware_spec import default_spec

        spec = default_spec()
    meta = log.metadata.get("ammr.bridge", {})
    method = meta.get("odometry_method", "exact")
    try:
        t0_s = float(meta.get("t0_s", "0.0"))
    except ValueError:
        t0_s = 0.0
    core = BridgeCore(spec, options=BridgeOptions(odometry_method=method), t0_s=t0_s)  # type: ignore[arg-type]
    res = ReplayResult(method=method)
    core.subscribe("odometry", lambda st: res.odometry.append(
        (st.time_s, st.pose.x_m, st.pose.y_m, st.pose.yaw_rad, st.twist.vx_m_s, st.twist.vy_m_s, st.twist.wz_rad_s)))
    core.subscribe("event", res.events.append)
    counts = {"joints": 0, "imu": 0, "dose": 0}
    for topic in counts:
        core.subscribe(topic, lambda _v, k=topic: counts.__setitem__(k, counts[k] + 1))

    topics = log.topics()
    rx_topics = [t for t, ti in topics.items() if _is_can(t, ti.schema) and _direction(t) == "rx"]
    if not rx_topics:
        raise InputError(f"{log.path}: no raw CAN rx topic (/can/<bus>/rx) to replay (topics: "
                         f"{', '.join(topics) or 'none'})", field="FILE", value=str(log.path))
    on_frame = core.on_frame
    n = 0
    if log.t0_ns is None:
        log.t0_ns = log._first_ns()
    batches = _can_groups(log, rx_topics)
    raw = (_fast_raw(log, rx_topics, _CAN_SCHEMAS) if batches is None and not _split_layouts(log, rx_topics)[1]
           else None)
    if batches is not None:           # the Frames straight from numpy batches (the hot path)
        t0 = log.t0_ns
        for lt, fid, dlc, data, _, _, _, bus, _ in batches:
            ts = ((lt.astype(np.int64) - t0) / 1e9).tolist()
            for i, d, k, t, b in zip(fid, data, dlc, ts, bus, strict=True):
                on_frame(Frame(i, d if k == 8 else d[:k], t, b))
            n += len(ts)
    elif raw is not None:             # the Frames straight from the payloads
        for fr in _fast_can(log, raw, Frame):
            on_frame(fr)
            n += 1
    else:
        for fr in iter_can_frames(log, rx_topics):
            on_frame(Frame(fr.arbitration_id, fr.data, fr.t_s, fr.bus))
            n += 1
    res.frames = n
    res.joints, res.imu, res.dose = counts["joints"], counts["imu"], counts["dose"]
    rx = core.state().rx
    res.rx = {f.name: getattr(rx, f.name) for f in fields(rx)}

    if "/odom" in topics:
        recorded: dict[int, tuple[float, float, float]] = {}
        for lt, x, y, yaw in _odom_poses(log):
            recorded[lt] = (x, y, yaw)
        res.recorded = len(recorded)
        t0 = log.t0_ns if log.t0_ns is not None else 0
        lo, hi = (min(recorded), max(recorded)) if recorded else (0, -1)
        for t, x, y, yaw, *_ in res.odometry:
            key = t0 + round(t * 1e9)
            rec = recorded.get(key)
            if rec is None:
                # An unfinished log can end between a frame and the /odom it produced.
                if key < lo or key > hi:
                    res.outside += 1
                else:
                    res.unmatched += 1
                continue
            res.compared += 1
            res.max_position_error_m = max(res.max_position_error_m, math.hypot(x - rec[0], y - rec[1]))
            dyaw = math.remainder(yaw - rec[2], 2 * math.pi)
            res.max_yaw_error_rad = max(res.max_yaw_error_rad, abs(dyaw))
        res.unmatched += res.recorded - res.compared
        if res.compared == 0 and recorded and res.odometry:
            _compare_nearest(res, recorded, t0)
    return res


def _compare_nearest(res: ReplayResult, recorded: dict[int, tuple[float, float, float]], t0: int) -> None:
    """No stamp in common: the rx frames were stamped by someone else than the bridge (a bus
    sniffer). Pair each recorded sample with the replayed one nearest in time (within half the
    recorded period) to say how far apart the two runs are."""
    import bisect

    rep = [t0 + round(o[0] * 1e9) for o in res.odometry]
    keys = sorted(recorded)
    gaps = sorted(b - a for a, b in itertools.pairwise(keys))
    half = gaps[len(gaps) // 2] // 2 if gaps else 10**9
    for key in keys:
        i = bisect.bisect_left(rep, key)
        best = min((j for j in (i - 1, i) if 0 <= j < len(rep)), key=lambda j: abs(rep[j] - key))
        if abs(rep[best] - key) > half:
            continue
        x, y = res.odometry[best][1:3]
        rx, ry, _ = recorded[key]
        res.nearest += 1
        res.nearest_max_dt_s = max(res.nearest_max_dt_s, abs(rep[best] - key) / 1e9)
        res.nearest_max_position_error_m = max(res.nearest_max_position_error_m, math.hypot(x - rx, y - ry))


def replay_matches(res: ReplayResult, tolerance: float) -> bool:
    """The replayed odometry reproduces the recorded one: stamp by stamp (every sample, within
    ``tolerance``), or, when no stamp is in common, by nearest time (``NEAREST_COVERAGE``)."""
    if not res.recorded:
        return True
    if res.compared or not res.nearest:
        return res.compared > 0 and res.max_position_error_m <= tolerance and res.unmatched == 0
    return res.nearest >= NEAREST_COVERAGE * res.recorded and res.nearest_max_position_error_m <= tolerance


def path_and_dose(log: LogFile) -> tuple[list[tuple[float, float, float, float]], list[tuple]]:
    """``[(t_s, x, y, yaw)]`` from /odom and ``[(t_s, x, y, dose_usv_h, range, status)]`` from
    /dose_rate."""
    path: list[tuple[float, float, float, float]] = []
    dose: list[tuple] = []
    have = log.topics()
    wanted = [t for t in ("/odom", "/dose_rate") if t in have]
    if not wanted:
        raise InputError(f"{log.path}: neither /odom nor /dose_rate to plot (topics: {', '.join(have) or 'none'})",
                         field="FILE", value=str(log.path))
    for _, channel, message, d in log.messages(wanted):
        t = log.t_s(message.log_time)
        if channel.topic == "/odom":
            p = d.pose.pose
            path.append((t, p.position.x, p.position.y, 2.0 * math.atan2(p.orientation.z, p.orientation.w)))
        else:
            dose.append((t, d.position.x, d.position.y, d.dose_rate_usv_h, d.range, d.status))
    return path, dose
