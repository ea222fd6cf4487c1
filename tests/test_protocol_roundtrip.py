"""Round trips of every message family over its full signal ranges (hypothesis, derandomized).

Strategies are built from the spec's ``SignalSpec`` (min, max, scale, offset, value tables), so a
change to the DBC changes what is tested:

- values on the wire grid (``raw * scale + offset`` inside ``[min, max]``, enum members, family
  indices) survive ``decode(encode(m))`` exactly;
- arbitrary floats inside ``[min, max]`` come back within half a wire step;
- raw payloads (built here bit by bit from the DBC layout, with a valid E2E CRC) survive
  ``encode(decode(bytes))`` exactly.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import pickle

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ammr.firmware_spec import default_spec
from ammr.firmware_spec.spec import FrameSpec, SignalSpec
from ammr.protocol import messages
from ammr.protocol.codec import Codec
from ammr.protocol.crc import e2e_crc
from ammr.protocol.naming import enum_name

SPEC = default_spec()
FAMILIES = sorted(SPEC.families)
TX, RX = Codec(SPEC), Codec(SPEC)


def raw_bounds(s: SignalSpec) -> tuple[int, int]:
    """Raw values whose physical value lies in [min, max] (and that the bits hold)."""
    lo = max(s.raw_min, math.floor((s.minimum - s.offset) / s.scale) - 1)
    hi = min(s.raw_max, math.ceil((s.maximum - s.offset) / s.scale) + 1)
    while lo * s.scale + s.offset < s.minimum:
        lo += 1
    while hi * s.scale + s.offset > s.maximum:
        hi -= 1
    return lo, hi


def exact_value(s: SignalSpec) -> st.SearchStrategy:
    if s.choices:
        return st.sampled_from(list(getattr(messages, enum_name(s))))
    lo, hi = raw_bounds(s)
    raws = st.integers(lo, hi) | st.sampled_from([lo, hi, max(lo, min(hi, 0))])
    return raws if s.is_integer else raws.map(lambda r: r * s.scale + s.offset)


def any_value(s: SignalSpec) -> st.SearchStrategy:
    if s.choices or s.is_integer:
        return exact_value(s)
    return st.floats(min_value=s.minimum, max_value=s.maximum, allow_nan=False, allow_infinity=False)


def message(family: str, value) -> st.SearchStrategy:
    frames = SPEC.families[family]
    cls = getattr(messages, family)

    @st.composite
    def build(draw):
        frame = draw(st.sampled_from(frames))
        kw = {frame.index_field: frame.index} if frame.index_field else {}
        for s in frame.payload_signals:
            kw[s.name] = draw(value(s))
        return frame, cls(**kw)

    return build()


def roundtrip(msg):
    fid, data = TX.encode(msg)
    RX.reset_e2e()            # each example is judged on its own (INITIAL)
    return fid, data, RX.decode(fid, data)


@pytest.mark.parametrize("family", FAMILIES)
@settings(max_examples=60)
@given(data=st.data())
def test_exact_values_round_trip(family: str, data) -> None:
    frame, msg = data.draw(message(family, exact_value))
    fid, payload, out = roundtrip(msg)
    assert fid == frame.frame_id and len(payload) == frame.dlc
    assert out == msg
    assert hash(out) == hash(msg)


@pytest.mark.parametrize("family", FAMILIES)
@settings(max_examples=60)
@given(data=st.data())
def test_floats_in_range_round_trip_within_half_a_step(family: str, data) -> None:
    frame, msg = data.draw(message(family, any_value))
    _, _, out = roundtrip(msg)
    for s in frame.payload_signals:
        got, want = getattr(out, s.name), getattr(msg, s.name)
        if s.choices or s.is_integer:
            assert got == want, s.name
        else:
            assert abs(got - want) <= abs(s.scale) / 2 * (1 + 1e-9) + 1e-12 * abs(want), (s.name, want, got)
            assert s.minimum - abs(s.scale) <= got <= s.maximum + abs(s.scale)


def payload_bytes(frame: FrameSpec, raws: dict[str, int]) -> bytes:
    """The payload from raw values, straight from the DBC layout (Intel, LSB at ``start``)."""
    word = 0
    for s in frame.signals:
        word |= (raws.get(s.name, 0) & ((1 << s.length) - 1)) << s.start
    data = word.to_bytes(frame.dlc, "little")
    if frame.has_e2e:
        data = bytes([e2e_crc(frame.e2e_data_id, data)]) + data[1:]
    return data


@st.composite
def raw_frame(draw):
    frame = draw(st.sampled_from(sorted(SPEC.frames.values(), key=lambda f: f.frame_id)))
    raws = {}
    for s in frame.signals:
        if s.name == "crc" and frame.has_e2e:
            continue
        if s.name == "counter" and frame.has_e2e:
            raws[s.name] = draw(st.integers(0, SPEC.e2e.counter_modulus - 1))
        elif s.choices:
            raws[s.name] = draw(st.sampled_from(sorted(s.choices)))
        else:
            raws[s.name] = draw(st.integers(*raw_bounds(s)))
    return frame, raws


@settings(max_examples=400)
@given(raw_frame())
def test_bytes_round_trip(fr) -> None:
    frame, raws = fr
    data = payload_bytes(frame, raws)
    RX.reset_e2e()
    msg = RX.decode(frame.frame_id, data)
    assert TX.encode(msg, counter=raws.get("counter") if frame.has_e2e else None) == (frame.frame_id, data)
    for s in frame.payload_signals:
        want = raws[s.name] * s.scale + s.offset if not (s.is_integer or s.choices) else raws[s.name]
        assert getattr(msg, s.name) == want, s.name


# -- the messages themselves ------------------------------------------------------------------

def test_every_family_is_a_frozen_slotted_dataclass() -> None:
    assert set(FAMILIES) == {cls.__name__ for cls in messages.MESSAGE_TYPES}
    for cls in messages.MESSAGE_TYPES:
        assert dataclasses.is_dataclass(cls)
        assert cls.__dataclass_params__.frozen
        assert "__slots__" in cls.__dict__ and "__dict__" not in dir(cls)


@pytest.mark.parametrize("family", FAMILIES)
def test_decoded_messages_are_ordinary_instances(family: str) -> None:
    frame = SPEC.families[family][-1]
    cls = getattr(messages, family)
    kw = {frame.index_field: frame.index} if frame.index_field else {}
    for s in frame.payload_signals:
        kw[s.name] = getattr(messages, enum_name(s))(max(s.choices)) if s.choices else (
            int(s.maximum) if s.is_integer else raw_bounds(s)[1] * s.scale + s.offset)
    built = cls(**kw)
    _, _, out = roundtrip(built)
    assert type(out) is cls and out == built and hash(out) == hash(built) and repr(out) == repr(built)
    assert not hasattr(out, "__dict__")
    name = next(iter(cls.__dataclass_fields__))
    with pytest.raises(dataclasses.FrozenInstanceError):
        setattr(out, name, 0)
    assert pickle.loads(pickle.dumps(out)) == out
    assert copy.deepcopy(out) == out and copy.copy(out) == out
    assert dataclasses.asdict(out) == dataclasses.asdict(built)
    assert dataclasses.replace(out) == built
