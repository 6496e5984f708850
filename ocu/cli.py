"""The `nanonav` command line."""

from __future__ import annotations

import argparse
import sys
import textwrap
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


def _cmd_fly(args: argparse.Namespace) -> int:
    import asyncio
    import logging

    from ocu.detector import DetectorError, OnnxDetector
    from ocu.mission import MissionTimeouts
    from ocu.server import DroneSpec, fly, parse_host_port, parse_waypoints
    from ocu.telemetry import RunLog, format_summary

    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(levelname)-7s %(name)s: %(message)s",
    )
    decks = args.deck or ["192.168.4.1:5000"]
    radios = args.radio or ["radio://0/80/2M/E7E7E7E7E7"]
    if len(decks) != len(radios):
        print(f"nanonav fly: {len(decks)} --deck for {len(radios)} --radio: give them in pairs")
        return 2
    try:
        waypoints = parse_waypoints(args.waypoints)
        specs = [
            DroneSpec(*parse_host_port(d), radio=r, bayer=args.bayer)
            for d, r in zip(decks, radios, strict=True)
        ]
    except ValueError as exc:
        print(f"nanonav fly: {exc}")
        return 2
    if args.model is None:
        print("nanonav fly: no detector model: give --model PATH (an ONNX file)")
        return 2
    try:
        detector = OnnxDetector(args.model)
    except DetectorError as exc:
        print(f"nanonav fly: {exc}")
        return 2
    timeouts = MissionTimeouts(flight=args.flight_timeout)
    with RunLog.create(args.runs, "fly") as runlog:
        print(f"run folder: {runlog.folder}")
        try:
            report = asyncio.run(
                fly(
                    specs, detector, waypoints, height=args.height, runlog=runlog, timeouts=timeouts
                )
            )
        except KeyboardInterrupt:
            print("interrupted: the drones were told to land")
            return 130
        print(format_summary(runlog.summary()))
    for i, run in enumerate(report.drones):
        result = run.result
        status = (
            "completed" if result and result.completed else f"aborted ({result and result.aborted})"
        )
        print(f"drone {i} ({run.spec.radio}): {status}")
    return 0 if report.completed else 1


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

    fly = sub.add_parser(
        "fly",
        help="fly real (or simulated) drones: the offloading server and mission control",
        description=textwrap.fill(
            "Connects to each drone's AI-deck stream (CPX over TCP) and radio (cflib), "
            "runs the detector on every frame, sends the best detection to the drone, "
            "and flies the mission: upload the waypoints, take off, start, and land at "
            "the final waypoint. Ctrl-C, an error or a timeout lands the drones. Give "
            "--deck and --radio once per drone, in pairs. Everything is logged to a run "
            "folder under --runs.",
            width=78,
        ),
        epilog=(
            "examples:\n"
            "  nanonav fly --model detector.onnx --waypoints '4,0'\n"
            "  nanonav fly --deck 127.0.0.1:5000 --radio udp://127.0.0.1:19850 "
            "--model detector.onnx --waypoints '2,0; 4,0'"
        ),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    fly.add_argument(
        "--deck",
        action="append",
        metavar="HOST:PORT",
        help="the AI-deck's CPX stream (default 192.168.4.1:5000, the deck's access point)",
    )
    fly.add_argument(
        "--radio",
        action="append",
        metavar="URI",
        help="the drone's cflib URI (default radio://0/80/2M/E7E7E7E7E7; udp://HOST:PORT "
        "for a simulator)",
    )
    fly.add_argument("--model", type=Path, help="the detector, an ONNX model file")
    fly.add_argument(
        "--waypoints",
        default="4,0",
        help="the plan, 'x,y; x,y' in metres from the take-off point, x forward (default '4,0')",
    )
    fly.add_argument(
        "--height", type=float, default=0.0, help="flight height in m (default: the drone's, 0.3)"
    )
    fly.add_argument(
        "--flight-timeout",
        type=float,
        default=120.0,
        help="seconds from start to the final waypoint before landing anyway (120)",
    )
    fly.add_argument("--bayer", action="store_true", help="the camera is the colour module")
    fly.add_argument("--runs", type=Path, default=Path("runs"), help="where run folders go (runs)")
    fly.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    fly.set_defaults(func=_cmd_fly)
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
