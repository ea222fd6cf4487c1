"""Logs in and out: a crashed MCAP file made whole again (:func:`repair`), CAN captures of other
tools turned into the project's MCAP layout (:func:`import_can_log`) and the raw frames of a
log written back out in their formats (:func:`export_can_log`). ``ammr log repair|import|export``
(tools/log_cmd.py) is the command line.

Foreign formats are python-can's own readers and writers (``can.LogReader`` / ``can.Logger``:
candump ``.log``, Vector ``.asc`` and ``.blf``, PCAN ``.trc``, python-can ``.csv``), so what they
read is what python-can reads.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from itertools import chain, islice, repeat
from pathlib import Path
from typing import Any, cast

import numpy as np

from ammr.bridge.mcap_writer import gather
from ammr.errors import InputError

__all__ = ["IMPORT_SUFFIXES", "EXPORT_FORMATS", "RepairResult", "ImportResult", "repair", "import_can_log",
           "export_can_log"]

#: What ``ammr log import`` reads (python-can's LogReader, by suffix).
IMPORT_SUFFIXES = (".log", ".asc", ".blf", ".trc", ".csv")
#: What ``ammr log export --to`` writes.
EXPORT_FORMATS = ("log", "asc", "blf")


def _mcap_compression(name: str):
    from mcap.writer import CompressionType

    return {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "": CompressionType.NONE,
            "none": CompressionType.NONE}.get(name, CompressionType.ZSTD)


# =============================================================================================
# repair
@dataclass
class RepairResult:
    source: Path
    out: Path
    was_finished: bool
    messages: int = 0
    schemas: int = 0
    channels: int = 0
    metadata: int = 0
    attachments: int = 0
    readable_bytes: int = 0       # how far the source could be read
    source_bytes: int = 0
    error: str = ""               # why reading stopped before the end ("" if it did not)
    # chunks whose records did not read (a bad CRC, a corrupt compressed body) but whose record
    # was whole, so the file goes on after them: (byte offset, why), each left out of the copy
    skipped_chunks: list[tuple[int, str]] = field(default_factory=list)


def repair(src: str | Path, out: str | Path | None = None) -> RepairResult:
    """Write a finished, indexed copy of the MCAP file ``src`` (one that did not finish: no
    summary, maybe a torn last record) to ``out`` (default ``<stem>.repaired.mcap`` beside it).

    Everything the streaming reader gets out of ``src`` goes into the copy in file order --
    schemas, channels (ids kept), messages, metadata, attachments -- through mcap's own writer,
    which adds the chunk and message indexes, statistics and the summary. A torn record at the
    end (the crash cut it) is left out: its bytes cannot be trusted. So is a chunk inside the file
    whose records do not read (a flipped bit: its CRC, its compression) -- its ~0.25 s of
    messages, not the rest of the session (``skipped_chunks``)."""
    from ammr.bridge.log_reader import MCAP_MAGIC

    src = Path(src)
    if not src.is_file():
        raise InputError(f"{src}: no such file", field="FILE", value=str(src))
    out = Path(out) if out is not None else src.with_name(src.stem + ".repaired.mcap")
    if out.resolve() == src.resolve():
        raise InputError(f"-o {out}: the copy must not overwrite the file it repairs", field="out", value=str(out))
    with open(src, "rb") as f:
        if f.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
            raise InputError(f"{src}: not an MCAP file (it does not start with the MCAP magic bytes)", field="FILE",
                             value=str(src))
        f.seek(0)
        res = RepairResult(src, out, was_finished=False, source_bytes=src.stat().st_size)
        tmp = out.with_name(out.name + ".part")
        try:
            fout = open(tmp, "wb")  # noqa: SIM115 - closed below
        except OSError as exc:
            raise InputError(f"-o {out}: cannot write: {exc.strerror}", field="out", value=str(out)) from None
        try:
            with fout:
                _copy(f, fout, res)
            tmp.replace(out)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
    return res


def _copy(f: Any, fout: Any, res: RepairResult) -> None:
    """Stream the readable records of ``f`` into a new writer on ``fout``. The writer is made
    at the first chunk (to keep its compression); records before it wait in ``pending``."""
    from mcap.records import Attachment, Channel, Chunk, DataEnd, Footer, Header, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader
    from mcap.writer import Writer

    header: Header | None = None
    w: Writer | None = None
    pending: list[Any] = []
    schema_ids: dict[int, int] = {}
    channel_ids: dict[int, int] = {}

    def writer(compression: str) -> Writer:
        nonlocal w
        if w is None:
            if header is None:
                raise InputError(f"{res.source}: no MCAP header", field="FILE", value=str(res.source))
            w = Writer(fout, compression=_mcap_compression(compression))
            w.start(profile=header.profile, library=header.library)
            for r in pending:
                put(r)
            pending.clear()
        return w

    def put(rec: Any) -> None:
        if w is None:
            pending.append(rec)
        elif isinstance(rec, Schema):
            if rec.id not in schema_ids:
                schema_ids[rec.id] = w.register_schema(rec.name, rec.encoding, rec.data)
                res.schemas += 1
        elif isinstance(rec, Channel):
            if rec.id not in channel_ids:
                channel_ids[rec.id] = w.register_channel(rec.topic, rec.message_encoding,
                                                         schema_ids.get(rec.schema_id, 0), dict(rec.metadata))
                res.channels += 1
        elif isinstance(rec, Message):
            cid = channel_ids.get(rec.channel_id)
            if cid is not None:   # (a message whose channel record was lost is unreadable anyway)
                w.add_message(cid, rec.log_time, rec.data, rec.publish_time, rec.sequence)
                res.messages += 1
        elif isinstance(rec, Metadata):
            w.add_metadata(rec.name, dict(rec.metadata))
            res.metadata += 1
        elif isinstance(rec, Attachment):
            w.add_attachment(rec.create_time, rec.log_time, rec.name, rec.media_type, rec.data)
            res.attachments += 1

    try:
        # Chunks come whole (emit_chunks) so a torn one is dropped whole, and its compression is
        # known; their records are read by a second stream reader.
        pos = f.tell()           # where the record being read starts (after the magic: the header)
        for rec in StreamReader(f, emit_chunks=True, validate_crcs=True).records:
            if isinstance(rec, Header):
                header = rec
            elif isinstance(rec, Chunk):
                try:
                    inner = _chunk_records(rec)
                except Exception as exc:  # noqa: BLE001 - mcap, zstandard and lz4 raise their own kinds
                    # the record was read whole (its length held), so the next one starts after it
                    res.skipped_chunks.append((pos, f"{type(exc).__name__}: {exc}"))
                    pos = res.readable_bytes = f.tell()
                    continue
                writer(rec.compression)
                for r in inner:
                    put(r)
            elif isinstance(rec, (Schema, Channel, Message, Metadata, Attachment)):
                put(rec)
            elif isinstance(rec, (DataEnd, Footer)):
                res.was_finished = True
                break
            pos = res.readable_bytes = f.tell()
    except Exception as exc:  # noqa: BLE001 - where the crash cut the file
        res.error = f"{type(exc).__name__}: {exc}"
    if header is None:
        raise InputError(f"{res.source}: no MCAP header could be read ({res.error or 'empty'})", field="FILE",
                         value=str(res.source))
    writer("zstd").finish()


def _chunk_records(chunk: Any) -> list[Any]:
    """The records of one chunk (mcap's own ``breakup_chunk``; raises on a bad CRC)."""
    from mcap.stream_reader import breakup_chunk

    return list(breakup_chunk(chunk, validate_crc=True))


# =============================================================================================
# import: a foreign CAN capture -> the project's MCAP layout
@dataclass
class ImportResult:
    source: Path
    out: Path
    format: str
    frames: int = 0
    rx: int = 0
    tx: int = 0
    skipped: int = 0                      # error frames, remote frames, CAN FD frames > 8 bytes
    channels: dict = field(default_factory=dict)   # capture channel -> spec bus
    counts: dict = field(default_factory=dict)     # the recorder's message counts per topic
    t0_unix_ns: int = 0
    duration_s: float = 0.0


def _reader_kwargs(suffix: str) -> dict:
    # ASC stores times relative to its "Begin Triggerblock" date; ask for absolute ones so the log
    # keeps the capture's wall-clock time.
    return {"relative_timestamp": False} if suffix == ".asc" else {}


#: Bytes of a candump file parsed at a time (~100,000 lines).
CANDUMP_BLOCK_BYTES = 1 << 22


@dataclass
class _Block:
    """One block of capture records as columns, in line order: timestamps (float s, as
    python-can reads them), channels (an index into ``names``: python-can's channel values, int
    for a number, else str), IDs, data (None: a frame the import skips -- error, remote, CAN FD
    beyond 8 bytes) and the rx flags."""

    ts: np.ndarray                 # float64
    channel: np.ndarray            # int64, into names
    names: list[Any]
    fid: np.ndarray                # int64
    data: Sequence[bytes | None]
    is_rx: np.ndarray              # bool

    def records(self) -> Iterator[tuple[float, Any, int, bytes | None, bool]]:
        return zip(self.ts.tolist(), map(self.names.__getitem__, self.channel.tolist()), self.fid.tolist(),
                   self.data, self.is_rx.tolist(), strict=True)


def _hex_ok(x: np.ndarray) -> np.ndarray:
    """Which bytes of ``x`` (uint8) are hex digits."""
    return ((x - 48) < 10) | (((x | 32) - 97) < 6)


def _hex_value(x: np.ndarray) -> np.ndarray:
    """The values of hex digits (uint8): '0'-'9' -> 0-9, 'A'-'F' and 'a'-'f' -> 10-15."""
    return (x & 15) + 9 * (x >> 6)


def _times(t: np.ndarray) -> np.ndarray:
    """The timestamp fields ``t`` (rows of digits with at most one dot, uint8) as python-can's
    ``float(text)``. When the dot is in one column and the digits make an integer N < 2**53, the
    time is N / 10**k (k digits after the dot): both exact doubles, so the one correctly rounded
    division is the correctly rounded decimal that ``float`` gives. Any other row: ``float``."""
    w = t.shape[1]
    dot = int(np.argmax(t[0] == 46)) if (t[0] == 46).any() else -1
    if dot >= 0 and w - 1 <= 18 and (t[:, dot] == 46).all():
        digits = np.delete(t, dot, axis=1).astype(np.int64) - 48
        n = digits @ (10 ** np.arange(w - 2, -1, -1, dtype=np.int64))
        ts = n / 10.0 ** (w - 1 - dot)
        big = np.flatnonzero(n >= 1 << 53)
        if len(big):
            ts[big] = list(map(float, np.ascontiguousarray(t[big]).view(f"S{w}").ravel().tolist()))
        return ts
    return np.array(list(map(float, np.ascontiguousarray(t).view(f"S{w}").ravel().tolist())), np.float64)


def _split_candump(buf: bytes) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, list[bytes],
                                        np.ndarray, Sequence[bytes], np.ndarray]:
    """The plain lines of ``buf`` (whole lines of a candump -L file, each ending in ``\\n``)
    split with numpy: ``(start, end, line, ts, channel, names, fid, data, is_rx)`` -- where each
    line starts and ends (its ``\\n``) in ``buf``, the indexes of the plain lines and their columns
    (``channel``: an index into ``names``, the channel names' bytes; ``data``: bytes).

    A plain line is ``(secs) channel ID#HEX`` with an optional `` R``/`` T``: the time digits with
    at most one dot, a printable channel name, a standard (3 digits) or extended ID (8, no error
    flag) and whole data bytes, at most 8; single spaces, nothing else -- so python-can's
    ``split()`` finds exactly these fields. Lines are grouped by shape (length, where the spaces
    and the ``#`` are, a flag or not): a group is one 2-D array (a row per line) whose columns are
    checked and converted at once; a capture has a few shapes (its DLCs, its flags)."""
    a = np.frombuffer(buf, np.uint8)
    end = np.flatnonzero(a == 10)                      # each line's "\n"
    start = np.empty_like(end)
    start[0] = 0
    start[1:] = end[:-1] + 1
    spaces = np.flatnonzero(a == 32)
    k = np.searchsorted(spaces, start)                 # the line's first space, then the next
    sp = np.append(spaces, [len(a), len(a)])
    s1, s2 = sp[k] - start, sp[k + 1] - start
    hashes = np.flatnonzero(a == 35)
    h = np.append(hashes, len(a))[np.searchsorted(hashes, start)] - start
    length = end - start
    flagged = (length >= 2) & (a[np.maximum(end - 2, 0)] == 32)
    ok = (length < 256) & (s1 >= 3) & (s2 > s1 + 1) & (h > s2 + 1) & (h < length)   # (longer: not plain)
    idx = np.flatnonzero(ok)
    key = (((length[idx] << 8 | s1[idx]) << 8 | s2[idx]) << 8 | h[idx]) << 1 | flagged[idx]
    shapes, inverse = np.unique(key, return_inverse=True)
    parts: list[tuple] = []
    for g, shape in enumerate(shapes.tolist()):
        ln, p1, p2, ph, fl = shape >> 25, shape >> 17 & 255, shape >> 9 & 255, shape >> 1 & 255, shape & 1
        width_id = ph - p2 - 1
        width_data = ln - ph - 1 - (2 if fl else 0)
        if width_id not in (3, 8) or width_data < 0 or width_data > 16 or width_data & 1:
            continue
        rows = idx[inverse == g]
        m = np.lib.stride_tricks.sliding_window_view(a, ln)[start[rows]]     # a row per line
        t = m[:, 1:p1 - 1]
        digit, dot = (t - 48) < 10, t == 46
        good = ((m[:, 0] == 40) & (m[:, p1 - 1] == 41) & (m[:, p2] == 32) & (m[:, ph] == 35)
                & (digit | dot).all(1) & (dot.sum(1) <= 1) & digit.any(1)
                & ((m[:, p1 + 1:p2] - 33) < 94).all(1)                          # "!" .. "~"
                & _hex_ok(m[:, p2 + 1:ph]).all(1) & _hex_ok(m[:, ph + 1:ph + 1 + width_data]).all(1))
        if width_id == 8:                                                       # no error flag
            good &= (m[:, p2 + 1] == 48) | (m[:, p2 + 1] == 49)
        if fl:
            good &= np.isin(m[:, ln - 1], np.frombuffer(b"RrTt", np.uint8))
        if not good.all():
            rows, m = rows[good], m[good]
        if not len(rows):
            continue
        names, chan = np.unique(np.ascontiguousarray(m[:, p1 + 1:p2]).view(f"S{p2 - p1 - 1}").ravel(),
                                return_inverse=True)
        fid = _hex_value(m[:, p2 + 1:ph]).astype(np.int64) @ (16 ** np.arange(width_id - 1, -1, -1, dtype=np.int64))
        v = _hex_value(m[:, ph + 1:ph + 1 + width_data])
        data = np.ascontiguousarray(v[:, 0::2] << 4 | v[:, 1::2])
        datas = data.view(f"V{width_data // 2}").ravel().tolist() if width_data else [b""] * len(rows)
        rx = (m[:, ln - 1] == 82) | (m[:, ln - 1] == 114) if fl else np.ones(len(rows), bool)
        parts.append((rows, _times(t[good] if len(t) != len(rows) else t), chan.ravel(), names.tolist(), fid,
                      datas, rx))
    if not parts:
        empty = np.zeros(0, np.int64)
        return start, end, empty, np.zeros(0), empty, [], empty, [], np.zeros(0, bool)
    # one table of channel names for the block
    names_all: list[bytes] = sorted({n for p in parts for n in p[3]})
    pos = {n: i for i, n in enumerate(names_all)}
    chans = [np.array([pos[n] for n in p[3]], np.int64)[p[2]] for p in parts]
    if len(parts) == 1:
        rows, ts, _, _, fid, datas, rx = parts[0]
        return start, end, rows, ts, chans[0], names_all, fid, datas, rx
    line = np.concatenate([p[0] for p in parts])
    order = np.argsort(line, kind="stable")
    return (start, end, line[order], np.concatenate([p[1] for p in parts])[order], np.concatenate(chans)[order],
            names_all, np.concatenate([p[4] for p in parts])[order],
            gather(list(chain.from_iterable(p[5] for p in parts)), order),
            np.concatenate([p[6] for p in parts])[order])


