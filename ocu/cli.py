"""The `nanonav` command line."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from ocu import __version__


def _cmd_demo(args: argparse.Namespace) -> int:
    from ocu import scripted_demo
    from ocu.firmware import PlannerConfig

    started = time.perf_counter()
    planner = PlannerConfig.default().replace(k_vel=args.k_vel)
    result = scripted_demo.run(target=(args.target_x, 0.0), planner=planner)
    wall = time.perf_counter() - started
    print(
        "nanonav demo: the onboard C flies A=(0, 0) to B around a 'large' obstacle "
        f"(k_vel {args.k_vel})"
    )
    for t, name in result.events:
        print(f"  t={t / 1000:6.2f} s  {name}")
    print(
        f"reached B: {'yes' if result.reached else 'NO'}   collision: "
        f"{'YES' if result.collided else 'no'}   landed: {'yes' if result.landed else 'NO'}"
    )
    print(
        f"completion {result.time_ms} ms, path {result.path_m:.2f} m, "
        f"closest approach {result.min_clearance_m * 100:.1f} cm, simulated in {wall:.2f} s"
    )
    if not args.no_plot:
        try:
            png = scripted_demo.plot(
                result, scripted_demo.LARGE, (args.target_x, 0.0), args.out / "topview.png"
            )
            print(f"top view: {png}")
        except ImportError:
            print("(install matplotlib for the top-view plot)")
    return 0 if result.reached and result.landed and not result.collided else 1


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="nanonav",
        description=(
            "Autonomous navigation of a Crazyflie nano-drone from its AI-deck camera: "
            "the onboard C planner and state machine, and the laptop side."
        ),
    )
    parser.add_argument("--version", action="version", version=f"nanonav {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    demo = sub.add_parser(
        "demo",
        help="fly the onboard C from A to B around an obstacle (scripted, no drone needed)",
        description=(
            "Runs the drone's state machine and planner (the same C that flies) through "
            "a take-off, the flight from A=(0, 0) to B around a box obstacle, and the "
            "landing; prints the events and writes a top-view plot. Exits non-zero on a "
            "collision or if B is not reached."
        ),
    )
    demo.add_argument("--target-x", type=float, default=4.0, help="x of B in metres (4)")
    demo.add_argument(
        "--k-vel",
        type=float,
        default=2.0,
        help="strength of the repulsive action (2; the paper sweeps 0.5 to 2)",
    )
    demo.add_argument(
        "--out", type=Path, default=Path("runs/demo"), help="folder for the plot (runs/demo)"
    )
    demo.add_argument("--no-plot", action="store_true", help="skip the plot")
    demo.set_defaults(func=_cmd_demo)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
