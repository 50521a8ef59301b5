"""Fuzz campaign: >= 100 000 inputs into every decoder of both link sides.

Inputs are random bytes, valid frames with bit flips / truncation / extension,
well-formed frames whose signals take arbitrary raw values (in range, at the range ends
and beyond: these reach the code that acts on a decoded message), and structured
near-misses (slcan lines, socketcand commands). Prints, per target, how
many inputs were accepted and how many refused by reason, and the number of crashes
(any exception escaping a decoder), which must be 0.

Usage::

    python benchmarks/fuzz_campaign.py --inputs 120000 --seed 1 --out fuzz.json
"""

from __future__ import annotations

import argparse
import json
import logging
import random
import time
import traceback
from collections import Counter
from pathlib import Path

from firmware_sim.fuzzing import FuzzTargets, biased_raws, fuzz_id, fuzz_id_bytes, structured_frame
from guidectl.protocol.codec import get_codec
from guidectl.protocol.framing import encode_frame


def _valid_frames(rng: random.Random) -> list[bytes]:
    codec = get_codec()
    out = []
    for info in codec.messages:
        payload = bytes(rng.getrandbits(8) for _ in range(info.length))
        out.append(fuzz_id_bytes(info.frame_id) + payload)
    return out


def _mutate(rng: random.Random, data: bytes) -> bytes:
    b = bytearray(data)
    op = rng.randrange(5)
    if op == 0 and b:
        i = rng.randrange(len(b))
        b[i] ^= 1 << rng.randrange(8)
    elif op == 1 and b:
        del b[rng.randrange(len(b)) :]
    elif op == 2:
        b += bytes(rng.getrandbits(8) for _ in range(rng.randrange(1, 4)))
    elif op == 3:
        b = bytearray(rng.getrandbits(8) for _ in range(rng.randrange(0, 12)))
    return bytes(b)


def _input(rng: random.Random, target: str, valid: list[bytes]) -> bytes:
    if target in ("dbc_decode", "rig_node_frame", "link_frame"):
        if rng.random() < 0.5:
            frame_id = fuzz_id(rng.choice(valid))[0]
            return structured_frame(frame_id, biased_raws(frame_id, rng))
        return _mutate(rng, rng.choice(valid))
    if target == "serial_framing":
        f = rng.choice(valid)
        frame = encode_frame(rng.randrange(256), fuzz_id(f)[0], f[2:10])[:-1]
        return _mutate(rng, frame)
    if target == "slcan_line":
        c = rng.choice("tTrRxOCSsVvNFZQ\x07")
        body = "".join(rng.choice("0123456789ABCDEFabcdefXZ") for _ in range(rng.randrange(0, 22)))
        return _mutate(rng, (c + body).encode()) if rng.random() < 0.3 else (c + body).encode()
    cmd = rng.choice(["send", "open", "rawmode", "echo", "bogus", "frame", ""])
    args = " ".join(
        rng.choice(["100", "7EE", "12G", "3", "ff", "0", "rig", "AA", "1FFFFFFF"])
        for _ in range(rng.randrange(0, 6))
    )
    text = f"< {cmd} {args} >"
    return _mutate(rng, text.encode()) if rng.random() < 0.3 else text.encode()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--inputs", type=int, default=120_000, help="total inputs")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", default="fuzz_campaign.json")
    args = ap.parse_args()
    logging.disable(logging.WARNING)
    rng = random.Random(args.seed)
    targets = FuzzTargets()
    valid = _valid_frames(rng)
    names = list(targets.targets)
    per_target = {n: Counter() for n in names}
    crashes: list[dict[str, str]] = []
    t0 = time.perf_counter()
    try:
        for k in range(args.inputs):
            name = names[k % len(names)]
            data = _input(rng, name, valid)
            try:
                per_target[name][targets.targets[name](data)] += 1
            except Exception as exc:  # a crash: the campaign's finding
                per_target[name]["CRASH"] += 1
                if len(crashes) < 20:
                    crashes.append(
                        {
                            "target": name,
                            "input": data.hex(),
                            "error": repr(exc),
                            "traceback": traceback.format_exc(),
                        }
                    )
    finally:
        targets.close()
    wall = time.perf_counter() - t0
    total_crashes = sum(c["CRASH"] for c in per_target.values())
    result = {
        "inputs": args.inputs,
        "seed": args.seed,
        "wall_s": wall,
        "crashes": total_crashes,
        "targets": {n: dict(c.most_common()) for n, c in per_target.items()},
        "crash_samples": crashes,
    }
    Path(args.out).write_text(json.dumps(result, indent=2))
    print(f"{args.inputs} inputs in {wall:.1f} s, crashes: {total_crashes}")
    for n, c in per_target.items():
        acc = c.get("accepted", 0)
        refused = {k: v for k, v in c.most_common() if k != "accepted"}
        print(f"  {n:16s} {sum(c.values()):6d} inputs, accepted {acc:6d}, refused {refused}")
    print(f"wrote {args.out}")
    raise SystemExit(1 if total_crashes else 0)


if __name__ == "__main__":
    main()