def _candump_blocks(path: Path, block_bytes: int = CANDUMP_BLOCK_BYTES) -> Iterator[_Block]:
    """The records of a candump ``-L`` file in blocks of columns (:class:`_Block`), in line
    order, exactly as python-can's ``CanutilsLogReader`` reads them.

    Why not ``can.LogReader`` alone: it builds a ``can.Message`` and parses the data byte by byte,
    ~12 us a line here -- more than the bridge core spends on the frame. Here a block of the file
    at a time is split with numpy (:func:`_split_candump`: the plain lines, the bulk of any
    capture); every other line (FD, remote, error frames, odd spacing, anything unusual) goes to
    python-can's own reader, one line at a time, in its place, so what is read is what python-can
    reads (tests/test_log_import_export.py compares both on seeded mixes of every line shape). A
    line python-can cannot read raises after the block's records before it have been yielded."""
    import io

    from can.io.canutils import CanutilsLogReader

    with open(path, "rb") as f:
        rest = b""
        while True:
            raw = f.read(block_bytes)
            buf = rest + raw
            if raw:
                cut = buf.rfind(b"\n") + 1        # whole lines only; the tail waits for the next read
                buf, rest = buf[:cut], buf[cut:]
            elif buf and not buf.endswith(b"\n"):
                buf += b"\n"                       # the last line, without its newline
            if not buf:
                if raw:
                    continue
                return
            start, end, line, ts, chan, raw_names, fid, datas, rx = _split_candump(buf)
            names: list[Any] = []
            for c in raw_names:
                name = c.decode()
                names.append(int(name) if name.isdigit() else name)
            odd = np.ones(len(start), bool)
            odd[line] = False
            rows = np.flatnonzero(odd).tolist()
            others = [(i, text) for i, text in zip(rows, map(buf.__getitem__, map(
                slice, start[rows].tolist(), end[rows].tolist()))) if text.strip()]
            if not others:
                if len(ts):
                    yield _Block(ts, chan, names, fid, datas, rx)
                if not raw:
                    return
                continue
            # python-can's records of the other lines, spliced in line order
            ts_o: list[float] = []
            ch_o: list[int] = []
            fid_o: list[int] = []
            data_o: list[bytes | None] = []
            rx_o: list[bool] = []
            at: list[int] = []
            error: Exception | None = None
            for i, text in others:
                try:
                    msgs = list(CanutilsLogReader(io.StringIO(text.decode("utf-8", errors="replace"))))
                except Exception as exc:  # noqa: BLE001 - raised after the records before it
                    error, error_line = exc, i
                    break
                for msg in msgs:
                    bad = msg.is_error_frame or msg.is_remote_frame or len(msg.data) > 8
                    at.append(i)
                    ts_o.append(float(msg.timestamp))
                    ch_o.append(len(names))
                    names.append(msg.channel)
                    fid_o.append(msg.arbitration_id)
                    data_o.append(None if bad else bytes(msg.data))
                    rx_o.append(bool(msg.is_rx))
            where = np.concatenate([line, np.array(at, np.int64)])
            order = np.argsort(where, kind="stable")
            if error is not None:
                order = order[where[order] < error_line]
            block = _Block(np.concatenate([ts, np.array(ts_o, np.float64)])[order],
                           np.concatenate([chan, np.array(ch_o, np.int64)])[order], names,
                           np.concatenate([fid, np.array(fid_o, np.int64)])[order],
                           gather(list(datas) + data_o, order), np.concatenate([rx, np.array(rx_o, bool)])[order])
            if len(block.ts):
                yield block
            if error is not None:
                raise error
            if not raw:
                return


