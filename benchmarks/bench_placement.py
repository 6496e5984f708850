"""Where the guard planner puts an obstacle from one box (figures, no assertions).

For each scenario of a family, camera poses are drawn round its obstacles (0.45-3 m
from one, facing it within +-40 deg, at the flight height, level, in the room and
clear of every obstacle); each frame's boxes (the oracle's, optionally jittered, or
the learned detector's matched to the truth by IoU >= 0.5) are given one at a time,
with their scores, to a fresh guard planner (the C, through the bindings) at the
true pose, and the disc (or discs) it remembers is compared with the obstacle's true
footprint; a box that places nothing (under the guard's new_score, on the known
furniture, or cut badly) is not counted. No flight, so no estimate drift, latency or
fusion: this is `place()` alone, the error every other stage starts from.

Prints, by range to the obstacle's centre, by the image borders that cut the box,
in full view or partly hidden behind another obstacle, and by class (in full
view): the count, the error of the discs' mean centre along the line of sight
(radial, + beyond the obstacle) and across it (lateral), as median and 90th
percentile of the absolute value, and how far the footprint's farthest corner
lies outside its nearest disc's own radius (p90; the clearance and the drone's
radius are what is left), then the machine.

Run: .venv/bin/python benchmarks/bench_placement.py [--family field] [--seeds 20]
         [--poses 40] [--detector oracle|model] [--oracle-noise PX]
"""

from __future__ import annotations

import argparse
import math
import random
import statistics
import time
from dataclasses import dataclass

from machine import describe

from ocu.detector import box_iou
from ocu.firmware import Planner, PlannerConfig, PlannerMode, SmConfig
from ocu.sim import bench
from ocu.sim.camera import Camera, CameraConfig, CameraPose
from ocu.sim.oracle import OracleDetector, OracleErrors

RANGE_BINS = ((0.0, 0.8), (0.8, 1.3), (1.3, 2.0), (2.0, 3.5))
HIDDEN_BELOW = 0.95  # visible fraction under which a box counts as partly hidden
# A side (top or bottom) edge this close to the border counts as cut, as
# planner.c's GUARD_EDGE_PX (GUARD_EDGE_V_PX) has it; here only to label rows.
EDGE_PX = 0.5
EDGE_V_PX = 4.0


@dataclass(frozen=True)
class Placement:
    range_m: float  # camera to the obstacle's true centre
    cls: str
    cut: str  # "L", "R", "V" (top or bottom) combined, "-" for none
    radial_m: float  # + beyond the obstacle
    lateral_m: float
    outside_m: float  # farthest footprint corner beyond the nearest disc's radius
    hidden: bool  # partly hidden behind another obstacle (the truth box is of what shows)


def measure(args: argparse.Namespace) -> list[Placement]:
    rng = random.Random(args.seed)
    config = PlannerConfig.default(PlannerMode.GUARD)
    height = SmConfig.default().takeoff_height  # the flight height the drone climbs to
    oracle = OracleDetector(errors=OracleErrors(box_noise_px=args.oracle_noise), seed=args.seed)
    model = bench.make_detector("model") if args.detector == "model" else None
    cam_cfg = CameraConfig()
    w, h = cam_cfg.width, cam_cfg.height
    out: list[Placement] = []
    for s in range(args.seed, args.seed + args.seeds):
        sc = bench.FAMILIES[args.family].build(s)
        camera = Camera(cam_cfg, sc, seed=s)
        by_id = {o.id: o for o in sc.obstacles}
        for _ in range(args.poses):
            o = rng.choice(sc.obstacles)
            dist, ang = rng.uniform(0.45, 3.0), rng.uniform(-math.pi, math.pi)
            x, y = o.x + dist * math.cos(ang), o.y + dist * math.sin(ang)
            if not sc.room.contains(x, y, 0.3) or any(
                fp.signed_distance(x, y) < 0.2 for fp in sc.footprints()
            ):
                continue
            yaw = math.degrees(math.atan2(o.y - y, o.x - x)) + rng.uniform(-40.0, 40.0)
            render = camera.render(CameraPose(x, y, height, yaw))
            truth = {b.obstacle_id: b for b in render.boxes}
            if model is None:
                dets = [
                    (d, b.obstacle_id) for b in render.boxes for d in oracle.from_truth([b], w, h)
                ]
            else:
                dets = []
                for d in model.detect(render.image):
                    box = (d.xm, d.ym, d.xM, d.yM)
                    scored = [(box_iou(box, (b.xm, b.ym, b.xM, b.yM)), b) for b in truth.values()]
                    best_iou, best = max(scored, key=lambda t: t[0], default=(0.0, None))
                    if best is not None and best_iou >= 0.5:
                        dets.append((d, best.obstacle_id))
            for d, oid in dets:
                p = Planner(config)
                p.set_waypoints([(x + 50.0, y)])
                p.record_pose(0, x, y, yaw)
                p.observe(d.class_id, (d.xm, d.ym, d.xM, d.yM), img_w=w, img_h=h, score=d.score)
                discs = p.discs()
                if not discs:
                    continue  # weak, furniture ground or cut badly: nothing placed
                # The discs' mean centre (a wide class may be remembered as
                # more than one disc); a corner is covered by its nearest disc.
                cx = statistics.fmean(d[0] for d in discs)
                cy = statistics.fmean(d[1] for d in discs)
                ob = by_id[oid]
                rx, ry = ob.x - x, ob.y - y
                rn = math.hypot(rx, ry)
                ex, ey = cx - ob.x, cy - ob.y
                outside = max(
                    min(math.hypot(c[0] - dx, c[1] - dy) - r for dx, dy, r in discs)
                    for c in ob.footprint().corners()
                )
                cut = (
                    ("L" if d.xm <= EDGE_PX else "")
                    + ("R" if d.xM >= w - EDGE_PX else "")
                    + ("V" if d.ym <= EDGE_V_PX or d.yM >= h - EDGE_V_PX else "")
                )
                out.append(
                    Placement(
                        range_m=rn,
                        cls=ob.cls.name.lower(),
                        cut=cut or "-",
                        radial_m=(ex * rx + ey * ry) / rn,
                        lateral_m=(-ex * ry + ey * rx) / rn,
                        outside_m=outside,
                        hidden=truth[oid].visible_fraction < HIDDEN_BELOW,
                    )
                )
    return out


