"""The C side (firmware_spec/c/) against the Python codec.

- The committed ``golden_vectors.txt`` equals a fresh one written by the Python codec, so a
  codec change without ``ammr spec --generate`` fails here (and in test_codegen).
- The vectors agree with independent references: the autosar-e2e package's E2E Profile 1
  (``e2e.p01``, data ID mode BOTH) and cantools' own Python decoder.
- ``ammr.c`` (cantools) + ``ammr_e2e.c`` (hand-written) + ``golden_test.c`` compile with
  ``gcc -std=c99 -Wall -Wextra -Werror`` (at -O0, -O2, and -O2 with the bitwise CRC) and the
  program agrees with every vector and checker trace; a corrupted file makes it fail.
Skipped only when gcc is absent outside CI; in CI (`CI` set) a missing gcc fails.
"""

from __future__ import annotations

import math
import os
import re
import shutil
import subprocess
from pathlib import Path

import pytest

from e2e.p01 import E2E_P01_DATAID_BOTH, e2e_p01_check, e2e_p01_protect

from ammr.firmware_spec import default_spec
from ammr.protocol.crc import e2e_crc
from ammr.tools.c_codegen import C_DIR, golden_vectors
from ammr.tools.codegen import repo_root

CFLAGS = ["-std=c99", "-Wall", "-Wextra", "-Werror"]
SOURCES = ["ammr.c", "ammr_e2e.c", "golden_test.c"]
VARIANTS = {"O0": [], "O2": ["-O2"], "O2-bitwise-crc": ["-O2", "-DAMMR_E2E_CRC_BITWISE"]}
STATUSES = {"OK", "OK_SOME_LOST", "INITIAL", "REPEATED", "WRONG_SEQUENCE", "SYNC", "CRC_ERROR", "NO_NEW_DATA", "NONE"}


def c_dir() -> Path:
    return repo_root() / C_DIR


def committed_vectors() -> str:
    return (c_dir() / "golden_vectors.txt").read_text(encoding="utf-8")


def parse_vectors(text: str) -> list[dict]:
    out = []
    for line in text.splitlines():
        if not line.startswith("V "):
            continue
        t = line.split(" ")
        n = int(t[7])
        assert len(t) == 8 + 4 * n, line
        out.append({
            "frame_id": int(t[1], 16), "name": t[2], "kind": t[3], "data": bytes.fromhex(t[4]),
            "data_id": None if t[5] == "-" else int(t[5], 16), "counter": None if t[6] == "-" else int(t[6]),
            "signals": {t[8 + 4 * k]: (int(t[9 + 4 * k]), float.fromhex(t[10 + 4 * k]), float.fromhex(t[11 + 4 * k]))
                        for k in range(n)},
        })
    return out


# ---------------------------------------------------------------------------------------------
# The vectors themselves


def test_committed_golden_vectors_equal_the_python_codec() -> None:
    fresh = golden_vectors(default_spec())
    committed = committed_vectors()
    if fresh != committed:
        diff = next((i, a, b) for i, (a, b) in enumerate(zip(committed.splitlines(), fresh.splitlines()))
                    if a != b) if committed.splitlines()[:1] else None
        pytest.fail("firmware_spec/c/golden_vectors.txt differs from what the Python codec writes now; run "
                    f"`ammr spec --generate` (then the C test checks the C side against it). First difference "
                    f"(line, committed, fresh): {diff}", pytrace=False)


def test_golden_vectors_cover_every_frame_and_counter() -> None:
    spec = default_spec()
    vectors = parse_vectors(committed_vectors())
    by_frame: dict[str, list[dict]] = {}
    for v in vectors:
        by_frame.setdefault(v["name"], []).append(v)
    assert set(by_frame) == set(spec.frames)
    for name, vs in by_frame.items():
        f = spec.frames[name]
        kinds = {v["kind"] for v in vs}
        assert {"min", "max", "zero", "rand_phys", "rand_raw"} <= kinds, name
        assert len(vs) >= 5, name
        if f.has_e2e:
            assert {v["counter"] for v in vs} == set(range(spec.e2e.counter_modulus)), name
            assert all(v["data_id"] == f.e2e_data_id for v in vs), name
        else:
            assert all(v["data_id"] is None and v["counter"] is None for v in vs), name
        assert [list(v["signals"]) for v in vs] == [[s.name for s in f.signals]] * len(vs), name
        # min and max vectors reach the signal ranges' ends
        for s in f.payload_signals:
            lo = next(v for v in vs if v["kind"] == "min")["signals"][s.name][1]
            hi = next(v for v in vs if v["kind"] == "max")["signals"][s.name][1]
            if s.choices:
                assert (lo, hi) == (min(s.choices), max(s.choices)), (name, s.name)
            else:
                assert math.isclose(lo, s.minimum, abs_tol=abs(s.scale)) and \
                    math.isclose(hi, s.maximum, abs_tol=abs(s.scale)), (name, s.name, lo, hi)