def _candump_records(path: Path, block_bytes: int = CANDUMP_BLOCK_BYTES
                     ) -> Iterator[tuple[float, Any, int, bytes | None, bool]]:
    """``(timestamp_s, channel, can_id, data, is_rx)`` per frame of a candump ``-L`` file, as
    :func:`_python_can_records` gives them for python-can's reader (:func:`_candump_blocks`)."""
    for block in _candump_blocks(path, block_bytes):
        yield from block.records()


def _python_can_records(reader: Any) -> Iterator[tuple[float, Any, int, bytes | None, bool]]:
    """The same records from any python-can reader (``data`` None: a frame the import skips)."""
    for msg in reader:
        bad = msg.is_error_frame or msg.is_remote_frame or len(msg.data) > 8
        yield float(msg.timestamp), msg.channel, msg.arbitration_id, None if bad else bytes(msg.data), bool(msg.is_rx)


def _record_blocks(records: Iterable[tuple[float, Any, int, bytes | None, bool]], size: int = 1 << 16
                   ) -> Iterator[_Block]:
    """Records (:func:`_python_can_records`) in blocks of columns (:class:`_Block`) of ``size``;
    when the reader raises, the records before it come first (the import counts them)."""

    def block(rows: list) -> _Block:
        ts, ch, fid, data, rx = zip(*rows)
        names = list(dict.fromkeys(ch))
        index = {c: i for i, c in enumerate(names)}
        return _Block(np.array(ts, np.float64), np.array(list(map(index.__getitem__, ch)), np.int64), names,
                      np.array(fid, np.int64), list(data), np.array(rx, bool))

    it = iter(records)
    while True:
        rows: list = []
        try:
            rows.extend(islice(it, size))
        except Exception:
            if rows:
                yield block(rows)
            raise
        if not rows:
            return
        yield block(rows)


