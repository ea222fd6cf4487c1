"""Fuzz: 100,000 random (id, data) pairs into the decoder raise nothing outside ProtocolError.

Seeded, so it is the same 100,000 frames on every run. IDs are biased toward the spec's IDs
(so most frames reach a real decoder) with the rest anywhere in 0..0x7FF and a few outside it;
the DLC is 0..8 (mostly 8); a share of the E2E frames gets a valid CRC so the alive-counter and
enum paths are reached, not only the CRC check. Also: decoding never corrupts the codec (a
good frame still decodes afterwards) and every rejection is counted where the design says.
"""

from __future__ import annotations

import random
from collections import Counter

from ammr.errors import CrcError, DecodeError, DlcError, ProtocolError, SequenceError, UnknownFrameError
from ammr.protocol.codec import Codec
from ammr.protocol.crc import e2e_crc

N = 100_000


def fuzz_frames(spec, n: int, seed: int):
    rng = random.Random(seed)
    ids = sorted(spec.by_id)
    for _ in range(n):
        r = rng.random()
        if r < 0.80:
            fid = rng.choice(ids)
        elif r < 0.98:
            fid = rng.randrange(0x800)
        else:
            fid = rng.choice((-1, 0x800, 0x1FFFFFFF, 2**40))
        dlc = 8 if rng.random() < 0.75 else rng.randrange(9)
        data = bytearray(rng.getrandbits(8) for _ in range(dlc))
        frame = spec.by_id.get(fid)
        if frame is not None and frame.has_e2e and dlc == 8 and rng.random() < 0.5:
            if rng.random() < 0.5:
                data[1] = (data[1] & 0xF0) | rng.randrange(16)
            data[0] = e2e_crc(frame.e2e_data_id, data)
        yield fid, bytes(data), rng.random() * 10.0 if rng.random() < 0.8 else None


def test_fuzz_raises_only_protocol_errors(spec) -> None:
    codec = Codec(spec)
    kinds: Counter[str] = Counter()
    decoded = 0
    for fid, data, t_s in fuzz_frames(spec, N, seed=20260101):
        try:
            msg = codec.decode(fid, data, t_s)
        except ProtocolError as exc:
            kinds[type(exc).__name__] += 1
            assert exc.frame_id == fid
            continue
        decoded += 1
        assert type(msg).__name__ == spec.by_id[fid].family
    # The fuzz reached every outcome, not only the first check.
    assert decoded > 10_000
    for kind in (UnknownFrameError, DlcError, CrcError, SequenceError, DecodeError):
        assert kinds[kind.__name__] > 100, kinds
    # And the codec still works.
    tx = Codec(spec)
    from ammr.protocol.messages import WheelSpeeds

    m = WheelSpeeds(1.0, 2.0, 3.0, 4.0)
    assert codec.decode(*tx.encode(m)) == m


def _outcome(codec, fid, data, t_s):
    try:
        return ("ok", codec.decode(fid, data, t_s))
    except ProtocolError as exc:
        return (type(exc).__name__, str(exc), exc.frame_id, exc.field)


def test_fuzz_with_bytearray_and_memoryview(spec) -> None:
    """Every bytes-like buffer decodes exactly as ``bytes`` does: the same message, or the same
    rejection (class, text, frame and field), frame after frame, with the same E2E state
    behind it (two codecs fed the same sequence). A decoder that refused or misread a
    bytearray or a memoryview (of bytes, of a bytearray, a slice of a larger buffer) fails here."""
    ref, codec = Codec(spec), Codec(spec)
    kinds: Counter[str] = Counter()
    views = (bytearray, memoryview, lambda d: memoryview(bytearray(d)), lambda d: memoryview(b"\xa5" + d)[1:])
    for i, (fid, data, t_s) in enumerate(fuzz_frames(spec, 20_000, seed=7)):
        buf = views[i % len(views)](data)
        want = _outcome(ref, fid, data, t_s)
        got = _outcome(codec, fid, buf, t_s)
        assert got == want, (i, hex(fid) if isinstance(fid, int) else fid, type(buf).__name__, data.hex())
        kinds[want[0]] += 1
    # Both paths were exercised: most frames decode, and every kind of rejection occurred.
    assert kinds["ok"] > 2_000, kinds
    for kind in ("UnknownFrameError", "DlcError", "CrcError", "SequenceError"):
        assert kinds[kind] > 20, kinds


def test_rejections_are_counted_by_the_checkers(spec) -> None:
    codec = Codec(spec)
    crc_errors = 0
    for fid, data, t_s in fuzz_frames(spec, 20_000, seed=99):
        try:
            codec.decode(fid, data, t_s)
        except CrcError:
            crc_errors += 1
        except ProtocolError:
            pass
    assert sum(c.crc_errors for c in codec.checkers.values()) == crc_errors > 0