def test_golden_vectors_agree_with_reference_crc_and_cantools() -> None:
    """Independent of the compiled codec: the reference CRC and cantools' Python decoder."""
    spec = default_spec()
    db = spec.db
    for v in parse_vectors(committed_vectors()):
        where = f"{v['name']} {v['kind']} {v['data'].hex()}"
        if v["data_id"] is not None:
            d = v["data_id"]
            ref = bytearray(v["data"])
            e2e_p01_protect(ref, d, data_id_mode=E2E_P01_DATAID_BOTH, increment_counter=False)
            assert v["data"][0] == ref[0] == e2e_crc(d, v["data"]), where
            assert e2e_p01_check(bytearray(v["data"]), d, data_id_mode=E2E_P01_DATAID_BOTH), where
            assert v["data"][1] & 0x0F == v["counter"], where
        raw = db.decode_message(v["frame_id"], v["data"], decode_choices=False, scaling=False)
        phys = db.decode_message(v["frame_id"], v["data"], decode_choices=False, scaling=True)
        for name, (r, p, given) in v["signals"].items():
            assert raw[name] == r, (where, name)
            assert float(phys[name]) == p, (where, name, phys[name], p)
            s = spec.frames[v["name"]].signal(name)
            assert abs(p - given) <= abs(s.scale) / 2 + 4 * math.ulp(max(abs(p), abs(given))), (where, name)


def test_golden_vectors_include_ties_of_every_scaled_signal() -> None:
    """Every scaled signal is given, in some vector, an exact half step on which the two usual
    rules disagree (half to even would round toward zero), and the host rounded it away from
    zero: the C side's encode(input) must give the same raw value."""
    spec = default_spec()
    seen: dict[tuple[str, str], set[str]] = {}
    for v in parse_vectors(committed_vectors()):
        if not v["kind"].startswith("tie"):
            continue
        for s in spec.frames[v["name"]].payload_signals:
            if s.choices or s.is_integer:
                continue
            raw, _, given = v["signals"][s.name]
            q = (given - s.offset) / s.scale if s.offset else given / s.scale
            assert abs(q - math.trunc(q)) == 0.5, (v["name"], s.name, given, q)   # an exact tie
            assert round(q) != raw == math.trunc(q) + (1 if q > 0 else -1), (v["name"], s.name, given, raw)
            seen.setdefault((v["name"], s.name), set()).add("+" if q > 0 else "-")
    want = {(f.name, s.name) for f in spec.frames.values() for s in f.payload_signals
            if not (s.choices or s.is_integer)}
    assert set(seen) == want, want - set(seen)
    for (frame, name), signs in seen.items():
        s = spec.frames[frame].signal(name)
        assert signs == ({"+", "-"} if s.minimum < 0 < s.maximum else {"+"}), (frame, name, signs)


def parse_rejects(text: str) -> list[dict]:
    out = []
    for line in text.splitlines():
        if line.startswith("R "):
            t = line.split(" ")
            assert len(t) == 7, line
            out.append({"frame_id": int(t[1], 16), "name": t[2], "kind": t[3], "data": bytes.fromhex(t[4]),
                        "signal": t[5], "raw": int(t[6])})
    return out


