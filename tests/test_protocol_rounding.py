"""The encoder's rounding rule: exact half steps round half away from zero, as C99 ``round()``
does in the generated C (``firmware_spec/c/ammr.c``, cantools ``use_round``).

The sweep covers every scaled payload signal of every frame: every decimal half step
``(k + 1/2) * scale`` inside the range for signals of up to 2**17 raw steps, windows at the
ends, around zero and seeded random steps for the 32-bit ones (see ``support_sweep``). The
expected raw value is computed from the same IEEE quotient the encoders compute
(``value / scale``), by a reference that does not share the codec's formula. The C side runs
the same sweep in ``test_c_crosscheck.py``.
"""

from __future__ import annotations

import numpy as np
import pytest

from ammr.firmware_spec import default_spec
from ammr.protocol import messages
from ammr.protocol.codec import Codec
from support_sweep import encode_sweep, half_step_values, sweep_plan, quotient, raw_of, round_half_away, scaled_signals

SPEC = default_spec()


def sweep(spec, frame):
    """(signal, values, codec raw, reference raw) for every scaled signal of ``frame``."""
    sigs = scaled_signals(frame)
    plan = sweep_plan(spec)
    values = {s.name: half_step_values(s, full=plan[(frame.name, s.name)]) for s in sigs}
    payloads = encode_sweep(Codec(spec), messages, frame, values)
    n = len(payloads)
    out = []
    for s in sigs:
        v = np.array(values[s.name])
        idx = np.arange(n) % len(v)
        got = raw_of(s, payloads)
        out.append((s, v[idx], got, round_half_away(quotient(s, v[idx]))))
    return out


SWEPT = [f.name for f in sorted(SPEC.frames.values(), key=lambda f: f.frame_id) if scaled_signals(f)]


@pytest.mark.parametrize("frame_name", SWEPT)
def test_every_half_step_rounds_away_from_zero(spec, frame_name: str) -> None:
    frame = spec.frames[frame_name]
    ties = differ = total = 0
    for s, v, got, want in sweep(spec, frame):
        q = quotient(s, v)
        tie = np.abs(q - np.trunc(q)) == 0.5
        ties += int(tie.sum())
        differ += int((np.round(q).astype(np.int64) != want).sum())   # where half-to-even would disagree
        total += len(v)
        bad = np.nonzero(got != want)[0]
        if len(bad):
            i = bad[0]
            pytest.fail(f"{frame_name}.{s.name}: {len(bad)} of {len(v)} half steps encode off the rule; first: "
                        f"{v[i]!r} (quotient {q[i]!r}) -> raw {got[i]}, half away from zero gives {want[i]}")
    # The sweep reaches the cases that tell the rules apart.
    assert ties > 0 and differ > 0, (frame_name, total, ties, differ)


def test_every_frame_with_a_scaled_signal_is_swept() -> None:
    families = {"WheelCommand", "JointCommand", "WheelSpeeds", "WheelStatus", "WheelCurrents", "JointState",
                "ImuGyro", "ImuAccel", "DoseRate", "Heartbeat"}
    assert {SPEC.frames[name].family for name in SWEPT} == families and len(SWEPT) == 23


def test_the_issue_example(codec: Codec) -> None:
    # 0.125 / 0.01 is exactly 12.5 in IEEE double: raw 13 (half to even would give 12).
    from ammr.protocol.messages import WheelCommand

    _, data = codec.encode(WheelCommand(0.125, -0.125, 0.135, -0.005))
    raw = int.from_bytes(data, "little")
    speeds = [((raw >> start) & 0x1FFF) - (((raw >> start) & 0x1000) << 1) for start in (12, 25, 38, 51)]
    assert speeds == [13, -13, 14, -1]


def test_values_off_the_tie_round_to_nearest(codec: Codec, spec) -> None:
    """Next to every tie the rule is plain nearest: one ulp below 12.5 steps is 12, above is 13."""
    import math

    from ammr.protocol.messages import WheelCommand

    rx = Codec(spec)
    for v, want in ((math.nextafter(0.125, 0), 0.12), (math.nextafter(0.125, 1), 0.13),
                    (math.nextafter(-0.125, 0), -0.12), (math.nextafter(-0.125, -1), -0.13)):
        out = rx.decode(*codec.encode(WheelCommand(v, 0.0, 0.0, 0.0)))
        assert out.speed_fl_rad_s == want, v
