"""The navigation benchmark's full matrix (figures, no assertions).

Planners {paper, guard} x detectors {model, oracle} x link timings {raw, jpeg},
every family, --runs seeds each; then each planner with the oracle's box edges
jittered by 3 px and with 20 % of obstacles missed (RAW timing). Every planner
flies the same scenarios and seeds in each condition. Prints a Markdown table
per condition (the planners side by side, their completion times compared
over the flights both complete), then one row per configuration and one
comparison per condition, the total wall time and the machine; writes
<out>/<condition>/results.json and table.md, <out>/matrix.md (all the tables)
and <out>/matrix.json (machine, wall times, configs).

Run: .venv/bin/python benchmarks/bench_navigation.py [--runs 20] [--jobs 2]
         [--planners paper,guard] [--detectors model,oracle] [--formats raw,jpeg]
         [--quick] [--out runs/bench_matrix]
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
from machine import describe

from ocu.cpx import FrameFormat
from ocu.sim import bench
from ocu.sim.oracle import PERFECT, OracleErrors

#: The oracle's faults flown on top of the clean matrix (RAW timing), as the docs report them.
FAULTS = {
    "jitter3": OracleErrors(box_noise_px=3.0),
    "miss20": OracleErrors(miss_rate=0.2),
}
QUICK_RUNS = 2


@dataclass(frozen=True)
class Condition:
    """What the flights of one table see, the planner aside."""

    slug: str  # its folder under --out
    detector: str
    fmt: FrameFormat
    oracle: OracleErrors = PERFECT

    def config(self, planner: str) -> bench.BenchConfig:
        return bench.BenchConfig(
            detector=self.detector, oracle=self.oracle, fmt=self.fmt, planner=planner
        )

    @property
    def name(self) -> str:
        """In words, e.g. 'oracle RAW, jitter 3 px' (BenchConfig.condition)."""
        return self.config("paper").condition()


@dataclass
class Result:
    condition: Condition
    records: list[bench.FlightRecord] = field(default_factory=list)
    wall_s: dict[str, float] = field(default_factory=dict)  # per planner


def conditions(detectors: list[str], formats: list[str]) -> list[Condition]:
    """The clean matrix, then the oracle's faults (when the oracle is flown)."""
    out = [Condition(f"{d}-{f}", d, FrameFormat[f.upper()]) for d in detectors for f in formats]
    if "oracle" in detectors:
        out += [
            Condition(f"oracle-raw-{k}", "oracle", FrameFormat.RAW, e) for k, e in FAULTS.items()
        ]
    return out


def _names(text: str, known: tuple[str, ...], what: str) -> list[str]:
    names = list(dict.fromkeys(n.strip() for n in text.split(",") if n.strip()))
    bad = [n for n in names if n not in known]
    if bad or not names:
        raise argparse.ArgumentTypeError(f"{text!r}: {what} are a comma list of {', '.join(known)}")
    return names


def get_args_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=20, help="seeds per family (20)")
    p.add_argument("--seed", type=int, default=0, help="first seed (0)")
    p.add_argument("--jobs", type=int, default=2, help="worker processes (2)")
    p.add_argument(
        "--planners",
        type=lambda t: _names(t, bench.PLANNERS, "planners"),
        default=list(bench.PLANNERS),
        help="comma list (paper,guard)",
    )
    p.add_argument(
        "--detectors",
        type=lambda t: _names(t, ("model", "oracle"), "detectors"),
        default=["model", "oracle"],
        help="comma list (model,oracle); the faults are flown with the oracle",
    )
    p.add_argument(
        "--formats",
        type=lambda t: _names(t, ("raw", "jpeg"), "formats"),
        default=["raw", "jpeg"],
        help="comma list (raw,jpeg)",
    )
    p.add_argument(
        "--family", action="append", choices=list(bench.FAMILIES), help="(repeatable; all)"
    )
    p.add_argument(
        "--quick", action="store_true", help=f"a smoke run: {QUICK_RUNS} seeds per family"
    )
    p.add_argument("--plots", action="store_true", help="also each condition's plots")
    p.add_argument("--out", type=Path, default=Path("runs/bench_matrix"), help="results folder")
    return p


def main(args: argparse.Namespace) -> None:
    cv2.setNumThreads(1)  # the workers share the cores; one rendering thread each
    runs = QUICK_RUNS if args.quick else args.runs
    families = args.family or list(bench.FAMILIES)
    jobs = bench.family_jobs(families, runs, args.seed)
    machine = describe()
    print(f"machine: {machine}")
    print(
        f"{len(families)} families x {runs} seeds from {args.seed}, planners "
        f"{', '.join(args.planners)}, {args.jobs} processes\n"
    )
    t0 = time.perf_counter()
    results: list[Result] = []
    tables: list[str] = []
    for cond in conditions(args.detectors, args.formats):
        result = Result(cond)
        for planner in args.planners:
            cfg = cond.config(planner)
            t = time.perf_counter()
            result.records += bench.run_bench(jobs, cfg, args.jobs)
            result.wall_s[planner] = round(time.perf_counter() - t, 1)
            print(
                f"  {planner}, {cfg.condition()}: {len(jobs)} flights in {result.wall_s[planner]} s"
            )
        table = bench.format_table(
            result.records,
            f"## {cond.name}: {len(jobs)} flights per planner, {runs} seeds per family",
        )
        table += "\n\n" + bench.format_by_passage(result.records)
        print(f"\n{table}\n")
        tables.append(table)
        folder = args.out / cond.slug
        header = {
            "configs": [cond.config(p).header() for p in args.planners],
            "families": families,
            "runs": runs,
            "seed0": args.seed,
            "wall_s": result.wall_s,
            "machine": machine,
        }
        bench.save(result.records, folder, header)
        (folder / "table.md").write_text(table + "\n")
        if args.plots:
            bench.plot(result.records, jobs, folder)
        results.append(result)
    wall = time.perf_counter() - t0

    rows = [
        (f"{p}, {r.condition.name}", [x for x in r.records if x.planner == p])
        for r in results
        for p in args.planners
    ]
    overall = [
        f"## Overall: {sum(len(r.records) for r in results)} flights",
        "",
        bench.format_summary(rows),
    ]
    if {"paper", "guard"} <= set(args.planners):
        by_condition = [(r.condition.name, r.records) for r in results]
        overall += ["", bench.format_comparison(by_condition, label="condition")]
    overall += ["", f"Total wall time {wall:.0f} s, {args.jobs} processes; machine: {machine}"]
    text = "\n".join(overall)
    print(text)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "matrix.md").write_text("\n\n".join([*tables, text]) + "\n")
    summary: dict[str, Any] = {
        "machine": machine,
        "jobs": args.jobs,
        "runs": runs,
        "seed0": args.seed,
        "families": families,
        "planners": args.planners,
        "wall_s": round(wall, 1),
        "conditions": [
            {"slug": r.condition.slug, "name": r.condition.name, "wall_s": r.wall_s}
            for r in results
        ],
    }
    (args.out / "matrix.json").write_text(json.dumps(summary, indent=1))
    print(f"results under {args.out}")


if __name__ == "__main__":
    main(get_args_parser().parse_args())