def test_golden_vectors_include_every_range_reject() -> None:
    """Every signal whose DBC range is narrower than its bits gets frames with a raw value just
    outside each end (and at the end of its bits): cantools reads that raw value outside its
    range, the Python codec rejects the frame naming the signal; golden_test.c must find that
    signal, and only it, out of range (ammr_range.h)."""
    from ammr.errors import OutOfRangeError
    from ammr.protocol.codec import Codec

    spec = default_spec()
    db = spec.db
    rejects = parse_rejects(committed_vectors())
    sides: dict[tuple[str, str], set[str]] = {}
    for r in rejects:
        f = spec.frames[r["name"]]
        sig = db.get_message_by_frame_id(f.frame_id).get_signal_by_name(r["signal"])
        raw = db.decode_message(f.frame_id, r["data"], decode_choices=False, scaling=False)[r["signal"]]
        lo, hi = sig.scaled_to_raw(sig.minimum), sig.scaled_to_raw(sig.maximum)
        assert raw == r["raw"] and not lo <= raw <= hi, r
        rx = Codec(spec)
        with pytest.raises(OutOfRangeError) as ei:
            rx.decode(f.frame_id, r["data"])
        assert (ei.value.field, ei.value.raw) == (r["signal"], r["raw"]), r
        sides.setdefault((r["name"], r["signal"]), set()).add("low" if raw < lo else "high")
    want = {}
    for f in spec.frames.values():
        for s in f.payload_signals:
            if s.choices:
                continue
            lo, hi = s.minimum / s.scale, s.maximum / s.scale
            need = ({"low"} if round(lo) > s.raw_min else set()) | ({"high"} if round(hi) < s.raw_max else set())
            if need:
                want[(f.name, s.name)] = need
    assert sides == want


def test_checker_traces_cover_every_status() -> None:
    text = committed_vectors()
    returned = {line.split(" ")[4] for line in text.splitlines() if line.startswith("E ")}
    assert STATUSES <= returned, STATUSES - returned
    e = default_spec().e2e
    first = rf"^T spec {e.counter_modulus} {e.max_delta_counter} {e.sync_frames} 50 \d+ 1 0 0$"
    assert re.search(first, text, re.M), "the first trace uses the spec's settings"


# ---------------------------------------------------------------------------------------------
# The C program


@pytest.fixture(scope="module")
def gcc() -> str:
    path = shutil.which("gcc")
    if path is None and os.environ.get("CI"):
        pytest.fail("gcc not found on PATH in CI: .ci/run installs it; the C cross-check must run there")
    if path is None:
        pytest.skip("gcc not found on PATH: the C cross-check of firmware_spec/c/ needs gcc (CI installs it)")
    return path


