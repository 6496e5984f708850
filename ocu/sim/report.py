"""Plots of a simulated flight: where people would rather look than read."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any


def footprint_corners(fp: Any) -> list[tuple[float, float]]:
    """The four corners of an oriented rectangle (cx, cy, sx, sy, yaw_deg)."""
    c, s = math.cos(math.radians(fp.yaw_deg)), math.sin(math.radians(fp.yaw_deg))
    out = []
    for ux, uy in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
        dx, dy = ux * fp.sx / 2, uy * fp.sy / 2
        out.append((fp.cx + c * dx - s * dy, fp.cy + s * dx + c * dy))
    return out


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_topview(
    scenario: Any,
    truth: Sequence[tuple[float, float]],
    estimate: Sequence[tuple[float, float]],
    out: Path,
    title: str = "Simulated flight, top view",
    collision: tuple[float, float] | None = None,
) -> Path:
    """True and estimated paths with the obstacles and waypoints (paper Fig. 7)."""
    plt = _pyplot()
    from matplotlib.patches import Polygon

    fig, ax = plt.subplots(figsize=(8, 4.2))
    for i, fp in enumerate(scenario.footprints()):
        ax.add_patch(
            Polygon(
                footprint_corners(fp),
                color="tab:brown",
                alpha=0.6,
                label="obstacle" if i == 0 else None,
            )
        )
    if truth:
        ax.plot(*zip(*truth, strict=True), color="tab:blue", lw=1.8, label="true path")
    if estimate:
        ax.plot(
            *zip(*estimate, strict=True),
            color="tab:orange",
            lw=1.2,
            ls="--",
            label="onboard estimate",
        )
    sx, sy = scenario.start[:2]
    ax.plot([sx], [sy], "ko", label="A")
    wx, wy = zip(*scenario.waypoints, strict=True)
    ax.plot(wx, wy, "g*", ms=12, label="waypoints")
    if collision:
        ax.plot([collision[0]], [collision[1]], "rx", ms=12, mew=2, label="collision")
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    # Beside the axes: inside, "best" still covers a waypoint or a path end.
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
    # Equal axes in a fixed figure leave bands of white above and below a long,
    # narrow flight: fit the figure's height to the data's aspect instead.
    x0, x1 = ax.get_xlim()
    y0, y1 = ax.get_ylim()
    aspect = (y1 - y0) / max(x1 - x0, 1e-9)
    fig.set_size_inches(8, min(8.0, max(2.6, 6.0 * aspect + 1.3)))
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out


def plot_latency(frames: Sequence[dict[str, Any]], out: Path) -> Path:
    """Per-frame latency breakdown on the OCU: confirm wait, decode, queue,
    inference, send; and the capture-to-send delay where the capture is known."""
    plt = _pyplot()
    done = [f for f in frames if f.get("sent") is not None]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 3.8))
    if done:
        t0 = done[0]["arrival"]
        x = [f["arrival"] - t0 for f in done]

        def span(a: str, b: str) -> list[float]:
            return [
                1000 * ((f[b] or 0) - (f[a] or 0)) if f.get(a) is not None else 0.0 for f in done
            ]

        parts = [
            ("end confirmed", span("arrival", "delivered")),
            ("decode", span("delivered", "decoded")),
            ("inference", span("infer_start", "infer_done")),
            ("send", span("infer_done", "sent")),
        ]
        bottom = [0.0] * len(done)
        for name, values in parts:
            ax1.bar(x, values, bottom=bottom, width=0.08, label=name)
            bottom = [b + v for b, v in zip(bottom, values, strict=True)]
        ax1.set_xlabel("time (s)")
        ax1.set_ylabel("ms")
        ax1.set_title("OCU time per frame (arrival to send)")
        ax1.legend(fontsize=8)
        capture = [1000 * (f["sent"] - f["capture"]) for f in done if f.get("capture") is not None]
        if capture:
            ax2.hist(capture, bins=30, color="tab:purple")
            ax2.set_xlabel("capture to DETECTION sent (ms)")
            ax2.set_title(f"end-to-end, median {sorted(capture)[len(capture) // 2]:.0f} ms")
        else:
            ax2.text(0.5, 0.5, "capture times unknown", ha="center", transform=ax2.transAxes)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out


#: supervisor.info bits (the firmware's supervisor.c), for the firmware plot.
SUPERVISOR_BITS = (
    "can arm",
    "armed",
    "auto-arm",
    "can fly",
    "flying",
    "tumbled",
    "locked",
    "crashed",
)


def plot_firmware_log(csv_path: Path, out: Path) -> Path:
    """The real firmware's log variables of a firmware-in-the-loop flight
    (ocu.sim.fil.fwlog): thrust and estimated height over time, and the
    supervisor's state bits as lanes."""
    import csv

    plt = _pyplot()
    with csv_path.open() as f:
        rows = list(csv.DictReader(f))

    def column(name: str) -> list[float]:
        return [float(r[name]) if r.get(name) not in (None, "") else float("nan") for r in rows]

    t = column("t_s")
    fig, (ax1, ax3) = plt.subplots(
        2, 1, figsize=(9, 5.2), sharex=True, gridspec_kw={"height_ratios": [2, 1]}
    )
    ax1.plot(t, column("stabilizer.thrust"), color="tab:red", lw=1)
    ax1.set_ylabel("stabilizer.thrust", color="tab:red")
    ax2 = ax1.twinx()
    ax2.plot(t, column("stateEstimate.z"), color="tab:blue", lw=1)
    ax2.set_ylabel("stateEstimate.z (m)", color="tab:blue")
    ax1.set_title("the real firmware's log variables (firmware in the loop)")
    info = [int(v) if v == v else 0 for v in column("supervisor.info")]
    for bit in range(len(SUPERVISOR_BITS)):
        on = [bit if (i >> bit) & 1 else float("nan") for i in info]
        ax3.plot(t, on, lw=4, solid_capstyle="butt")
    ax3.set_yticks(range(len(SUPERVISOR_BITS)), SUPERVISOR_BITS, fontsize=7)
    ax3.set_ylim(-0.5, len(SUPERVISOR_BITS) - 0.5)
    ax3.set_xlabel("time (s)")
    ax3.set_title("supervisor.info", fontsize=9)
    fig.tight_layout()
    fig.subplots_adjust(right=0.88)  # room for the twin axis' label
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out