def import_can_log(src: str | Path, out: str | Path | None = None, spec: Any = None, *,
                   channel_map: dict[str, str] | None = None, direction: str = "spec",
                   derive: bool = True, can_layout: str = "frames") -> ImportResult:
    """Turn a CAN capture of another tool (candump ``-L`` ``.log``, ``.asc``, ``.blf``, ``.trc``,
    ``.csv``: python-can's ``LogReader``) into the project's MCAP layout at ``out`` (default
    ``<stem>.mcap`` beside it): every frame on ``/can/<bus>/rx|tx``, and -- with ``derive`` --
    the topics a fresh :class:`~ammr.bridge.core.BridgeCore` derives from the rx frames, as
    ``ammr log replay`` does (``/odom``, ``/tf``, ``/joint_states``, ``/imu``, ``/dose_rate``,
    ``/diagnostics``, ``/events``).

    Buses: a capture channel named like a spec bus keeps its name; a numbered one (ASC, BLF: 0 is
    the first) is the spec's bus of that index; any other name (``vcan0``) takes the next spec
    bus not yet used, in order of appearance. ``channel_map`` (``{"vcan0": "can0"}``) overrides.
    ``direction``: "spec" (tx if the host sends that ID, as seen from the host) or "file" (the
    capture's own rx/tx flag; candump -L and CSV carry none, python-can reads them as rx).
    ``can_layout``: the raw frames one can_msgs/Frame each ("frames") or batched ("batch"), as
    :class:`~ammr.bridge.recorder.McapRecorder`'s. Times: ``t_s`` counts from the first frame;
    ``t0_unix_ns`` is that frame's time when it looks like a UNIX time (after 2001; to the
    microsecond), else 0 (a capture with relative times)."""
    import can

    from ammr.bridge.recorder import CAN_LAYOUTS, McapRecorder

    if can_layout not in CAN_LAYOUTS:
        raise InputError(f"can_layout = {can_layout!r}: must be one of {', '.join(CAN_LAYOUTS)}", field="can_layout",
                         value=can_layout)
    src = Path(src)
    if not src.is_file():
        raise InputError(f"{src}: no such file", field="FILE", value=str(src))
    suffix = src.suffix.lower()
    if suffix not in IMPORT_SUFFIXES:
        raise InputError(f"{src}: unknown capture format {suffix or '(no suffix)'!r} (python-can reads "
                         f"{', '.join(IMPORT_SUFFIXES)})", field="FILE", value=str(src))
    if direction not in ("spec", "file"):
        raise InputError(f"direction = {direction!r}: must be 'spec' or 'file'", field="direction", value=direction)
    out = Path(out) if out is not None else src.with_suffix(".mcap")
    if out.resolve() == src.resolve():
        raise InputError(f"-o {out}: would overwrite the capture", field="out", value=str(out))
    if spec is None:
        from ammr.firmware_spec import default_spec

        spec = default_spec()
    buses = list(spec.nodes["host"].buses)
    cmap: dict[Any, str] = {}
    for k, v in (channel_map or {}).items():
        if v not in spec.buses:
            raise InputError(f"channel map {k}={v}: {v!r} is not a bus of the spec ({', '.join(spec.buses)})",
                             field="channel_map", value=f"{k}={v}")
        cmap[str(k)] = v
    host_tx = frozenset(f.frame_id for f in spec.frames.values() if f.sender == "host")
    res = ImportResult(src, out, suffix.lstrip("."))

    def bus_of(ch: Any) -> str:
        key = str(ch) if ch is not None else ""
        b = cmap.get(key)
        if b is not None:
            return b
        if key in spec.buses:
            b = key
        elif isinstance(ch, int) and 0 <= ch < len(buses):
            b = buses[ch]
        else:
            free = [x for x in buses if x not in cmap.values()]
            if not free:
                raise InputError(f"{src}: capture channel {key or '(none)'!r} has no bus left in the spec (buses "
                                 f"{', '.join(buses)}; mapped so far: {_fmt_map(cmap)}): give --map CH=BUS",
                                 field="channel", value=key)
            b = free[0]
        cmap[key] = b
        return b

    try:
        if suffix == ".log":
            reader: Any = contextlib.nullcontext()
            blocks = _candump_blocks(src)
        else:
            reader = can.LogReader(src, **_reader_kwargs(suffix))
            blocks = _record_blocks(_python_can_records(reader))
    except Exception as exc:  # noqa: BLE001 - python-can raises several kinds on a bad file
        raise InputError(f"{src}: python-can cannot read it as {suffix}: {exc}", field="FILE", value=str(src)) from None
    from ammr.protocol.frame import Frame

    rec = core = None
    t0_ns = 0
    t_last = 0.0
    bus_cache: dict[Any, str] = {}
    n_rx = n_tx = 0
    host_tx_ids = np.array(sorted(host_tx), np.int64)
    try:
        with reader:
            on_frame = None
            for block in blocks:
                datas = block.data
                skipped = datas.count(None)
                if skipped:
                    res.skipped += skipped
                    keep = np.array([d is not None for d in datas], bool)
                    idx = np.flatnonzero(keep)
                    block = _Block(block.ts[keep], block.channel[keep], block.names, block.fid[keep],
                                   gather(datas, idx), block.is_rx[keep])
                    datas = block.data
                n = len(datas)
                if not n:
                    continue
                ts = block.ts
                # python-can hands times as float seconds: near a UNIX time (~1.8e9 s) a double
                # resolves ~0.24 us, so digits below the microsecond are noise -- round to 1 us
                # (as round(ts * 1e6) * 1000 per frame; relative times to the ns).
                unix = ts >= 1e9
                ns = np.empty(n, np.int64)
                ns[unix] = np.rint(ts[unix] * 1e6).astype(np.int64) * 1000
                ns[~unix] = np.rint(ts[~unix] * 1e9).astype(np.int64)
                if rec is None:
                    t0_ns = int(ns[0]) if ts[0] >= 1e9 else 0
                    res.t0_unix_ns = t0_ns
                    rec = McapRecorder(out, spec, t0_unix_ns=t0_ns, can_layout=can_layout, metadata={
                        "imported_from": str(src), "import_format": res.format,
                        "time": "t_s = capture time - the first frame's; log_time = t0_unix_ns + round(t_s * 1e9)"})
                    if derive:
                        from ammr.bridge.core import BridgeCore

                        core = BridgeCore(spec)
                        rec.attach(core)
                        on_frame = core.on_frame
                t_s = ((ns - t0_ns) / 1e9).tolist()
                # the buses, in order of the channels' first frames (a new name takes the next free bus)
                _, first = np.unique(block.channel, return_index=True)
                bus_by_channel: dict[int, str] = {}
                for c in block.channel[np.sort(first)].tolist():
                    ch = block.names[c]
                    bus = bus_cache.get(ch)
                    if bus is None:
                        bus = bus_cache[ch] = bus_of(ch)
                    bus_by_channel[c] = bus
                if len(bus_by_channel) == 1:
                    buses = [next(iter(bus_by_channel.values()))] * n
                else:
                    buses = list(map(bus_by_channel.__getitem__, block.channel.tolist()))
                is_tx = np.isin(block.fid, host_tx_ids) if direction == "spec" else ~block.is_rx
                fids = block.fid.tolist()
                frames = rec.frame_block(t_s, fids, cast("list[bytes]", datas), buses,
                                         gather(["rx", "tx"], is_tx.view(np.uint8)))
                rx = np.flatnonzero(~is_tx)
                if on_frame is not None and len(rx):
                    # the core gets every rx frame in order; the frames before it (and it) are
                    # recorded before whatever it derives from it
                    # (tuple.__new__ is Frame._make without its Python frame: a NamedTuple of 4)
                    for due, frame in zip((rx + 1).tolist(), map(tuple.__new__, repeat(Frame), zip(
                            gather(fids, rx), gather(datas, rx), gather(t_s, rx), gather(buses, rx)))):
                        frames.due = due
                        on_frame(frame)
                frames.close()
                n_rx += len(rx)
                n_tx += n - len(rx)
                t_last = t_s[-1]
            res.rx, res.tx, res.frames = n_rx, n_tx, n_rx + n_tx
            if rec is not None and rec.error is not None:
                raise rec.error
    except InputError:
        if rec is not None:
            rec.finish()
            out.unlink(missing_ok=True)
        raise
    except Exception as exc:  # noqa: BLE001 - a malformed line deep in the capture
        if rec is not None:
            rec.finish()
            out.unlink(missing_ok=True)
        raise InputError(f"{src}: python-can could not read it after {n_rx + n_tx} frames: {type(exc).__name__}: "
                         f"{exc}", field="FILE", value=str(src)) from None
    if rec is None:
        raise InputError(f"{src}: no CAN data frames in it", field="FILE", value=str(src))
    rec.add_metadata("ammr.import", {
            "source": str(src), "format": res.format, "frames": str(res.frames), "skipped": str(res.skipped),
        "direction": direction, "channels": _fmt_map(cmap), "derived": str(bool(derive)).lower()})
    rec.finish()
    res.channels = dict(cmap)
    res.counts = dict(rec.counts)
    res.duration_s = t_last
    return res