def build(gcc: str, out_dir: Path, extra: list[str], name: str = "golden_test") -> Path:
    exe = out_dir / name
    src = c_dir()
    cmd = [gcc, *CFLAGS, *extra, "-I", str(src), *(str(src / s) for s in SOURCES), "-lm", "-o", str(exe)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, f"compile failed: {' '.join(cmd)}\n{proc.stdout}{proc.stderr}"
    return exe


@pytest.fixture(scope="module")
def golden_test_exe(gcc: str, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return build(gcc, tmp_path_factory.mktemp("c-O0"), VARIANTS["O0"])


def run(exe: Path, vectors: Path) -> subprocess.CompletedProcess:
    return subprocess.run([str(exe), str(vectors)], capture_output=True, text=True, timeout=60)


def n_vectors(text: str) -> int:
    return sum(1 for line in text.splitlines() if line.startswith("V "))


@pytest.mark.parametrize("variant", list(VARIANTS))
def test_c_side_agrees_with_every_golden_vector(variant: str, gcc: str, golden_test_exe: Path,
                                                tmp_path: Path) -> None:
    exe = golden_test_exe if variant == "O0" else build(gcc, tmp_path, VARIANTS[variant])
    proc = run(exe, c_dir() / "golden_vectors.txt")
    assert proc.returncode == 0, f"golden_test ({variant}) failed:\n{proc.stdout}{proc.stderr}"
    m = re.search(r"golden_test: OK: (\d+) frame vectors over (\d+) frames, (\d+) signals .*?"
                  r"physical (\d+) bit-exact, (\d+) within 1 ulp.*?(\d+) E2E frames.*?(\d+) checker traces, (\d+) steps",
                  proc.stdout)
    assert m, proc.stdout
    vectors, frames, signals, exact, ulp, e2e, traces, steps = map(int, m.groups())
    spec = default_spec()
    text = committed_vectors()
    assert vectors == n_vectors(text) and frames == len(spec.frames)
    assert exact + ulp == signals
    assert ulp == 0, "C and Python decode are both raw * scale + offset in IEEE double: expected bit-identical"
    assert e2e == sum(1 for v in parse_vectors(text) if v["data_id"] is not None)
    assert steps == sum(1 for line in text.splitlines() if line.startswith("E "))
    rejects = re.search(r"(\d+) range rejects", proc.stdout)
    assert rejects and int(rejects.group(1)) == len(parse_rejects(text)) > 0, proc.stdout


def _mutate(text: str, prefix: str, field: int, new) -> str:
    lines = text.splitlines(keepends=True)
    for i, line in enumerate(lines):
        if line.startswith(prefix):
            t = line.rstrip("\n").split(" ")
            t[field] = new(t[field]) if callable(new) else new
            lines[i] = " ".join(t) + "\n"
            return "".join(lines)
    raise AssertionError(f"no line starts with {prefix!r}")


@pytest.mark.parametrize("case, prefix, field, new, message", [
    ("byte", "V 0x220 WheelCommand rand_raw", 4, lambda d: d[:10] + f"{int(d[10:12], 16) ^ 0x04:02X}" + d[12:],
     "WheelCommand (0x220) [rand_raw]"),
    ("crc", "V 0x000 EStop max", 4, lambda d: f"{int(d[:2], 16) ^ 1:02X}" + d[2:], "crc: unpacked raw"),
    ("raw", "V 0x340 JointState_1 rand_phys", 9, lambda r: str(int(r) + 1), "position_rad: unpacked raw"),
    ("physical 2 ulp", "V 0x340 JointState_1 rand_phys", 10,
     lambda p: math.nextafter(math.nextafter(float.fromhex(p), math.inf), math.inf).hex(), "more than 1 ulp"),
    ("input", "V 0x220 WheelCommand rand_phys", 19, lambda p: (float.fromhex(p) + 0.006).hex(), "the value the Python codec encoded"),
    ("data id", "V 0x240 JointCommand_1 min", 5, "0x0B41", "in ammr_e2e_ids.h"),
    ("trace status", "E check", 4, lambda s: "REPEATED" if s != "REPEATED" else "OK", "trace spec"),
    ("trace counter", "E crc", 12, lambda s: str(int(s) + 1), "crc_errors"),
    ("truncated", "END", 1, lambda s: str(int(s) + 1), "END says"),
    ("reject named wrong", "R 0x220 WheelCommand", 5, "speed_rl_rad_s", "out of range: expected speed_rl_rad_s"),
    ("reject in range", "R 0x320 WheelSpeeds", 4, lambda d: "00" * 8, "nothing out of range"),
    ("reject raw", "R 0x240 JointCommand_1", 6, lambda r: str(int(r) - 1), "position_rad: unpacked raw"),
])
def test_c_side_fails_on_a_mismatch(case: str, prefix: str, field: int, new, message: str, golden_test_exe: Path,
                                    tmp_path: Path) -> None:
    bad = tmp_path / "golden_vectors.txt"
    bad.write_text(_mutate(committed_vectors(), prefix, field, new), encoding="utf-8")
    proc = run(golden_test_exe, bad)
    assert proc.returncode == 1, f"{case}: golden_test accepted a corrupted file:\n{proc.stdout}"
    assert "golden_test: FAIL" in proc.stderr and message in proc.stderr, proc.stderr


def test_c_side_accepts_1_ulp(golden_test_exe: Path, tmp_path: Path) -> None:
    """The stated tolerance: a physical value 1 ulp away passes (and is counted as such)."""
    bad = tmp_path / "golden_vectors.txt"
    bad.write_text(_mutate(committed_vectors(), "V 0x340 JointState_1 rand_phys", 10,
                           lambda p: math.nextafter(float.fromhex(p), math.inf).hex()), encoding="utf-8")
    proc = run(golden_test_exe, bad)
    assert proc.returncode == 0 and ", 1 within 1 ulp" in proc.stdout, proc.stdout + proc.stderr


def test_c_encode_rounds_every_half_step_like_the_host(gcc: str, tmp_path: Path) -> None:
    """The C ``*_encode`` of every scaled signal of every frame, on the sweep of
    tests/test_protocol_rounding.py (every decimal half step, or windows for the 32-bit
    signals), equals the rule the host's encoder follows there: half away from zero."""
    import numpy as np

    from ammr.tools.c_codegen import c_name
    from support_sweep import half_step_values, quotient, round_half_away, scaled_signals, sweep_plan

    spec = default_spec()
    plan = sweep_plan(spec)
    cases = [(f, s, np.array(half_step_values(s, full=plan[(f.name, s.name)])))
             for f in sorted(spec.frames.values(), key=lambda f: f.frame_id) for s in scaled_signals(f)]
    switch = "\n".join(f"        case {i}: r = (int64_t)ammr_{c_name(f.name)}_{c_name(s.name)}_encode(v); break;"
                       for i, (f, s, _) in enumerate(cases))
    src = tmp_path / "sweep.c"
    src.write_text(SWEEP_PROGRAM.replace("@CASES@", switch), encoding="utf-8")
    exe = tmp_path / "sweep"
    cmd = [gcc, *CFLAGS, "-O2", "-I", str(c_dir()), str(c_dir() / "ammr.c"), str(src), "-lm", "-o", str(exe)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    values = tmp_path / "values.bin"
    with values.open("wb") as fp:
        for i, (_, _, v) in enumerate(cases):
            fp.write(np.array([i, len(v)], dtype="<u4").tobytes() + v.astype("<f8").tobytes())
    raws = tmp_path / "raws.bin"
    proc = subprocess.run([str(exe), str(values), str(raws)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    got_all = np.fromfile(raws, dtype="<i8")
    at, ties = 0, 0
    for f, s, v in cases:
        got, at = got_all[at:at + len(v)], at + len(v)
        q = quotient(s, v)
        want = round_half_away(q)
        ties += int((np.abs(q - np.trunc(q)) == 0.5).sum())
        bad = np.nonzero(got != want)[0]
        assert not len(bad), (f"{f.name}.{s.name}: C encode differs from the host's rule on {len(bad)} of {len(v)} "
                              f"half steps; first {v[bad[0]]!r}: C raw {got[bad[0]]}, host {want[bad[0]]}")
    assert at == len(got_all) and ties > 100_000


SWEEP_PROGRAM = r"""
#include <stdint.h>
#include <stdio.h>
#include "ammr.h"

int main(int argc, char **argv)
{
    FILE *in, *out;
    uint32_t head[2], i;
    double v;
    int64_t r;

    if (argc != 3 || (in = fopen(argv[1], "rb")) == NULL || (out = fopen(argv[2], "wb")) == NULL) {
        return 2;
    }
    while (fread(head, sizeof(uint32_t), 2, in) == 2) {
        for (i = 0; i < head[1]; i++) {
            if (fread(&v, sizeof(v), 1, in) != 1) {
                return 3;
            }
            switch (head[0]) {
@CASES@
        default: return 4;
            }
            fwrite(&r, sizeof(r), 1, out);
        }
    }
    fclose(out);
    fclose(in);
    return 0;
}
"""


README_STUBS = """\
#include <stdint.h>
void can_send(uint32_t id, const uint8_t *data, uint8_t len);
uint32_t HAL_GetTick(void);
void set_wheel_targets(int16_t fl, int16_t fr, int16_t rr, int16_t rl);
void ramp_to_zero(void);
"""


def test_readme_examples_compile(gcc: str, tmp_path: Path) -> None:
    """The sender/receiver snippets in firmware_spec/c/README.md are real code."""
    readme = (c_dir() / "README.md").read_text(encoding="utf-8")
    blocks = re.findall(r"```c\n(.*?)```", readme, re.S)
    assert len(blocks) >= 2
    src = tmp_path / "readme_examples.c"
    src.write_text(README_STUBS + "\n".join(blocks), encoding="utf-8")
    cmd = [gcc, *CFLAGS, "-I", str(c_dir()), "-c", str(src), "-o", str(tmp_path / "readme_examples.o")]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, f"README examples do not compile:\n{proc.stderr}"
