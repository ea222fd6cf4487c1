"""Fuzz: thousands of seeded mutations of the shipped DBC, behaviour.toml and robot.toml through
``load_spec``: each loads, or raises one :class:`~ammr.errors.SpecError`; nothing else escapes.

Mutations are byte- and token-level, one to three per file: a byte replaced (high bytes like
cp1252's 0xB0 included), a line deleted, duplicated or swapped, a number replaced by an edge
value (0, -1, 1e400, 2**64, nan, inf, ...), a name replaced by another name of the file or a
made-up one (renamed signals, keys, frames), a quoted string given a cp1252 byte, the file cut
short. Most mutations keep the syntax, so they reach the joins and checks behind the parser, not
only the parser. The shipped files that a trial does not mutate are parsed once (a DBC parse
is most of a trial's time); each trial is reproducible from its seed (printed on failure).
"""

from __future__ import annotations

import random
import re
import traceback
from collections import Counter
from pathlib import Path

import pytest

from ammr.errors import SpecError
from ammr.firmware_spec import load_spec, resource_path
from ammr.firmware_spec import spec as spec_module

FILES = {"dbc": "ammr.dbc", "behaviour": "behaviour.toml", "robot": "robot.toml"}
TRIALS = {"dbc": 150, "behaviour": 700, "robot": 1150}
SOURCES = ("<embedded ammr.dbc>", "<embedded behaviour.toml>", "<embedded robot.toml>")
EDGE_NUMBERS = [b"0", b"-1", b"1", b"-0", b"0.5", b"1e400", b"-1e400", b"1e-400", b"18446744073709551616",
                b"-9223372036854775809", b"2147483648", b"nan", b"inf", b"-inf", b"0x10", b"1_0", b"07", b"",
                b"255", b"256", b"65535", b"4096", b"15", b"16", b"3.3", b"true", b'"1"', b"[]", b"{}", b"1" + b"0" * 400]
NUMBER = re.compile(rb"(?<![\w.])-?\d+(?:\.\d+)?(?:e-?\d+)?(?![\w.])")
NAME = re.compile(rb"[A-Za-z_][A-Za-z0-9_]*")
QUOTED = re.compile(rb'"[^"\n]*"')


def mutate(data: bytes, rng: random.Random) -> tuple[bytes, list[str]]:
    """``data`` with 1-3 random mutations; returns the new bytes and what was done."""
    done = []
    for _ in range(rng.choice((1, 1, 2, 3))):
        op = rng.choice(("byte", "line_del", "line_dup", "line_swap", "number", "number", "number", "name", "name",
                         "name", "quoted", "truncate", "insert"))
        lines = data.split(b"\n")
        if op == "byte" and data:
            i = rng.randrange(len(data))
            b = rng.choice((rng.randrange(256), 0xB0, 0xE9, 0x00, ord('"'), ord("["), ord("|"), ord("@"), ord("\n")))
            data = data[:i] + bytes([b]) + data[i + 1:]
            done.append(f"byte {i} -> 0x{b:02X}")
        elif op == "line_del" and len(lines) > 1:
            i = rng.randrange(len(lines))
            done.append(f"delete line {i + 1}: {lines[i][:60]!r}")
            data = b"\n".join(lines[:i] + lines[i + 1:])
        elif op == "line_dup":
            i = rng.randrange(len(lines))
            done.append(f"duplicate line {i + 1}")
            data = b"\n".join(lines[:i + 1] + lines[i:])
        elif op == "line_swap" and len(lines) > 1:
            i, j = rng.randrange(len(lines)), rng.randrange(len(lines))
            lines[i], lines[j] = lines[j], lines[i]
            done.append(f"swap lines {i + 1} and {j + 1}")
            data = b"\n".join(lines)
        elif op == "number":
            ms = list(NUMBER.finditer(data))
            if ms:
                m = rng.choice(ms)
                new = rng.choice(EDGE_NUMBERS)
                done.append(f"number {m.group()!r} at {m.start()} -> {new!r}")
                data = data[:m.start()] + new + data[m.end():]
        elif op == "name":
            ms = list(NAME.finditer(data))
            if ms:
                m = rng.choice(ms)
                new = rng.choice(ms).group() if rng.random() < 0.6 else m.group()[:-1] + rng.choice((b"x", b"_2", b""))
                done.append(f"name {m.group()!r} at {m.start()} -> {new!r}")
                data = data[:m.start()] + new + data[m.end():]
        elif op == "quoted":
            ms = list(QUOTED.finditer(data))
            if ms:
                m = rng.choice(ms)
                done.append(f"quoted {m.group()[:30]!r} at {m.start()} gets 0xB0")
                data = data[:m.end() - 1] + b"\xb0C" + data[m.end() - 1:]
        elif op == "truncate" and data:
            i = rng.randrange(len(data))
            done.append(f"truncate at {i}")
            data = data[:i]
        elif op == "insert":
            i = rng.randrange(len(lines))
            new = rng.choice((b"[frames.Extra]", b"x = 1", b"[nodes.ghost]\nid = 9", b"BO_ 2047 Ghost: 8 Host",
                              b' SG_ ghost : 0|8@1+ (1,0) [0|255] "" Host', b"schema = 1", b"[[arm.dh]]",
                              b'VAL_ 1120 dose_range 9 "nine" ;'))
            done.append(f"insert {new!r} before line {i + 1}")
            data = b"\n".join(lines[:i] + [new] + lines[i:])
    return data, done