def p90(values: list[float]) -> float:
    v = sorted(values)
    return v[min(len(v) - 1, int(0.9 * len(v)))]


def row(name: str, rows: list[Placement]) -> str:
    rad = [abs(r.radial_m) for r in rows]
    lat = [abs(r.lateral_m) for r in rows]
    bias = statistics.median(r.radial_m for r in rows)
    outside = p90([r.outside_m for r in rows])
    return (
        f"| {name} | {len(rows)} | {bias:+.3f} | {statistics.median(rad):.3f} | {p90(rad):.3f} "
        f"| {statistics.median(lat):.3f} | {p90(lat):.3f} | {outside:.3f} |"
    )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--family", choices=list(bench.FAMILIES), default="field", help="(field)")
    p.add_argument("--seeds", type=int, default=20, help="scenarios of the family (20)")
    p.add_argument("--seed", type=int, default=0, help="first scenario seed (0)")
    p.add_argument("--poses", type=int, default=40, help="camera poses drawn per scenario (40)")
    p.add_argument("--detector", choices=("oracle", "model"), default="oracle", help="(oracle)")
    p.add_argument(
        "--oracle-noise", type=float, default=0.0, help="px, the oracle's edge jitter (0)"
    )
    args = p.parse_args()
    if args.seeds < 1 or args.poses < 1 or args.oracle_noise < 0:
        p.error("--seeds and --poses must be >= 1, --oracle-noise >= 0")
    if args.detector == "model" and args.oracle_noise:
        p.error("--oracle-noise jitters the oracle's boxes, not the detector's")
    t0 = time.perf_counter()
    rows = measure(args)
    if not rows:
        raise SystemExit("no box was placed: more --seeds or --poses")
    noise = f", {args.oracle_noise:g} px jitter" if args.oracle_noise else ""
    print(
        f"# placement, {args.family} x {args.seeds} seeds, {args.detector}{noise}: "
        f"{len(rows)} boxes in {time.perf_counter() - t0:.0f} s\n"
    )
    print(
        "| boxes | n | radial median | abs radial median | p90 | abs lateral median | p90 "
        "| corner outside p90 |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for lo, hi in RANGE_BINS:
        sel = [r for r in rows if lo <= r.range_m < hi]
        if sel:
            print(row(f"{lo}-{hi} m", sel))
    for cut in sorted({r.cut for r in rows}):
        print(row(f"cut {cut}", [r for r in rows if r.cut == cut]))
    for hidden in (False, True):
        sel = [r for r in rows if r.hidden == hidden]
        if sel:
            print(row("partly hidden" if hidden else "in full view", sel))
    for cls in sorted({r.cls for r in rows}):
        print(row(cls, [r for r in rows if r.cls == cls and not r.hidden]))
    print(f"\n{describe()}")


if __name__ == "__main__":
    main()
