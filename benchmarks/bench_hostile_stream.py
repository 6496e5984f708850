"""Valid frames delivered, lost, corrupt and duplicated on a hostile CPX stream.

For each seed and each ``confirm_frames`` setting, the stream of ``tests/hostile.py``
goes (a) straight into a parser in random reads and (b) over loopback TCP to a real
DeckClient. Prints a table (markdown) and totals; asserts nothing.

    python -m benchmarks.bench_hostile_stream [--seeds 20] [--frames 60] [--no-tcp]
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import time
from collections import Counter

from tests.hostile import Score, feed_parser, hostile_stream, over_tcp, score


def get_args_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=20, help="seeds 0..N-1")
    p.add_argument("--frames", type=int, default=60, help="valid frames per stream")
    p.add_argument("--no-tcp", action="store_true", help="parser only, no sockets")
    return p


def _row(seed: int, confirm: bool, path: str, s: Score, suspect: int) -> str:
    return (
        f"| {seed} | {confirm} | {path} | {s.sent} | {s.delivered} | {s.lost} | "
        f"{s.corrupt} | {s.duplicate} | {suspect} |"
    )


def main(args: argparse.Namespace) -> None:
    logging.getLogger("ocu.deck").setLevel(logging.ERROR)  # damage warnings are expected
    print(
        "| seed | confirm_frames | path | valid sent | delivered | lost | corrupt | "
        "duplicate | frames_suspect |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    totals: dict[tuple[bool, str], Counter[str]] = {}
    hazards: Counter[str] = Counter()
    cut_last = 0
    t0 = time.perf_counter()
    for seed in range(args.seeds):
        stream = hostile_stream(seed, args.frames)
        hazards += stream.hazards
        cut_last += stream.cut_in_last_chunk
        for confirm in (True, False):
            runs = [("parser", feed_parser(stream, confirm_frames=confirm, seed=seed))]
            if not args.no_tcp:
                tcp = asyncio.run(over_tcp(stream, confirm_frames=confirm, seed=seed))
                runs.append(("tcp", tcp))
            for path, (frames, stats) in runs:
                s = score(stream, frames)
                print(_row(seed, confirm, path, s, stats.frames_suspect))
                t = totals.setdefault((confirm, path), Counter())
                t.update(
                    sent=s.sent,
                    delivered=s.delivered,
                    lost=s.lost,
                    corrupt=s.corrupt,
                    duplicate=s.duplicate,
                    suspect=stats.frames_suspect,
                )
    elapsed = time.perf_counter() - t0
    print()
    print(
        "| confirm_frames | path | valid sent | delivered | lost | corrupt | duplicate | suspect |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for (confirm, path), t in totals.items():
        print(
            f"| {confirm} | {path} | {t['sent']} | {t['delivered']} | {t['lost']} "
            f"({100 * t['lost'] / max(1, t['sent']):.1f} %) | {t['corrupt']} | "
            f"{t['duplicate']} | {t['suspect']} |"
        )
    print()
    print(f"damage injected over {args.seeds} seeds: {dict(sorted(hazards.items()))}")
    print(f"truncated frames cut inside their last chunk: {cut_last}")
    print(f"{elapsed:.1f} s")


if __name__ == "__main__":
    main(get_args_parser().parse_args())
