"""The paper's flight experiment (Sec. IV-C), reproduced in lockstep.

A = (0, 0), B = (4, 0), the obstacle 2 m from A blocking the straight path;
classes short and large; k_vel in {0.5, 0.7, 1, 1.5, 2}; N runs each. A run
succeeds when the drone lands within 0.10 m of B without touching the
obstacle. Completion time and path length are averaged over the successful
runs, as the paper reports them for completed runs.
"""

from __future__ import annotations

import json
import math
import statistics
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path

from ocu.cpx import FrameFormat
from ocu.detector import Detector
from ocu.protocol import ObstacleClass
from ocu.sim.lockstep import Outcome, RunConfig, run_lockstep
from ocu.sim.world import paper_scenario

K_VALUES = (0.5, 0.7, 1.0, 1.5, 2.0)
CLASSES = (ObstacleClass.SHORT, ObstacleClass.LARGE)

#: The paper's results (spec/sim.md): completed runs, per k_vel and class.
PAPER_TIME_MS = {
    ObstacleClass.SHORT: {0.5: 7138, 0.7: 8050, 1.0: 7163, 1.5: 6897, 2.0: 7063},
    ObstacleClass.LARGE: {0.5: 9129, 0.7: 8495, 1.0: 8934, 1.5: 6939, 2.0: 6983},
}
PAPER_PATH_M = {
    ObstacleClass.SHORT: {0.5: 4.34, 0.7: 4.67, 1.0: 4.42, 1.5: 4.37, 2.0: 4.40},
    ObstacleClass.LARGE: {0.5: 4.83, 0.7: 4.53, 1.0: 4.68, 1.5: 4.69, 2.0: 4.73},
}
PAPER_SUCCESS = {ObstacleClass.SHORT: 0.76, ObstacleClass.LARGE: 0.64}
PAPER_BEST_K = (1.5, 0.80)  # k_vel with the best overall success, and that rate


@dataclass(frozen=True)
class RunRecord:
    cls: str
    k_vel: float
    seed: int
    success: bool
    collided: bool
    reached: bool
    landed: bool
    completion_ms: int
    path_m: float
    final_error_m: float
    min_clearance_m: float
    truth_path: list[tuple[float, float]]


@dataclass(frozen=True)
class Cell:
    """One (class, k_vel) cell of the table."""

    cls: ObstacleClass
    k_vel: float
    runs: int
    successes: int
    collisions: int
    time_ms: float | None  # mean over successful runs
    path_m: float | None

    @property
    def success_rate(self) -> float:
        return self.successes / self.runs if self.runs else 0.0


def run_experiment(
    runs: int = 5,
    k_values: Sequence[float] = K_VALUES,
    classes: Sequence[ObstacleClass] = CLASSES,
    fmt: FrameFormat = FrameFormat.RAW,
    detector: Detector | None = None,
    base: RunConfig | None = None,
    seed0: int = 0,
    on_run: Callable[[RunRecord], None] | None = None,
) -> list[RunRecord]:
    """Every (class, k_vel, run) flight; seeds are seed0 + run index, the same
    for every cell, so cells differ only in what the sweep changes."""
    records = []
    for cls in classes:
        scenario = paper_scenario(cls)
        for k in k_values:
            for i in range(runs):
                seed = seed0 + i
                cfg = (
                    replace(base, scenario=scenario, k_vel=k, seed=seed, fmt=fmt)
                    if base
                    else RunConfig(scenario=scenario, k_vel=k, seed=seed, fmt=fmt)
                )
                out: Outcome = run_lockstep(cfg, detector)
                rec = RunRecord(
                    cls=cls.name.lower(),
                    k_vel=k,
                    seed=seed,
                    success=out.success,
                    collided=out.collided,
                    reached=out.reached,
                    landed=out.landed,
                    completion_ms=out.completion_ms,
                    path_m=out.path_m,
                    final_error_m=out.final_error_m,
                    min_clearance_m=out.min_clearance_m,
                    truth_path=out.truth_path[::5],
                )
                records.append(rec)
                if on_run:
                    on_run(rec)
    return records


def summarize(records: Sequence[RunRecord]) -> list[Cell]:
    cells = []
    keys = sorted({(r.cls, r.k_vel) for r in records}, key=lambda kv: (kv[0] != "short", kv[1]))
    for cls_name, k in keys:
        rs = [r for r in records if r.cls == cls_name and r.k_vel == k]
        ok = [r for r in rs if r.success]
        cells.append(
            Cell(
                cls=ObstacleClass[cls_name.upper()],
                k_vel=k,
                runs=len(rs),
                successes=len(ok),
                collisions=sum(r.collided for r in rs),
                time_ms=statistics.mean(r.completion_ms for r in ok) if ok else None,
                path_m=statistics.mean(r.path_m for r in ok) if ok else None,
            )
        )
    return cells


