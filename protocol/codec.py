"""Frames <-> typed messages, compiled from the spec at load time, with E2E protection.

:class:`Codec` is one endpoint's view of the bus (the bridge, or one emulated board): it encodes
messages into ``(arbitration_id, bytes)`` — filling the alive counter and CRC of protected frames
from its own per-frame counters — and decodes frames into messages, checking DLC, CRC, alive
counter (one :class:`~ammr.protocol.e2e.E2EChecker` per protected frame) and value ranges.

Why compiled: the layout (bit positions, scale, offset, ranges, data IDs) comes from the DBC, and
interpreting it per frame, as cantools does, costs several microseconds. At load time each frame
becomes one small Python function with its constants inlined: ``struct`` for byte-aligned
signals, shifts and masks for the rest, the linear-table CRC of :mod:`ammr.protocol.crc`. The
generated source is kept (``Codec.source(name)``) so a reader can see exactly what runs.

Pure: no I/O, no clock (``t_s`` is passed in), no imports of ``can``, threads or sockets.
"""

from __future__ import annotations

import struct
from collections.abc import Iterable
from types import ModuleType
from typing import Any

from ammr.errors import (
    CrcError,
    DecodeError,
    DlcError,
    EncodeError,
    SequenceError,
    SpecError,
    UnknownFrameError,
)
from ammr.firmware_spec.spec import FrameSpec, SignalSpec, Spec
from ammr.protocol.crc import FastE2ECrc
from ammr.protocol.e2e import E2EChecker, E2EStatus
from ammr.protocol.naming import enum_name

__all__ = ["Codec"]

_STRUCT_CODES = {(8, False): "B", (8, True): "b", (16, False): "H", (16, True): "h",
                 (32, False): "I", (32, True): "i", (64, False): "Q", (64, True): "q"}


def _aligned(s: SignalSpec) -> bool:
    return s.start % 8 == 0 and (s.length, s.signed) in _STRUCT_CODES


def _in_one_byte(s: SignalSpec) -> bool:
    return s.start // 8 == (s.start + s.length - 1) // 8


def _fmt_float(x: float) -> str:
    return repr(float(x))


