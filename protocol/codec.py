"""Frames <-> typed messages, compiled from the spec at load time, with E2E protection.

:class:`Codec` is one endpoint's view of the bus (the bridge, or one emulated board): it encodes
messages into ``(arbitration_id, bytes)`` — filling the alive counter and CRC of protected frames
from its own per-frame counters — and decodes frames into messages, checking DLC, CRC, enum
values, DBC ranges and alive counter (one :class:`~ammr.protocol.e2e.E2EChecker` per protected
frame), in that order: a frame rejected for any of the first four never enters the sequence.
A range check is compiled only for signals whose range is narrower than their bits (on the raw
integer, against the raw values the range's ends round to: exactly what an encoder can produce).

Why compiled: the layout (bit positions, scale, offset, ranges, data IDs) comes from the DBC, and
interpreting it per frame, as cantools does, costs microseconds. At load time each frame becomes
two small Python functions with its constants inlined. What they do, and why it is fast:

- one ``struct`` unpack/pack per frame: byte-aligned signals are struct fields, sub-byte
  signals share a ``B`` field per byte; a frame with a signal across a byte boundary is one
  64-bit integer, split with shifts and masks. ``struct`` also enforces the DLC (its error
  becomes :class:`~ammr.errors.DlcError`), so there is no separate length check;
- the E2E CRC is one XOR of table entries per struct field, indexed by the field's raw value
  (:class:`~ammr.protocol.crc.FastE2ECrc`): no second pass over the bytes, and on encode the CRC
  is known before the single ``pack``;
- the alive-counter check inlines the checker's plainly-OK case
  (:meth:`~ammr.protocol.e2e.E2EChecker.inline_source`); every other case calls the checker;
- messages are frozen, slotted dataclasses, whose ``__init__`` pays ``object.__setattr__`` per
  field. Decoders fill a plain slotted *builder* class with the same slots (fast slot stores),
  then assign ``__class__``: the result is an ordinary instance of the message class, equal to
  one built by its constructor. If the layouts ever stopped being compatible the compiler falls
  back to the slot descriptors' ``__set__``;
- encoders range-check with chained comparisons and treat exactly-typed values on the fast
  path; anything unusual (a float for an int field, an int for an enum, a wrong type) takes a
  slow path that accepts it or raises :class:`~ammr.errors.EncodeError` naming the signal,
  value and range. Nothing is clamped.

Rounding, physical -> raw (the one rule of both sides of the wire): the quotient
``(value - offset) / scale`` in IEEE double, rounded to the nearest integer with exact halves
**away from zero** — C99 ``round()``. Why this rule and not Python's half to even: it is what the
generated C calls (cantools' ``*_encode`` helpers with ``use_round``, see
``firmware_spec/c/README.md``), so the firmware can use cantools' C as generated; it needs no
floating-point environment (``rint``/``nearbyint`` round half to even only under the default
rounding mode, which firmware may change); and both sides compute the same quotient from the
same double literals, so host and STM32 agree on every value, ties included (the tests sweep
every half step of every scaled signal through both). Python's ``round()`` would disagree on
about a third of the exact half steps (0.125 rad/s: raw 12 here, 13 on the board). The compiled
encoders inline ``floor(q + 0.49999999999999994)`` / ``ceil(q - 0.49999999999999994)``, which
is exactly ``round()`` for every finite double (and faster than Python's ``round``). Values of
types with their own arithmetic (``numpy.float32``) are rounded in that arithmetic.

The generated source is kept (``Codec.source(name)``) so a reader can see exactly what runs.

Pure: no I/O, no clock (``t_s`` is passed in), no imports of ``can``, threads or sockets.
"""

from __future__ import annotations

import enum
import math
import numbers
import operator
import struct
from collections.abc import Iterable
from types import ModuleType
from typing import Any

from ammr.errors import (
    CrcError,
    DecodeError,
    DlcError,
    EncodeError,
    LocalProtocolError,
    OutOfRangeError,
    SequenceError,
    SpecError,
    UnknownFrameError,
)
from ammr.firmware_spec.spec import HALF_DOWN, FrameSpec, SignalSpec, Spec, raw_bounds
from ammr.protocol.crc import FastE2ECrc, e2e_crc
from ammr.protocol.e2e import ACCEPTED, E2EChecker, E2EStatus
from ammr.protocol.naming import enum_name

__all__ = ["Codec"]

_STRUCT_CODES = {(8, False): "B", (8, True): "b", (16, False): "H", (16, True): "h",
                 (32, False): "I", (32, True): "i", (64, False): "Q", (64, True): "q"}
_LIST_CHOICE_BITS = 12  # unsigned choice signals up to this width decode through a list, wider through a dict


def _aligned(s: SignalSpec) -> bool:
    return s.start % 8 == 0 and (s.length, s.signed) in _STRUCT_CODES


def _in_one_byte(s: SignalSpec) -> bool:
    return s.start // 8 == (s.start + s.length - 1) // 8


def _f(x: float) -> str:
    return repr(float(x))


_raw_bounds = raw_bounds  # the raw values the signal's physical range maps to (what the encoder can produce)