def _fmt_map(m: dict) -> str:
    return ",".join(f"{k}={v}" for k, v in m.items()) or "none"


# =============================================================================================
# export: the raw frames of a log -> a capture other tools read
def export_can_log(src: str | Path, fmt: str, out: str | Path | None = None, *,
                   directions: tuple[str, ...] = ("rx", "tx")) -> tuple[Path, int]:
    """Write the raw CAN frames of the MCAP log ``src`` as a candump ``-L`` ``.log``, Vector
    ``.asc`` or ``.blf`` (python-can's writers) to ``out`` (default ``<stem>.<fmt>``). Times are
    the frames' UNIX times; tx frames are flagged Tx (candump: ``T``); the channel is the bus
    name (candump) or its index in the spec's order (ASC/BLF number channels: python-can writes
    index + 1). Returns ``(out, frames written)``."""
    import can

    from ammr.bridge.log_reader import LogFile, can_topics, iter_can_frames

    if fmt not in EXPORT_FORMATS:
        raise InputError(f"--to {fmt!r}: must be one of {', '.join(EXPORT_FORMATS)}", field="to", value=fmt)
    src = Path(src)
    out = Path(out) if out is not None else src.with_suffix("." + fmt)
    if out.suffix.lower() != "." + fmt:
        raise InputError(f"-o {out}: a --to {fmt} file must end in .{fmt} (python-can picks the writer by suffix)",
                         field="out", value=str(out))
    n = 0
    with LogFile(src) as log:
        order: list[str] = []
        meta_buses = log.metadata.get("ammr.recording", {}).get("buses", "")
        order = [b for b in meta_buses.split(",") if b]
        frames = iter_can_frames(log, [t for d in directions for t in can_topics(log, d)])
        try:
            writer = can.Logger(out)
        except OSError as exc:
            raise InputError(f"-o {out}: cannot write: {exc.strerror}", field="out", value=str(out)) from None
        with writer:
            for fr in frames:
                if fr.bus not in order:
                    order.append(fr.bus)
                ch: Any = fr.bus if fmt == "log" else order.index(fr.bus)
                writer.on_message_received(can.Message(
                    timestamp=fr.log_time_ns / 1e9, arbitration_id=fr.arbitration_id, is_extended_id=fr.is_extended,
                    data=fr.data, dlc=len(fr.data), is_rx=fr.direction == "rx", channel=ch))
                n += 1
        log.warn_truncated()
    return out, n

