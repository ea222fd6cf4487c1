"""Protocol codec throughput against cantools, on the same mixed frame stream, in the same run.

    python bench/protocol.py [--seconds 16] [--repeats 30] [--clock wall|cpu]

The stream is every periodic frame of the spec at its nominal rate (2197 frames/s of bus time;
16 s of traffic by default, so every E2E alive counter wraps cleanly and replays stay in
sequence), with random in-range values. Measured, each as the best of N passes over the stream
(interleaved in rounds):

- decode: ``Codec.decode(id, data, t_s)`` -> typed, scaled message with DLC, CRC-8, alive
  counter (E2E checker, receive timeout) and enum checks, vs cantools
  ``Database.decode_message(id, data)`` (scaling and choices on; it does no E2E check);
- encode: ``Codec.encode(msg)`` -> (id, bytes), range-checked, alive counter and CRC filled,
  vs cantools ``Database.encode_message(id, signals, strict=True)`` given a signal dict that
  already holds the ``crc`` and ``counter`` values (it computes neither).

cantools does less work than the codec in both directions (no E2E), so the ratios are
conservative. Targets (shared 2-core machine): decode >= 1.5 M frames/s and >= 3x cantools,
encode >= 1 M frames/s and >= 6x cantools strict.
"""

from __future__ import annotations

import argparse
import datetime
import sys
from collections import Counter
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _util import best_of, bus_traffic, machine, print_table, use_cpu_time  # noqa: E402