def _range_checked(s: SignalSpec) -> bool:
    """Whether a received raw value of ``s`` can lie outside its DBC range (the range is
    narrower than the bits). Enum signals are checked by their value table, whose values the
    compiler requires to lie in the range."""
    lo, hi = raw_bounds(s)
    return not s.choices and (lo > s.raw_min or hi < s.raw_max)


def _table_scaled(s: SignalSpec) -> bool:
    """An aligned 8-bit scaled signal: a tuple lookup is cheaper than the int * float multiply
    (if every raw value is in range: the table is indexed by the unsigned byte)."""
    return s.length == 8 and s.start % 8 == 0 and not s.choices and not s.is_integer and not _range_checked(s)


def _needs_mask(s: SignalSpec) -> bool:
    """Whether a raw value of ``s`` must be masked to its bits before it is shifted into place:
    only negative ones (the compiler refuses ranges the bits cannot hold)."""
    return s.signed or _raw_bounds(s)[0] < 0


# Builder classes: plain slotted twins of the frozen message classes (see the module docstring).
_BUILDERS: dict[type, type | None] = {}


def _builder(cls: type) -> type | None:
    if cls in _BUILDERS:
        return _BUILDERS[cls]
    builder = None
    slots = cls.__dict__.get("__slots__")
    fields = list(getattr(cls, "__dataclass_fields__", {}))
    if isinstance(slots, tuple) and list(slots) == fields and cls.__bases__ == (object,):
        candidate = type(f"_{cls.__name__}Builder", (), {"__slots__": slots, "__module__": __name__})
        try:
            o = candidate()
            for name in fields:
                setattr(o, name, 0)
            o.__class__ = cls
            if type(o) is cls and all(getattr(o, name) == 0 for name in fields):
                builder = candidate
        except (TypeError, AttributeError):
            builder = None
    _BUILDERS[cls] = builder
    return builder


class _Field:
    """One struct field of a frame's payload.

    ``role``: ``sig`` (a byte-aligned signal), ``lo``/``hi`` (the two 16-bit halves of a 32-bit
    signal of an E2E frame, so the CRC tables take them without shifts), ``byte`` (a byte shared
    by sub-byte signals) or ``pad`` (an unused byte or pair an E2E CRC still covers).
    """

    __slots__ = ("offset", "code", "dcode", "name", "signal", "role")

    def __init__(self, offset: int, code: str, name: str, signal: SignalSpec | None, role: str,
                 dcode: str | None = None) -> None:
        self.offset, self.code, self.name, self.signal, self.role = offset, code, name, signal, role
        self.dcode = dcode or code  # the struct code decoding reads it with (``code`` is for encoding)

    @property
    def size(self) -> int:
        return struct.calcsize("<" + self.code)