def _fmt(value: float | None, spec: str) -> str:
    return (
        "-"
        if value is None or (isinstance(value, float) and math.isnan(value))
        else format(value, spec)
    )


def format_table(cells: Sequence[Cell], title: str = "") -> str:
    """A Markdown table of ours beside the paper's, per k_vel, then per class."""
    by = {(c.cls, c.k_vel): c for c in cells}
    ks = sorted({c.k_vel for c in cells})
    lines = []
    if title:
        lines += [title, ""]
    lines += [
        "| k_vel | success short | success large | time short ms (paper) "
        "| time large ms (paper) | path short m (paper) | path large m (paper) |",
        "|---|---|---|---|---|---|---|",
    ]
    for k in ks:
        row = [f"{k:g}"]
        for cls in CLASSES:
            c = by.get((cls, k))
            row.append(f"{c.successes}/{c.runs}" if c else "-")
        for cls in CLASSES:
            c = by.get((cls, k))
            row.append(f"{_fmt(c.time_ms if c else None, '.0f')} ({PAPER_TIME_MS[cls][k]})")
        for cls in CLASSES:
            c = by.get((cls, k))
            row.append(f"{_fmt(c.path_m if c else None, '.2f')} ({PAPER_PATH_M[cls][k]:.2f})")
        lines.append("| " + " | ".join(row) + " |")
    lines += ["", "| class | success (paper) | collisions | runs |", "|---|---|---|---|"]
    for cls in CLASSES:
        cs = [c for c in cells if c.cls == cls]
        if not cs:
            continue
        runs = sum(c.runs for c in cs)
        ok = sum(c.successes for c in cs)
        lines.append(
            f"| {cls.name.lower()} | {100 * ok / runs:.0f} % ({100 * PAPER_SUCCESS[cls]:.0f} %) "
            f"| {sum(c.collisions for c in cs)} | {runs} |"
        )
    best = max(ks, key=lambda k: sum(by[(cls, k)].successes for cls in CLASSES if (cls, k) in by))
    n = sum(by[(cls, best)].runs for cls in CLASSES if (cls, best) in by)
    s = sum(by[(cls, best)].successes for cls in CLASSES if (cls, best) in by)
    lines.append("")
    lines.append(
        f"Best k_vel: {best:g} with {100 * s / n:.0f} % success "
        f"(paper: {PAPER_BEST_K[0]:g} with {100 * PAPER_BEST_K[1]:.0f} %)."
    )
    return "\n".join(lines)


def save(records: Sequence[RunRecord], folder: Path) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "runs.json"
    path.write_text(json.dumps([asdict(r) for r in records], indent=1))
    return path


def plot_paths(records: Sequence[RunRecord], folder: Path) -> list[Path]:
    """Top views of every run's true path, one figure per class (paper Fig. 7)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Polygon

    from ocu.sim.report import footprint_corners

    out = []
    ks = sorted({r.k_vel for r in records})
    colours = dict(
        zip(ks, plt.cm.viridis([i / max(len(ks) - 1, 1) for i in range(len(ks))]), strict=True)
    )
    for cls_name in sorted({r.cls for r in records}):
        scenario = paper_scenario(ObstacleClass[cls_name.upper()])
        fig, ax = plt.subplots(figsize=(8, 4))
        for fp in scenario.footprints():
            ax.add_patch(Polygon(footprint_corners(fp), color="tab:brown", alpha=0.6))
        for k in ks:
            first = True
            for r in (r for r in records if r.cls == cls_name and r.k_vel == k):
                xs, ys = zip(*r.truth_path, strict=True) if r.truth_path else ((), ())
                ax.plot(
                    xs,
                    ys,
                    color=colours[k],
                    lw=1.0,
                    ls="-" if r.success else ":",
                    label=f"k_vel {k:g}" if first else None,
                )
                first = False
        ax.plot([0], [0], "ko")
        bx, by = scenario.waypoints[-1]
        ax.plot([bx], [by], "g*", ms=12)
        ax.set_aspect("equal")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_title(f"Paper experiment, '{cls_name}' obstacle: true paths (dotted: failed)")
        ax.legend(fontsize=7, loc="upper left")
        ax.grid(alpha=0.3)
        fig.tight_layout()
        path = folder / f"paths_{cls_name}.png"
        fig.savefig(path, dpi=120)
        plt.close(fig)
        out.append(path)
    return out