TARGETS = {"decode": (1.5e6, 3.0), "encode": (1.0e6, 6.0)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=16.0, help="seconds of bus traffic in the stream (default 16)")
    ap.add_argument("--repeats", type=int, default=30, help="passes per measurement; the best is kept (default 30)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--clock", choices=("wall", "cpu"), default="wall",
                    help="wall: perf_counter (default); cpu: this process's CPU time (ignores time descheduled)")
    args = ap.parse_args(argv)
    use_cpu_time(args.clock == "cpu")

    from ammr.protocol.codec import Codec

    tx = Codec()                       # the sender's view: makes the stream with continuous counters
    traffic = bus_traffic(tx, args.seconds, args.seed)
    frames, messages = traffic.frames, traffic.messages
    n = len(frames)
    db = tx.spec.db

    # The receiving endpoint; one pass first (INITIAL states) and a correctness check.
    rx = Codec()
    decoded = [rx.decode(i, d, t) for i, d, t in frames]
    assert decoded == messages, "decode(encode(m)) != m"
    enc = Codec()
    assert [enc.encode(m) for m in messages] == [(i, d) for i, d, _ in frames], "encode differs"
    ct_signals = [db.decode_message(i, d) for i, d, _ in frames]
    assert all(db.encode_message(i, s, strict=True) == d for (i, d, _), s in zip(frames, ct_signals))
    ct_jobs = list(zip([i for i, _, _ in frames], ct_signals))

    def loop_only():
        for i, d, t in frames:
            pass

    # Replays keep every alive counter in sequence only if each protected frame occurs a multiple
    # of the counter modulus times in the stream (16 s does); otherwise each pass starts afresh.
    per_id = Counter(i for i, _, _ in frames)
    continuous = all(per_id[f.frame_id] % tx.spec.e2e.counter_modulus == 0
                     for f in tx.spec.frames.values() if f.has_e2e and f.frame_id in per_id)
    fresh = (lambda: None) if continuous else rx.reset_e2e

    def ours_decode():
        fresh()
        decode = rx.decode
        for i, d, t in frames:
            decode(i, d, t)

    def ours_decoder():  # the hot-loop form: one decoder per ID, resolved once
        fresh()
        get = rx.decoder
        for i, d, t in frames:
            get(i)(d, t)

    def ct_decode():
        decode = db.decode_message
        for i, d, t in frames:
            decode(i, d)

    def ours_encode():
        encode = enc.encode
        for m in messages:
            encode(m)

    def ct_encode():
        encode = db.encode_message
        for i, s in ct_jobs:
            encode(i, s, strict=True)

    # Rounds interleave the measurements, so a busy spell of the machine hits all of them; each
    # figure is the best pass over all rounds. cantools passes are 3-10x longer: fewer per round.
    r = args.repeats
    rounds = 3
    per_round, slow = max(1, r // rounds), max(1, r // (2 * rounds))
    jobs = {"loop": (loop_only, per_round), "dec": (ours_decode, per_round), "dec2": (ours_decoder, per_round),
            "ct_dec": (ct_decode, slow), "enc": (ours_encode, per_round), "ct_enc": (ct_encode, slow)}
    best = {k: float("inf") for k in jobs}
    for _ in range(rounds):
        for k, (fn, n_rep) in jobs.items():
            best[k] = min(best[k], best_of(fn, n_rep))
    t_loop, t_dec, t_dec2, t_ct_dec, t_enc, t_ct_enc = (best[k] for k in ("loop", "dec", "dec2", "ct_dec", "enc", "ct_enc"))
    # The stream replays continuously: no E2E rejection may have happened during timing.
    bad = {name: (c.repeated, c.wrong_sequence, c.sync, c.crc_errors) for name, c in rx.checkers.items()
           if c.repeated or c.wrong_sequence or c.sync or c.crc_errors}
    assert not bad, f"E2E rejections during the benchmark: {bad}"

    def fps(t: float) -> float:
        return n / t

    def target(kind: str, t: float, t_base: float) -> str:
        rate, ratio = TARGETS[kind]
        ok = fps(t) >= rate and t_base / t >= ratio
        return f"{'met' if ok else 'MISSED'} (>= {rate / 1e6:g} M/s, >= {ratio:g}x)"

    n_e2e = sum(1 for i, _, _ in frames if tx.spec.by_id[i].has_e2e)
    print(f"protocol codec benchmark, {datetime.date.today().isoformat()}, {machine()}")
    print(f"stream: {n} frames = {args.seconds:g} s of bus traffic at nominal rates ({traffic.rate_hz:.0f} frames/s), "
          f"{len(tx.spec.by_id)} IDs, {n_e2e / n:.0%} E2E-protected")
    print(f"timing: {args.clock} clock, best of {rounds * per_round} passes ({rounds * slow} for cantools) "
          f"in {rounds} interleaved rounds")
    print()
    rows = [("measurement", "ns/frame", "frames/s", "vs cantools", "target")]
    rows.append(("decode  Codec.decode (typed, E2E checked)", f"{t_dec / n * 1e9:.0f}", f"{fps(t_dec) / 1e6:.2f} M",
                 f"{t_ct_dec / t_dec:.1f}x", target("decode", t_dec, t_ct_dec)))
    rows.append(("decode  Codec.decoder(id)(data, t_s)", f"{t_dec2 / n * 1e9:.0f}", f"{fps(t_dec2) / 1e6:.2f} M",
                 f"{t_ct_dec / t_dec2:.1f}x", ""))
    rows.append(("decode  cantools decode_message (no E2E)", f"{t_ct_dec / n * 1e9:.0f}",
                 f"{fps(t_ct_dec) / 1e6:.2f} M", "1.0x", "baseline"))
    rows.append(("encode  Codec.encode (range-checked, E2E filled)", f"{t_enc / n * 1e9:.0f}",
                 f"{fps(t_enc) / 1e6:.2f} M", f"{t_ct_enc / t_enc:.1f}x", target("encode", t_enc, t_ct_enc)))
    rows.append(("encode  cantools encode_message strict (no E2E)", f"{t_ct_enc / n * 1e9:.0f}",
                 f"{fps(t_ct_enc) / 1e6:.2f} M", "1.0x", "baseline"))
    rows.append(("(the bare for-loop over the stream, included above)", f"{t_loop / n * 1e9:.0f}", "", "", ""))
    print_table(rows)
    print()
    print("cantools does no E2E work (its encode is handed the crc and counter, its decode checks neither), "
          "so the ratios are conservative.")
    return 0


if __name__ == "__main__":
    sys.exit(main())