class _FrameCompiler:
    """Writes the decode and encode functions of one frame as Python source.

    The generated code favours what CPython 3.11 runs fastest: tuple lookups and int ``+``/``*``
    (specialised bytecodes) over shifts and masks (generic ones), one struct call per frame.
    """

    def __init__(self, frame: FrameSpec, modulus: int) -> None:
        self.f = frame
        self.modulus = modulus
        self.e2e = frame.has_e2e
        self.where = f"{frame.name} (0x{frame.frame_id:03X})"
        sigs = list(frame.signals)
        for s in sigs:
            if s.start < 0 or s.start + s.length > 8 * frame.dlc or s.length < 1:
                raise SpecError(f"{self.where}: signal {s.name} lies outside the {frame.dlc}-byte payload")
            if s.scale == 0:
                raise SpecError(f"{self.where}: signal {s.name} has scale 0")
            if math.isnan(s.minimum) or math.isnan(s.maximum) or s.minimum > s.maximum:
                raise SpecError(f"{self.where}: signal {s.name} needs a range [min|max]")
            lo, hi = _raw_bounds(s)
            if lo < s.raw_min or hi > s.raw_max:  # else encoding could wrap a value: never compile that
                raise SpecError(f"{self.where}: signal {s.name} range [{s.minimum:g}, {s.maximum:g}] needs raw "
                                f"values {lo}..{hi}, its {s.length} bits hold {s.raw_min}..{s.raw_max}")
            if s.choices and not all(lo <= k <= hi for k in s.choices):  # the table check is the range check
                raise SpecError(f"{self.where}: signal {s.name} has values {sorted(k for k in s.choices if not lo <= k <= hi)} "
                                f"outside its range [{s.minimum:g}, {s.maximum:g}]")
        if self.e2e:
            names = {s.name: s for s in sigs}
            crc, ctr = names.get("crc"), names.get("counter")
            if (frame.dlc != 8 or crc is None or (crc.start, crc.length, crc.signed) != (0, 8, False)
                    or ctr is None or (ctr.start, ctr.length, ctr.signed) != (8, 4, False)):
                raise SpecError(f"{self.where}: an E2E frame needs 8 bytes, crc in bits 0..7 and counter in bits "
                                "8..11 (ammr spec --check lists the problems)")
        self.payload = frame.payload_signals
        self.byte_sigs = [s for s in sigs if not _aligned(s) and _in_one_byte(s)]
        self.int_path = any(not _aligned(s) and not _in_one_byte(s) for s in sigs)
        self.fields: list[_Field] = []
        self.tables: dict[str, tuple[str, int]] = {}   # CRC table global -> ("byte"|"pair", position)
        self.extract_tables: dict[str, tuple[int, ...]] = {}  # sub-byte signal global -> raw by byte value
        self.scale_tables: dict[str, tuple[float, ...]] = {}  # 8-bit scaled signal global -> physical by byte
        if self.int_path:
            self.fmt = self.dec_fmt = "<Q" if frame.dlc == 8 else None
            return
        starts = {s.start // 8: s for s in sigs if _aligned(s)}
        byte_pos = {s.start // 8 for s in self.byte_sigs}
        used = set(starts) | byte_pos
        for p, s in starts.items():
            used.update(range(p, p + s.length // 8))
        fmt, dfmt, pad, pos = "<", "<", 0, 0
        while pos < frame.dlc:
            if pos in starts or pos in byte_pos or self.e2e:
                if pad:
                    fmt += f"{pad}x"
                    dfmt += f"{pad}x"
                    pad = 0
                if pos in starts:
                    s = starts[pos]
                    if self.e2e and s.length == 32:
                        new = [_Field(pos, "H", f"l_{s.name}", s, "lo"),
                               _Field(pos + 2, "h" if s.signed else "H", f"h_{s.name}", s, "hi")]
                    elif _table_scaled(s):  # decoded through a table of its 256 values, by unsigned byte
                        new = [_Field(pos, _STRUCT_CODES[(8, s.signed)], f"r_{s.name}", s, "sig", dcode="B")]
                        self.scale_tables[f"_S_{s.name}"] = tuple(
                            (u - 256 if s.signed and u > 127 else u) * s.scale + s.offset for u in range(256))
                    else:
                        new = [_Field(pos, _STRUCT_CODES[(s.length, s.signed)], f"r_{s.name}", s, "sig")]
                elif pos in byte_pos:
                    new = [_Field(pos, "B", f"b{pos}", None, "byte")]
                else:  # E2E: the CRC covers unused bytes too; take them in pairs where possible
                    pair = pos + 1 < frame.dlc and pos + 1 not in used
                    new = [_Field(pos, "H" if pair else "B", f"p{pos}", None, "pad")]
                for fld in new:
                    self.fields.append(fld)
                    fmt += fld.code
                    dfmt += fld.dcode
                    pos += fld.size
            else:
                pad += 1
                pos += 1
        if pad:
            fmt += f"{pad}x"
            dfmt += f"{pad}x"
        self.fmt, self.dec_fmt = fmt, dfmt

    # -- helpers --------------------------------------------------------------------------
    def _table(self, kind: str, pos: int) -> str:
        name = f"_{'B' if kind == 'byte' else 'P'}{pos}"
        self.tables[name] = (kind, pos)
        return name

    def _crc_expr_struct(self, with_pads: bool) -> str:
        """The E2E CRC of the unpacked (or about to be packed) fields; ``_B1K`` has K folded in."""
        terms = []
        for fld in self.fields:
            if fld.offset == 0 or (fld.role == "pad" and not with_pads):
                continue
            n, p = fld.name, fld.offset
            if p == 1:
                terms.append(f"_B1K[{n}]")  # byte 1 always holds the counter: a byte field
            elif fld.size == 1:
                terms.append(f"{self._table('byte', p)}[{n}]")
            elif fld.size == 2:
                terms.append(f"{self._table('pair', p)}[{n}]")
            else:  # pragma: no cover - 32-bit signals are split, 64-bit ones cannot share a frame with the CRC
                raise SpecError(f"{self.where}: no E2E CRC for an {fld.size}-byte field")
        return " ^ ".join(terms)

    def _crc_expr_raw(self) -> str:
        return (f"_K ^ {self._table('pair', 1)}[(raw >> 8) & 0xFFFF] ^ {self._table('pair', 3)}[(raw >> 24) & 0xFFFF]"
                f" ^ {self._table('pair', 5)}[(raw >> 40) & 0xFFFF] ^ {self._table('byte', 7)}[raw >> 56]")

    @staticmethod
    def _sign(expr: str, s: SignalSpec) -> str:
        if not s.signed:
            return expr
        half = 1 << (s.length - 1)
        return f"(({expr} ^ {half:#x}) - {half:#x})"

    def _extract(self, s: SignalSpec) -> str:
        """Expression of the raw value of a signal that is not a struct field of its own."""
        mask = (1 << s.length) - 1
        if self.int_path:
            shifted = f"(raw >> {s.start})" if s.start else "raw"
            expr = shifted if s.start + s.length == 64 else f"({shifted} & {mask:#x})"
            return self._sign(expr, s)
        byte, shift = s.start // 8, s.start % 8
        half = 1 << (s.length - 1)

        def raw(b: int) -> int:
            r = (b >> shift) & mask
            return r - (r & half) * 2 if s.signed else r

        name = f"_X_{s.name}"
        self.extract_tables[name] = tuple(raw(b) for b in range(256))
        return f"{name}[b{byte}]"

    def _physical(self, s: SignalSpec, raw: str | None = None) -> str:
        """The physical value of payload signal ``s`` from its raw value (local ``r_<name>`` or ``raw``)."""
        if s.choices:
            return f"e_{s.name}"
        raw = raw or f"r_{s.name}"
        if f"_S_{s.name}" in self.scale_tables:
            return f"_S_{s.name}[{raw}]"
        if s.is_integer:
            return raw
        expr = f"{raw} * {_f(s.scale)}"
        if s.offset:
            expr += f" + {_f(s.offset)}"
        return expr

    @staticmethod
    def _choice_list(s: SignalSpec) -> bool:
        return not s.signed and s.length <= _LIST_CHOICE_BITS

    # -- decode ---------------------------------------------------------------------------
    def decode_source(self, builder: bool, checker: E2EChecker | None) -> str:
        f = self.f
        L = [f"def dec_{f.name}(data, t_s=None):"]
        if self.int_path and self.fmt is None:  # DLC != 8: no struct code for the whole payload
            L += [f"    if len(data) != {f.dlc}:", "        raise _bad_data(data)",
                  "    raw = _from_bytes(data, 'little')"]
        else:
            names = ["raw"] if self.int_path else [fld.name for fld in self.fields]
            lhs = ", ".join(names) + ("," if len(names) == 1 else "")
            L += ["    try:", f"        {lhs} = _unpack(data)", "    except _UnpackErrors:",
                  "        raise _bad_data(data) from None"]
        if self.int_path:
            for s in f.signals:
                L.append(f"    r_{s.name} = {self._extract(s)}")
        if self.e2e:
            crc = self._crc_expr_raw() if self.int_path else self._crc_expr_struct(with_pads=True)
            L += [f"    if r_crc != {crc}:", "        raise _crc_fail(data)"]
        inline: dict[str, str] = {}  # raw values used once: computed where the field is set
        if not self.int_path:
            derived = [(s, self._extract(s)) for s in self.byte_sigs]
            derived += [(fld.signal, f"(h_{fld.signal.name} * 65536 + l_{fld.signal.name})")  # type: ignore[union-attr, misc]
                        for fld in self.fields if fld.role == "hi"]
            for s, expr in derived:
                if s.choices or s.name == "counter" or _range_checked(s):
                    L.append(f"    r_{s.name} = {expr}")
                else:
                    inline[s.name] = expr
        for s in self.payload:
            if s.choices:
                lookup = f"_E_{s.name}[r_{s.name}]" if self._choice_list(s) else f"_E_{s.name}.get(r_{s.name})"
                L += [f"    e_{s.name} = {lookup}", f"    if e_{s.name} is None:",
                      f"        raise _bad_choice('{s.name}', r_{s.name})"]
        for s in self.payload:  # the DBC range, checked on the raw value (the bounds encoders produce)
            if _range_checked(s):
                lo, hi = _raw_bounds(s)
                r = f"r_{s.name}"
                test = (f"not {lo} <= {r} <= {hi}" if lo > s.raw_min and hi < s.raw_max
                        else f"{r} < {lo}" if lo > s.raw_min else f"{r} > {hi}")
                L += [f"    if {test}:", f"        raise _out_of_range('{s.name}', {r})"]
        if self.e2e:
            assert checker is not None
            if (1 << 4) > self.modulus:  # E2E_P01: counter values >= the modulus (15) are invalid: the DBC range
                L += [f"    if r_counter >= {self.modulus}:", "        raise _out_of_range('counter', r_counter)"]
            L.append("    c = _chk")
            L.append(checker.inline_source("c", "r_counter", "t_s", "_e2e_slow(r_counter, t_s)").rstrip("\n"))
        values = ([(f.index_field, str(f.index))] if f.index_field else []) + \
                 [(s.name, self._physical(s, inline.get(s.name))) for s in self.payload]
        if builder:
            L.append("    o = _Builder()")
            L += [f"    o.{name} = {expr}" for name, expr in values]
            L.append("    o.__class__ = _cls")
        else:
            L.append("    o = _new(_cls)")
            L += [f"    _set_{name}(o, {expr})" for name, expr in values]
        L.append("    return o")
        return "\n".join(L) + "\n"

    # -- encode ---------------------------------------------------------------------------
    @staticmethod
    def _round_source(s: SignalSpec, r: str) -> list[str]:
        """Lines setting raw ``r`` from the range-checked physical ``v``: the quotient
        ``(v - offset) / scale`` (the IEEE double the C ``*_encode`` computes) rounded half away
        from zero, as ``floor(q + HALF_DOWN)`` / ``ceil(q - HALF_DOWN)`` (exact, see
        :func:`~ammr.firmware_spec.spec.round_half_away`; math.floor is also faster than round)."""
        h = repr(HALF_DOWN)
        if s.offset == 0 and s.scale > 0:
            q, test, pre = f"v / {_f(s.scale)}", "v", []   # sign(q) = sign(v): no temporary
        else:
            num = f"(v - {_f(s.offset)})" if s.offset else "v"
            q, test, pre = "q", "q", [f"        q = {num} / {_f(s.scale)}"]
        ends = ((s.minimum - s.offset) / s.scale, (s.maximum - s.offset) / s.scale)
        if min(ends) >= 0:      # every in-range value has q >= 0 (a tiny negative q still gives 0)
            return pre + [f"        {r} = _floor({q} + {h})"]
        if max(ends) <= 0:
            return pre + [f"        {r} = _ceil({q} - {h})"]
        return pre + [f"        {r} = _floor({q} + {h}) if {test} >= 0.0 else _ceil({q} - {h})"]

    def encode_source(self) -> str:
        f = self.f
        L = [f"def enc_{f.name}(m, counter=None):", "    try:"]
        for s in self.payload:
            r = f"r_{s.name}"
            if s.choices:
                L += [f"        {r} = m.{s.name}",
                      f"        if {r}.__class__ is not _C_{s.name}:",
                      f"            {r} = _slow('{s.name}', {r})"]
            elif s.is_integer:
                lo, hi = math.ceil(s.minimum), math.floor(s.maximum)
                L += [f"        {r} = m.{s.name}",
                      f"        if {r}.__class__ is not int or not {lo} <= {r} <= {hi}:",
                      f"            {r} = _slow('{s.name}', {r})"]
            else:
                L += [f"        v = m.{s.name}",
                      f"        if not {_f(s.minimum)} <= v <= {_f(s.maximum)}:",
                      f"            raise _bad_value('{s.name}', v)"]
                L += self._round_source(s, r)
        if not self.payload:
            L.append("        pass")
        L += ["    except _EncodeError:", "        raise",
              "    except Exception as exc:", "        raise _diagnose(m, exc) from None"]
        if self.e2e:
            L += ["    if counter is None:",
                  "        r_counter = _ctr[0]",
                  "        _ctr[0] = _NEXT[r_counter]",
                  f"    elif counter.__class__ is int and 0 <= counter < {self.modulus}:",
                  "        r_counter = counter",
                  "    else:",
                  "        raise _bad_value('counter', counter)"]
        else:
            L += ["    if counter is not None:", "        raise _bad_value('counter', counter)"]
        if self.int_path:
            parts = []
            for s in f.signals:
                if s.name == "crc" and self.e2e:
                    continue
                term = f"(r_{s.name} & {(1 << s.length) - 1:#x})" if _needs_mask(s) else f"r_{s.name}"
                parts.append(f"{term} << {s.start}" if s.start else term)
            L.append("    raw = " + " | ".join(parts or ["0"]))
            if self.e2e:
                L.append(f"    raw |= {self._crc_expr_raw()}")
            if self.fmt is not None:
                L.append(f"    return {f.frame_id}, _pack(raw)")
            else:
                L.append(f"    return {f.frame_id}, raw.to_bytes({f.dlc}, 'little')")
            return "\n".join(L) + "\n"
        for fld in self.fields:
            if fld.role == "byte":
                subs = [s for s in self.byte_sigs if s.start // 8 == fld.offset]
                if any(_needs_mask(s) for s in subs):
                    terms = []
                    for s in subs:
                        t = f"(r_{s.name} & {(1 << s.length) - 1:#x})" if _needs_mask(s) else f"r_{s.name}"
                        terms.append(f"{t} << {s.start % 8}" if s.start % 8 else t)
                    L.append(f"    {fld.name} = {' | '.join(terms)}")
                else:  # in-range unsigned values do not overlap: + and * are exact (and faster)
                    terms = [f"r_{s.name} * {1 << (s.start % 8)}" if s.start % 8 else f"r_{s.name}" for s in subs]
                    L.append(f"    {fld.name} = {' + '.join(terms)}")
            elif fld.role == "hi":
                n = fld.signal.name  # type: ignore[union-attr]
                L.append(f"    l_{n} = r_{n} & 0xFFFF")
                L.append(f"    h_{n} = r_{n} >> 16")
        if self.e2e:
            L.append(f"    r_crc = {self._crc_expr_struct(with_pads=False)}")
        args = ["0" if fld.role == "pad" else fld.name for fld in self.fields]
        L.append(f"    return {f.frame_id}, _pack({', '.join(args)})")
        return "\n".join(L) + "\n"


class Codec:
    """Encoder/decoder of one endpoint, compiled from ``spec`` (default: the embedded spec).

    - ``encode(msg, *, counter=None) -> (arbitration_id, bytes)``: range-checked; protected
      frames get this endpoint's next alive counter (or ``counter``, to emulate a faulty sender,
      which leaves the endpoint's own counter alone) and their CRC. Raises
      :class:`~ammr.errors.EncodeError` naming the signal, value and range.
    - ``decode(arbitration_id, data, t_s=None) -> message``: raises a
      :class:`~ammr.errors.RemoteProtocolError`: ``UnknownFrameError``, ``DlcError``,
      ``CrcError``, ``DecodeError`` (a value outside its table), ``OutOfRangeError`` (a value
      outside its signal's DBC range [min|max], naming the signal, the value and the raw
      integer), ``SequenceError`` (repeated / out of sequence, after the checker counted it). A
      frame rejected for CRC or a value does not touch the alive-counter sequence. Data that is not bytes-like raises
      :class:`~ammr.errors.LocalProtocolError` (a bug on this side, not the peer's).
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
        for frame in spec.frames.values():
            cls = getattr(messages, frame.family, None)
            if cls is None:
                raise SpecError(f"{frame.name}: no class {frame.family} in {messages.__name__}; "
                                "run `ammr spec --generate` after changing the DBC")
            expected = ([frame.index_field] if frame.index_field else []) + [s.name for s in frame.payload_signals]
            if list(getattr(cls, "__dataclass_fields__", {})) != expected:
                raise SpecError(f"{frame.name}: {cls.__name__} has fields {list(getattr(cls, '__dataclass_fields__', {}))}, "
                                f"the DBC has {expected}; run `ammr spec --generate`")
            self._compile(frame, cls, messages, fast)
        for cls, (field, table) in self._enc_by_index.items():
            self._enc[cls] = self._family_encoder(cls, field, table)
        self.frames_by_id = spec.by_id
        # The hot entry points as plain functions on the instance: no bound-method call, no
        # attribute lookups (the methods below document them and behave the same).
        ns: dict[str, Any] = {"_dec": self._dec, "_enc": self._enc, "_unknown": _unknown, "_not_ours": _not_ours}
        exec(_compiled(_DISPATCH_SOURCE, "<ammr codec dispatch>"), ns)
        ns["decode"].__doc__, ns["encode"].__doc__ = Codec.decode.__doc__, Codec.encode.__doc__
        if type(self).decode is Codec.decode:  # a subclass's own decode/encode stays in charge
            self.decode = ns["decode"]  # type: ignore[method-assign]
        if type(self).encode is Codec.encode:
            self.encode = ns["encode"]  # type: ignore[method-assign]

    # -- compilation ----------------------------------------------------------------------
    def _compile(self, frame: FrameSpec, cls: type, messages: ModuleType, fast: FastE2ECrc) -> None:
        e2e = self.spec.e2e
        comp = _FrameCompiler(frame, e2e.counter_modulus)
        where = comp.where
        builder = _builder(cls)
        ns: dict[str, Any] = {
            "_cls": cls, "_Builder": builder, "_new": object.__new__, "_from_bytes": int.from_bytes,
            "_floor": math.floor, "_ceil": math.ceil, "_EncodeError": EncodeError, "_UnpackErrors": (struct.error, TypeError),
        }
        if comp.fmt is not None:
            assert comp.dec_fmt is not None  # set together with fmt
            ns.update(_unpack=struct.Struct(comp.dec_fmt).unpack, _pack=struct.Struct(comp.fmt).pack)
        if builder is None:
            if frame.index_field:
                ns[f"_set_{frame.index_field}"] = cls.__dict__[frame.index_field].__set__
            for s in frame.payload_signals:
                ns[f"_set_{s.name}"] = cls.__dict__[s.name].__set__
        enum_classes: dict[str, type] = {}
        for s in frame.payload_signals:
            if s.choices:
                enum_cls = getattr(messages, enum_name(s))
                enum_classes[s.name] = enum_cls
                members = {v: enum_cls(v) for v in s.choices}
                if comp._choice_list(s):
                    ns[f"_E_{s.name}"] = tuple(members.get(v) for v in range(1 << s.length))
                else:
                    ns[f"_E_{s.name}"] = members
                # The fast path takes a member of the field's enum class as valid: only if every member is.
                ns[f"_C_{s.name}"] = enum_cls if {int(m) for m in enum_cls} <= set(s.choices) else _Never
        signals = {s.name: s for s in frame.signals}

        def range_text(s: SignalSpec) -> str:
            if s.choices:
                return "one of " + ", ".join(f"{k} ({v})" for k, v in s.choices.items())
            rng = f"[{s.minimum:g}, {s.maximum:g}]" + (f" {s.unit}" if s.unit else "")
            return "an integer in " + rng if s.is_integer else rng

        def bad_value(name: str, value: Any, why: str | None = None) -> EncodeError:
            if name == "counter":
                text = (f"{where}: counter = {value!r} is outside 0..{e2e.counter_modulus - 1}" if frame.has_e2e
                        else f"{where}: counter = {value!r} given, but the frame has no E2E counter")
                return EncodeError(text, frame_id=frame.frame_id, field="counter", value=value)
            s = signals[name]
            text = f"{where}: {name} = {value!r} is outside its range {range_text(s)}"
            if why:
                text = f"{where}: {name} = {value!r} {why}; its range is {range_text(s)}"
            return EncodeError(text, frame_id=frame.frame_id, field=name, value=value)

        def slow(name: str, value: Any) -> int:
            """The slow path of an integer or enum field: accept what is exactly representable, else raise."""
            s = signals[name]
            if s.choices:
                enum_cls = enum_classes[name]
                if isinstance(value, enum.Enum) and not isinstance(value, enum_cls):
                    raise bad_value(name, value, f"is a {type(value).__name__}, not a {enum_cls.__name__}")
            iv = _as_int(value)
            if iv is None:
                raise bad_value(name, value, "is not an integer")
            if s.choices:
                if iv not in s.choices:
                    raise bad_value(name, value)
            elif not math.ceil(s.minimum) <= iv <= math.floor(s.maximum):
                raise bad_value(name, value)
            return iv

        def diagnose(m: Any, exc: Exception) -> EncodeError:
            """After an unexpected exception in the fast path: the precise error, naming the field."""
            for s in frame.payload_signals:
                try:
                    v = getattr(m, s.name)
                except AttributeError:
                    return EncodeError(f"{where}: {type(m).__name__} has no field {s.name}", frame_id=frame.frame_id,
                                       field=s.name, value=m)
                if s.choices or s.is_integer:
                    try:
                        slow(s.name, v)
                    except EncodeError as err:
                        return err
                    continue
                if isinstance(v, bool) or not isinstance(v, numbers.Real):
                    return bad_value(s.name, v, f"is a {type(v).__name__}, not a real number")
                try:
                    fv = float(v)
                except (TypeError, ValueError, OverflowError):
                    return bad_value(s.name, v, "is not a real number")
                if not s.minimum <= fv <= s.maximum:
                    return bad_value(s.name, v)
            return EncodeError(f"{where}: cannot encode {m!r}: {type(exc).__name__}: {exc}", frame_id=frame.frame_id,
                               field=None, value=m)

        def bad_data(data: Any) -> DlcError | LocalProtocolError:
            try:
                n = len(data)
                memoryview(data)
            except TypeError:
                return LocalProtocolError(f"{where}: data must be bytes-like, got {type(data).__name__}",
                                          frame_id=frame.frame_id, field="data", value=data)
            return DlcError(f"{where}: DLC {n}, expected {frame.dlc}", frame_id=frame.frame_id, field="dlc", value=n)

        def bad_choice(name: str, raw: int) -> DecodeError:
            known = ", ".join(f"{k}={v}" for k, v in signals[name].choices.items())  # type: ignore[union-attr]
            return DecodeError(f"{where}: {name} = {raw} is not a defined value ({known})", frame_id=frame.frame_id,
                               field=name, value=raw)

        def out_of_range(name: str, raw: int) -> OutOfRangeError:
            s = signals[name]
            value = raw * s.scale + s.offset
            unit = f" {s.unit}" if s.unit else ""
            return OutOfRangeError(f"{where}: {name} = {value!r}{unit} (raw {raw}) is outside its range "
                                   f"[{s.minimum:g}, {s.maximum:g}]{unit}", frame_id=frame.frame_id, field=name,
                                   value=value, raw=raw)

        ns.update(_bad_data=bad_data, _bad_choice=bad_choice, _bad_value=bad_value, _slow=slow, _diagnose=diagnose,
                  _out_of_range=out_of_range)
        if frame.has_e2e:
            checker = E2EChecker(modulus=e2e.counter_modulus, max_delta=frame.e2e_max_delta,
                                 sync_frames=e2e.sync_frames, timeout_s=frame.timeout_s, resync=frame.e2e_resync,
                                 period_s=frame.period_s if frame.e2e_freshness_s else 0.0,
                                 tolerance_s=frame.e2e_freshness_s)
            self.checkers[frame.name] = checker
            ctr = [0]
            self.tx_counters[frame.name] = ctr
            data_id = frame.e2e_data_id
            assert data_id is not None  # has_e2e

            def crc_fail(data: Any, checker: E2EChecker = checker) -> CrcError:
                checker.crc_error()
                want = e2e_crc(data_id, data)
                return CrcError(f"{where}: CRC mismatch: byte 0 = 0x{data[0]:02X}, expected 0x{want:02X} over data ID "
                                f"0x{data_id:04X} and bytes 1..7 ({bytes(data).hex()})", frame_id=frame.frame_id,
                                field="crc", value=data[0], status=E2EStatus.CRC_ERROR)

            def seq_fail(status: E2EStatus, counter: int, prev: int | None, checker: E2EChecker = checker) -> SequenceError:
                if status is E2EStatus.REPEATED:
                    what = f"alive counter {counter} repeated (stale or frozen sender)"
                elif status is E2EStatus.WRONG_SEQUENCE and prev is not None and \
                        (counter - prev) % checker.modulus <= checker.max_delta:
                    what = (f"alive counter {counter} after {prev} arrived sooner than the sender's schedule "
                            f"allows: a stale copy, ignored")
                elif status is E2EStatus.WRONG_SEQUENCE and not checker.resync:
                    what = (f"alive counter {counter} after {prev} is outside the forward window of "
                            f"{checker.max_delta}: a stale copy, ignored")
                elif status is E2EStatus.WRONG_SEQUENCE:
                    what = f"alive counter jumped from {prev} to {counter}, {checker.last_lost} frames lost"
                elif status is E2EStatus.SYNC:
                    what = f"alive counter {counter} (after {prev}): resynchronising after a sequence error"
                else:  # pragma: no cover - check() returns no other rejecting status
                    what = f"alive counter {counter}: {status.value}"
                return SequenceError(f"{where}: {what}", frame_id=frame.frame_id, field="counter", value=counter,
                                     status=status, lost=checker.last_lost)

            def e2e_slow(counter: int, t_s: float | None, checker: E2EChecker = checker) -> None:
                prev = checker.last_counter
                st = checker.check(counter, t_s)
                if st not in ACCEPTED:
                    raise seq_fail(st, counter, prev)

            ns.update(checker.inline_namespace())
            ns["_e2e_slow"] = e2e_slow
            ns.update(_K=fast.K(data_id), _chk=checker, _crc_fail=crc_fail, _seq_fail=seq_fail, _ctr=ctr,
                      _NEXT=checker._next)
        else:
            checker = None
        src = comp.decode_source(builder is not None, checker) + "\n" + comp.encode_source()
        for name, (kind, pos) in comp.tables.items():  # the CRC tables the generated code refers to
            ns[name] = fast.byte(pos) if kind == "byte" else fast.pair(pos)
        ns.update(comp.extract_tables)
        ns.update(comp.scale_tables)
        if frame.has_e2e:
            ns["_B1K"] = tuple(ns["_K"] ^ v for v in fast.byte(1))
        self._sources[frame.name] = src
        exec(_compiled(src, f"<ammr codec {frame.name}>"), ns)
        self._dec[frame.frame_id] = ns[f"dec_{frame.name}"]
        enc = ns[f"enc_{frame.name}"]
        self._frame_of_cls.setdefault(cls, []).append(frame)
        if frame.index_field:
            _, table = self._enc_by_index.setdefault(cls, (frame.index_field, {}))
            table[frame.index] = enc  # type: ignore[index]
        else:
            self._enc[cls] = enc

    @staticmethod
    def _family_encoder(cls: type, field: str, table: dict[int, Any]):
        known = ", ".join(map(str, sorted(table)))

        def bad_index(m: Any) -> EncodeError:
            index = getattr(m, field, None)
            return EncodeError(f"{cls.__name__}: {field} = {index!r} has no frame (known: {known})",
                               field=field, value=index)

        src = (f"def enc_{cls.__name__}(m, counter=None):\n"
               "    try:\n"
               f"        enc = _by_index[m.{field}]\n"
               "    except (KeyError, TypeError):\n"
               "        raise _bad_index(m) from None\n"
               "    return enc(m, counter)\n")
        ns: dict[str, Any] = {"_by_index": dict(table), "_bad_index": bad_index}
        exec(_compiled(src, f"<ammr codec {cls.__name__}>"), ns)
        return ns[f"enc_{cls.__name__}"]

    # -- public API -----------------------------------------------------------------------
    def encode(self, msg: Any, *, counter: int | None = None) -> tuple[int, bytes]:
        """``msg`` -> ``(arbitration_id, payload)``; see the class docstring."""
        try:
            enc = self._enc[msg.__class__]
        except KeyError:
            raise _not_ours(msg) from None
        return enc(msg, counter)

    def decode(self, arbitration_id: int, data: bytes | bytearray, t_s: float | None = None) -> Any:
        """``(arbitration_id, payload)`` received at ``t_s`` -> message; see the class docstring."""
        try:
            dec = self._dec[arbitration_id]
        except (KeyError, TypeError):
            raise _unknown(arbitration_id, data) from None
        return dec(data, t_s)

    def decoder(self, arbitration_id: int):
        """The compiled decode function ``(data, t_s=None) -> message`` of one frame (for hot loops)."""
        try:
            return self._dec[arbitration_id]
        except (KeyError, TypeError):
            raise _unknown(arbitration_id, None) from None

    def knows(self, arbitration_id: int) -> bool:
        try:
            return arbitration_id in self._dec
        except TypeError:
            return False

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


def _as_int(value: Any) -> int | None:
    """``value`` as an exact int, or None: ints (and bools, IntEnums, numpy ints), integral reals."""
    try:
        return operator.index(value)
    except TypeError:
        pass
    if isinstance(value, numbers.Real) and not isinstance(value, bool):
        try:
            fv = float(value)
        except (TypeError, ValueError, OverflowError):
            return None
        if math.isfinite(fv) and fv.is_integer() and fv == value:
            return int(fv)
    return None


_DISPATCH_SOURCE = """\
def decode(arbitration_id, data, t_s=None):
    try:
        dec = _dec[arbitration_id]
    except (KeyError, TypeError):
        raise _unknown(arbitration_id, data) from None
    return dec(data, t_s)

def encode(msg, *, counter=None):
    try:
        enc = _enc[msg.__class__]
    except KeyError:
        raise _not_ours(msg) from None
    return enc(msg, counter)
"""


_CODE: dict[tuple[str, str], Any] = {}


def _compiled(src: str, filename: str):
    """Code objects are immutable: compile each generated source once per process (every
    emulated board and every reset builds a Codec; compiling is most of that cost)."""
    code = _CODE.get((src, filename))
    if code is None:
        code = _CODE[(src, filename)] = compile(src, filename, "exec")
    return code


def _not_ours(msg: Any) -> EncodeError:
    return EncodeError(f"cannot encode {type(msg).__name__}: not a message of this spec", field="message", value=msg)


class _Never:
    """A class no value has: makes an encoder's enum fast path always take the slow path."""


def _unknown(arbitration_id: Any, data: Any) -> UnknownFrameError:
    try:
        ident = f"0x{arbitration_id:03X}"
    except (TypeError, ValueError):
        ident = repr(arbitration_id)
    try:
        size = f" ({len(data)} bytes)" if data is not None else ""
    except TypeError:
        size = ""
    return UnknownFrameError(f"unknown frame ID {ident}{size}", frame_id=arbitration_id if isinstance(arbitration_id, int) else None,
                             field="arbitration_id", value=arbitration_id)