class _FrameCompiler:
    """Writes the decode and encode functions of one frame as Python source."""

    def __init__(self, frame: FrameSpec, modulus: int) -> None:
        self.f = frame
        self.modulus = modulus
        self.e2e = frame.has_e2e
        sigs = list(frame.signals)
        self.struct_sigs = [s for s in sigs if _aligned(s)]
        self.byte_sigs = [s for s in sigs if not _aligned(s) and _in_one_byte(s)]
        self.raw_sigs = [s for s in sigs if not _aligned(s) and not _in_one_byte(s)]
        # Frames with signals across byte boundaries are packed as one 64-bit integer.
        self.int_path = bool(self.raw_sigs)
        fmt, names = "<", []
        starts = {s.start // 8: s for s in self.struct_sigs}
        temp_bytes = sorted({s.start // 8 for s in self.byte_sigs})
        pos, pad = 0, 0
        while pos < frame.dlc:
            if pos in starts or pos in temp_bytes:
                if pad:
                    fmt += f"{pad}x"
                    pad = 0
                if pos in starts:
                    s = starts[pos]
                    fmt += _STRUCT_CODES[(s.length, s.signed)]
                    names.append(f"r_{s.name}")
                    pos += s.length // 8
                else:
                    fmt += "B"
                    names.append(f"b{pos}")
                    pos += 1
            else:
                pad += 1
                pos += 1
        if pad:
            fmt += f"{pad}x"
        self.fmt, self.names = fmt, names
        self.payload = frame.payload_signals
        self.where = f"{frame.name} (0x{frame.frame_id:03X})"

    # -- decode ---------------------------------------------------------------------------
    def decode_source(self) -> str:
        f = self.f
        L = [f"def dec_{f.name}(data, t_s=None):",
             f"    if len(data) != {f.dlc}:",
             "        raise _dlc(data)"]
        if self.int_path:
            L.append("    raw = _from_bytes(data, 'little')")
            for s in f.signals:
                L.append(f"    r_{s.name} = {self._extract_raw(s)}")
        else:
            if self.names:
                lhs = ", ".join(self.names) + ("," if len(self.names) == 1 else "")
                L.append(f"    {lhs} = _unpack(data)")
            for s in self.byte_sigs:
                shift = s.start % 8
                expr = f"(b{s.start // 8} >> {shift})" if shift else f"b{s.start // 8}"
                if shift + s.length < 8:
                    expr = f"({expr} & {(1 << s.length) - 1})"
                if s.signed:
                    half = 1 << (s.length - 1)
                    expr = f"(({expr} ^ {half}) - {half})"
                L.append(f"    r_{s.name} = {expr}")
        if self.e2e:
            L += ["    w0, w1, w2, b7 = _crc_words(data)",
                  "    if r_crc != (_K ^ _T12[w0] ^ _T34[w1] ^ _T56[w2] ^ _T7[b7]):",
                  "        raise _crc_fail(data)",
                  "    st = _check(r_counter, t_s)",
                  "    if st is not _OK and st is not _LOST and st is not _INIT:",
                  "        raise _seq_fail(st)"]
        L.append("    o = _new(_cls)")
        if f.index_field:
            L.append(f"    _set_{f.index_field}(o, {f.index})")
        for s in self.payload:
            if s.choices:
                L += [f"    if r_{s.name} not in _E_{s.name}:", f"        raise _bad_choice('{s.name}', r_{s.name})"]
            L.append(f"    _set_{s.name}(o, {self._physical(s)})")
        L.append("    return o")
        return "\n".join(L) + "\n"

    def _extract_raw(self, s: SignalSpec) -> str:
        mask = (1 << s.length) - 1
        expr = f"((raw >> {s.start}) & {mask:#x})" if s.start else f"(raw & {mask:#x})"
        if s.signed:
            half = 1 << (s.length - 1)
            expr = f"(({expr} ^ {half:#x}) - {half:#x})"
        return expr

    def _physical(self, s: SignalSpec) -> str:
        if s.choices:
            return f"_E_{s.name}[r_{s.name}]"
        if s.is_integer:
            return f"r_{s.name}"
        expr = f"r_{s.name} * {_fmt_float(s.scale)}"
        if s.offset:
            expr += f" + {_fmt_float(s.offset)}"
        return expr

    # -- encode ---------------------------------------------------------------------------
    def encode_source(self) -> str:
        f = self.f
        L = [f"def enc_{f.name}(m, counter=None):", "    try:"]
        for s in self.payload:
            lo, hi = s.minimum, s.maximum
            L.append(f"        v = m.{s.name}")
            if s.choices:
                L += [f"        if v not in _E_{s.name}:",
                      f"            raise _bad_value('{s.name}', v)",
                      f"        r_{s.name} = int(v)"]
            elif s.is_integer:
                L += [f"        if not ({int(lo)} <= v <= {int(hi)}) or v != int(v):",
                      f"            raise _bad_value('{s.name}', v)",
                      f"        r_{s.name} = int(v)"]
            else:
                L += [f"        if not ({_fmt_float(lo)} <= v <= {_fmt_float(hi)}):",
                      f"            raise _bad_value('{s.name}', v)"]
                num = f"v - {_fmt_float(s.offset)}" if s.offset else "v"
                L.append(f"        r_{s.name} = _round(({num}) / {_fmt_float(s.scale)})")
        L += ["    except (TypeError, ValueError, AttributeError) as exc:",
              "        raise _type_error(m, exc) from None"]
        if self.e2e:
            L += ["    if counter is None:",
                  "        counter = _ctr[0]",
                  f"        _ctr[0] = (counter + 1) % {self.modulus}",
                  f"    elif counter.__class__ is not int or not 0 <= counter < {self.modulus}:",
                  "        raise _bad_value('counter', counter)",
                  "    r_counter = counter",
                  "    r_crc = 0"]
        else:
            L += ["    if counter is not None:",
                  "        raise _bad_value('counter', counter)"]
        if self.int_path:
            parts = []
            for s in self.f.signals:
                mask = (1 << s.length) - 1
                term = f"(r_{s.name} & {mask:#x})"
                parts.append(f"{term} << {s.start}" if s.start else term)
            L.append("    raw = " + " | ".join(parts))
            if self.e2e:
                L += ["    raw |= _K ^ _T12[(raw >> 8) & 0xFFFF] ^ _T34[(raw >> 24) & 0xFFFF] ^ _T56[(raw >> 40) & 0xFFFF] ^ _T7[raw >> 56]"]
            L.append(f"    return {f.frame_id}, raw.to_bytes({f.dlc}, 'little')")
        else:
            args = []
            for name in self.names:
                if name.startswith("r_"):
                    args.append(name)
                else:
                    byte = int(name[1:])
                    terms = []
                    for s in self.byte_sigs:
                        if s.start // 8 == byte:
                            shift = s.start % 8
                            mask = (1 << s.length) - 1
                            t = f"(r_{s.name} & {mask})"
                            terms.append(f"{t} << {shift}" if shift else t)
                    args.append(" | ".join(terms))
            if self.e2e:
                L += ["    buf = bytearray(8)",
                      f"    _pack_into(buf, 0, {', '.join(args)})",
                      "    w0, w1, w2, b7 = _crc_words(buf)",
                      "    buf[0] = _K ^ _T12[w0] ^ _T34[w1] ^ _T56[w2] ^ _T7[b7]",
                      f"    return {f.frame_id}, bytes(buf)"]
            else:
                L.append(f"    return {f.frame_id}, _pack({', '.join(args)})")
        return "\n".join(L) + "\n"


class Codec:
    """Encoder/decoder of one endpoint, compiled from ``spec`` (default: the embedded spec).

    - ``encode(msg, *, counter=None) -> (arbitration_id, bytes)``: range-checked; protected
      frames get this endpoint's next alive counter (or ``counter``, to emulate a faulty sender)
      and their CRC. Raises :class:`~ammr.errors.EncodeError` naming the signal, value and range.
    - ``decode(arbitration_id, data, t_s=None) -> message``: raises a
      :class:`~ammr.errors.RemoteProtocolError`: ``UnknownFrameError``, ``DlcError``,
      ``CrcError``, ``SequenceError`` (repeated / out of sequence, after the checker counted it)
      or ``DecodeError`` (a value outside its table).
    - ``checkers``: frame name -> :class:`E2EChecker` with its counters.
    """

    def __init__(self, spec: Spec | None = None, *, messages: ModuleType | None = None) -> None:
        if spec is None:
            from ammr.firmware_spec import default_spec

            spec = default_spec()
        if messages is None:
            from ammr.protocol import messages as messages_module

            messages = messages_module
        self.spec = spec
        self._sources: dict[str, str] = {}
        self._dec: dict[int, Any] = {}
        self._enc: dict[type, Any] = {}
        self._enc_by_index: dict[type, tuple[str, dict[int, Any]]] = {}
        self.checkers: dict[str, E2EChecker] = {}
        self.tx_counters: dict[str, list[int]] = {}
        self._frame_of_cls: dict[type, list[FrameSpec]] = {}
        fast = FastE2ECrc.shared()
        e2e = spec.e2e
        for frame in spec.frames.values():
            cls = getattr(messages, frame.family, None)
            if cls is None:
                raise SpecError(f"{frame.name}: no class {frame.family} in {messages.__name__}; "
                                "run `ammr spec --generate` after changing the DBC")
            expected = ([frame.index_field] if frame.index_field else []) + [s.name for s in frame.payload_signals]
            if list(getattr(cls, "__dataclass_fields__", {})) != expected:
                raise SpecError(f"{frame.name}: {cls.__name__} has fields {list(cls.__dataclass_fields__)}, the DBC "
                                f"has {expected}; run `ammr spec --generate`")
            self._compile(frame, cls, messages, fast, e2e)
        self.frames_by_id = spec.by_id

    def _compile(self, frame: FrameSpec, cls: type, messages: ModuleType, fast: FastE2ECrc, e2e) -> None:
        comp = _FrameCompiler(frame, e2e.counter_modulus)
        where = comp.where
        ns: dict[str, Any] = {
            "_cls": cls, "_new": object.__new__, "_from_bytes": int.from_bytes, "_round": round,
            "_unpack": struct.Struct(comp.fmt).unpack, "_pack": struct.Struct(comp.fmt).pack,
            "_pack_into": struct.Struct(comp.fmt).pack_into,
        }
        if frame.index_field:
            ns[f"_set_{frame.index_field}"] = cls.__dict__[frame.index_field].__set__
        for s in frame.payload_signals:
            ns[f"_set_{s.name}"] = cls.__dict__[s.name].__set__
            if s.choices:
                enum_cls = getattr(messages, enum_name(s))
                ns[f"_E_{s.name}"] = {v: enum_cls(v) for v in s.choices}

        def dlc_error(data: Any) -> DlcError:
            return DlcError(f"{where}: DLC {len(data)}, expected {frame.dlc}", frame_id=frame.frame_id,
                            field="dlc", value=len(data))

        def bad_choice(name: str, raw: int) -> DecodeError:
            known = ", ".join(f"{k}={v}" for k, v in frame.signal(name).choices.items())  # type: ignore[union-attr]
            return DecodeError(f"{where}: {name} = {raw} is not a defined value ({known})", frame_id=frame.frame_id,
                               field=name, value=raw)

        def bad_value(name: str, value: Any) -> EncodeError:
            if name == "counter":
                return EncodeError(f"{where}: counter = {value!r} is outside 0..{e2e.counter_modulus - 1}"
                                   if frame.has_e2e else f"{where}: counter given, but the frame has no E2E counter",
                                   frame_id=frame.frame_id, field="counter", value=value)
            s = frame.signal(name)
            if s.choices:
                rng = "one of " + ", ".join(f"{k} ({v})" for k, v in s.choices.items())
            else:
                rng = f"[{s.minimum:g}, {s.maximum:g}]" + (f" {s.unit}" if s.unit else "")
                if s.is_integer:
                    rng = "an integer in " + rng
            return EncodeError(f"{where}: {name} = {value!r} is outside its range {rng}", frame_id=frame.frame_id,
                               field=name, value=value)

        def type_error(m: Any, exc: Exception) -> EncodeError:
            return EncodeError(f"{where}: cannot encode {m!r}: {exc}", frame_id=frame.frame_id, field=None, value=m)

        ns.update(_dlc=dlc_error, _bad_choice=bad_choice, _bad_value=bad_value, _type_error=type_error)
        if frame.has_e2e:
            checker = E2EChecker(modulus=e2e.counter_modulus, max_delta=e2e.max_delta_counter,
                                 sync_frames=e2e.sync_frames, timeout_s=frame.timeout_s)
            self.checkers[frame.name] = checker
            ctr = [0]
            self.tx_counters[frame.name] = ctr

            def crc_fail(data: Any, checker: E2EChecker = checker) -> CrcError:
                checker.crc_error()
                return CrcError(f"{where}: CRC mismatch (byte 0 = 0x{data[0]:02X}, data ID 0x{frame.e2e_data_id:04X})",
                                frame_id=frame.frame_id, field="crc", value=data[0], status=E2EStatus.CRC_ERROR)

            def seq_fail(status: E2EStatus, checker: E2EChecker = checker) -> SequenceError:
                what = {E2EStatus.REPEATED: "repeated alive counter (stale or frozen sender)",
                        E2EStatus.WRONG_SEQUENCE: f"alive counter jumped, {checker.last_lost} frames lost",
                        E2EStatus.SYNC: "resynchronising after a sequence error"}.get(status, status.value)
                return SequenceError(f"{where}: {what} (counter {checker.last_counter})", frame_id=frame.frame_id,
                                     field="counter", value=checker.last_counter, status=status,
                                     lost=checker.last_lost)

            ns.update(_crc_words=struct.Struct("<xHHHB").unpack_from, _K=fast.K(frame.e2e_data_id),
                      _T12=fast.T12, _T34=fast.T34, _T56=fast.T56, _T7=fast.T7, _check=checker.check,
                      _crc_fail=crc_fail, _seq_fail=seq_fail, _ctr=ctr, _OK=E2EStatus.OK,
                      _LOST=E2EStatus.OK_SOME_LOST, _INIT=E2EStatus.INITIAL)
        src = comp.decode_source() + "\n" + comp.encode_source()
        self._sources[frame.name] = src
        exec(compile(src, f"<ammr codec {frame.name}>", "exec"), ns)
        self._dec[frame.frame_id] = ns[f"dec_{frame.name}"]
        enc = ns[f"enc_{frame.name}"]
        self._frame_of_cls.setdefault(cls, []).append(frame)
        if frame.index_field:
            field, table = self._enc_by_index.setdefault(cls, (frame.index_field, {}))
            table[frame.index] = enc  # type: ignore[index]
        else:
            self._enc[cls] = enc

    # -- public API -----------------------------------------------------------------------
    def encode(self, msg: Any, *, counter: int | None = None) -> tuple[int, bytes]:
        try:
            return self._enc[msg.__class__](msg, counter)
        except KeyError:
            return self._encode_family(msg, counter)

    def _encode_family(self, msg: Any, counter: int | None) -> tuple[int, bytes]:
        entry = self._enc_by_index.get(msg.__class__)
        if entry is None:
            raise EncodeError(f"cannot encode {type(msg).__name__}: not a message of this spec",
                              field="message", value=msg)
        field, table = entry
        index = getattr(msg, field)
        try:
            enc = table[index]
        except (KeyError, TypeError):
            raise EncodeError(f"{type(msg).__name__}: {field} = {index!r} has no frame (known: "
                              f"{', '.join(map(str, sorted(table)))})", field=field, value=index) from None
        return enc(msg, counter)

    def decode(self, arbitration_id: int, data: bytes | bytearray, t_s: float | None = None) -> Any:
        try:
            dec = self._dec[arbitration_id]
        except KeyError:
            raise UnknownFrameError(f"unknown frame ID 0x{arbitration_id:X} ({len(data)} bytes)",
                                    frame_id=arbitration_id, field="arbitration_id", value=arbitration_id) from None
        return dec(data, t_s)

    def decoder(self, arbitration_id: int):
        """The compiled decode function ``(data, t_s=None) -> message`` of one frame (for hot loops)."""
        return self._dec[arbitration_id]

    def knows(self, arbitration_id: int) -> bool:
        return arbitration_id in self._dec

    def frame_of(self, msg: Any) -> FrameSpec:
        """The frame ``msg`` encodes to."""
        frames = self._frame_of_cls.get(msg.__class__)
        if not frames:
            raise EncodeError(f"{type(msg).__name__} is not a message of this spec", field="message", value=msg)
        if len(frames) == 1:
            return frames[0]
        index = getattr(msg, frames[0].index_field)  # type: ignore[arg-type]
        for f in frames:
            if f.index == index:
                return f
        raise EncodeError(f"{type(msg).__name__}: no frame for {frames[0].index_field} = {index!r}",
                          field=frames[0].index_field, value=index)

    def source(self, frame_name: str) -> str:
        """The generated Python source of one frame's decode and encode functions."""
        return self._sources[frame_name]

    def e2e_poll(self, t_s: float) -> list[str]:
        """Names of protected frames whose receive timeout has expired (NO_NEW_DATA) at ``t_s``."""
        return [name for name, c in self.checkers.items() if c.poll(t_s) is E2EStatus.NO_NEW_DATA]

    def reset_e2e(self, names: Iterable[str] | None = None) -> None:
        """Forget the receive sequences (e.g. after the sender rebooted)."""
        for name in (names if names is not None else self.checkers):
            self.checkers[name].reset()