@pytest.fixture(scope="module")
def shipped_db():
    return spec_module._load_dbc(None)


def test_no_mutated_spec_file_escapes_as_anything_but_spec_error(tmp_path: Path, shipped_db, monkeypatch) -> None:
    import ammr.firmware_spec as fs

    originals = {kind: resource_path(name).read_bytes() for kind, name in FILES.items()}
    real_load_dbc, real_load_toml = spec_module._load_dbc, fs.load_toml
    shipped_toml = {name: real_load_toml(None, name) for name in ("behaviour.toml", "robot.toml")}

    def load_dbc(path):  # the shipped files parsed once; a mutated one (a path) read for real
        return shipped_db if path is None else real_load_dbc(path)

    def load_toml(path, default):  # (the loaders only read the parsed tables)
        return shipped_toml[default] if path is None else real_load_toml(path, default)

    monkeypatch.setattr(spec_module, "_load_dbc", load_dbc)
    monkeypatch.setattr(fs, "load_toml", load_toml)
    outcomes: Counter[str] = Counter()
    escaped = []
    for kind, n in TRIALS.items():
        for trial in range(n):
            seed = f"spec-fuzz:{kind}:{trial}"
            rng = random.Random(seed)
            data, done = mutate(originals[kind], rng)
            path = tmp_path / f"{kind}-{trial}{Path(FILES[kind]).suffix}"
            path.write_bytes(data)
            args = {"dbc": None, "behaviour": None, "robot": None, kind: path}
            try:
                load_spec(args["dbc"], args["behaviour"], args["robot"])
            except SpecError as exc:
                outcomes[f"{kind} SpecError"] += 1
                outcomes[f"{kind} names the file"] += str(path) in str(exc)
                # Every problem names the file to change (the mutated one, or a shipped one it
                # no longer agrees with), and the place in it.
                unnamed = [p for p in exc.problems if not any(s in p for s in (str(path), *SOURCES))]
                if unnamed or "Traceback" in str(exc):
                    escaped.append(f"{seed} ({'; '.join(done)}): a problem names no file: {unnamed[:2]}")
            except Exception as exc:  # noqa: BLE001 - what this test is looking for
                escaped.append(f"{seed} ({'; '.join(done)}): {type(exc).__name__}: {exc}\n"
                               + "".join(traceback.format_exception(exc)[-3:]))
            else:
                outcomes[f"{kind} loads"] += 1
            path.unlink()
    assert not escaped, f"{len(escaped)} mutated files escaped as something else than one clear SpecError:\n" + \
        "\n".join(escaped[:5])
    # The fuzz reached both outcomes for every file, and most rejections name the mutated file
    # itself (the others: a shipped file it no longer agrees with, e.g. a frame renamed in the DBC
    # that behaviour.toml still names).
    for kind in FILES:
        assert outcomes[f"{kind} loads"] > TRIALS[kind] // 20, outcomes
        assert outcomes[f"{kind} SpecError"] > TRIALS[kind] // 4, outcomes
        assert outcomes[f"{kind} names the file"] > outcomes[f"{kind} SpecError"] * 3 // 4, outcomes
