"""Logs in and out: a crashed MCAP file made whole again (:func:`repair`), CAN captures of other
tools turned into the project's MCAP layout (:func:`import_can_log`) and the raw frames of a
log written back out in their formats (:func:`export_can_log`). ``ammr log repair|import|export``
(tools/log_cmd.py) is the command line.

Foreign formats are python-can's own readers and writers (``can.LogReader`` / ``can.Logger``:
candump ``.log``, Vector ``.asc`` and ``.blf``, PCAN ``.trc``, python-can ``.csv``), so what they
read is what python-can reads.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ammr.errors import InputError

__all__ = ["IMPORT_SUFFIXES", "EXPORT_FORMATS", "RepairResult", "ImportResult", "repair", "import_can_log",
           "export_can_log", "iter_can_frames", "CanRecord"]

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


def repair(src: str | Path, out: str | Path | None = None) -> RepairResult:
    """Write a finished, indexed copy of the MCAP file ``src`` (one that did not finish: no
    summary, maybe a torn last record) to ``out`` (default ``<stem>.repaired.mcap`` beside it).

    Everything the streaming reader gets out of ``src`` goes into the copy in file order --
    schemas, channels (ids kept), messages, metadata, attachments -- through mcap's own writer,
    which adds the chunk and message indexes, statistics and the summary. A torn record at the
    end (the crash cut it) is left out: its bytes cannot be trusted."""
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
        for rec in StreamReader(f, emit_chunks=True, validate_crcs=True).records:
            if isinstance(rec, Header):
                header = rec
            elif isinstance(rec, Chunk):
                inner = _chunk_records(rec)
                writer(rec.compression)
                for r in inner:
                    put(r)
            elif isinstance(rec, (Schema, Channel, Message, Metadata, Attachment)):
                put(rec)
            elif isinstance(rec, (DataEnd, Footer)):
                res.was_finished = True
                break
            res.readable_bytes = f.tell()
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
