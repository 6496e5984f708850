"""The `nanonav` command line."""

from __future__ import annotations

import argparse
import asyncio
import logging
import math
import signal
import sys
import textwrap
from collections.abc import Coroutine
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

from ocu import __version__
from ocu.mission import note_operator_stop

if TYPE_CHECKING:
    from ocu.sim.bench import BenchConfig, FlightRecord

log = logging.getLogger("ocu.cli")
T = TypeVar("T")

#: Where the shipped detector lives (issue: the learned model is the default).
DEFAULT_MODEL = Path(__file__).resolve().parent / "models" / "detector.onnx"
#: The onboard planner mode `nanonav demo`, `sim` and `experiment` fly by
#: default: the guard (planner.h), which flies the paper's head-on obstacle
#: without a hand-picked margin (docs/experiments.md).
DEFAULT_PLANNER = "guard"
#: The paper planner's box inflation in `nanonav demo --planner paper`, px. The
#: paper's 20 px leaves the flight at the mercy of a pixel of box jitter around
#: the image centre. Since the contract's revision 2 (risk from the inflated
#: width) a wide margin also raises the risk of every box in view: at 60 px the
#: slalom no longer settles; at 40 px the learned detector flies it in 4 of 5
#: seeds RAW (seed 3 ends in the wall) and 5 of 5 JPEG, in lockstep
#: (docs/experiments.md).
DEMO_MARGIN_PX = 40.0
#: The demo's flight: the paper's A -> B with the large obstacle head-on. The
#: slalom (`--scenario slalom`: A -> (3, 0) -> (6, 0) past a short box and a
#: column set 0.15 m off the line) stays available.
DEMO_SCENARIO = "paper"


# -- stopping on a signal ----------------------------------------------------------------

#: The signals that stop a command the way Ctrl-C does: a service manager, a
#: container runtime or `kill` sends SIGTERM, and it must land the drone too.
STOP_SIGNALS: dict[int, str] = {signal.SIGINT: "Ctrl-C", signal.SIGTERM: "SIGTERM"}


def stop_reason(signum: int) -> str:
    """What a stop by signum is logged as (the mission's abort reason)."""
    return f"operator stop ({STOP_SIGNALS.get(signum) or signal.Signals(signum).name})"


class OperatorStop(Exception):
    """The command was stopped by SIGINT or SIGTERM after it cleaned up."""

    def __init__(self, signum: int) -> None:
        super().__init__(stop_reason(signum))
        self.signum = signum

    @property
    def exit_status(self) -> int:
        """128 + the signal's number, as a shell reports a process a signal ended."""
        return 128 + self.signum


async def _stoppable(coro: Coroutine[Any, Any, T]) -> T:
    loop = asyncio.get_running_loop()
    task = loop.create_task(coro)
    stopped: list[int] = []

    def stop(signum: int) -> None:
        if stopped:  # the first stop is still unwinding (a drone landing): let it
            log.warning("%s: already stopping", stop_reason(signum))
            return
        stopped.append(signum)
        log.warning("%s: stopping", stop_reason(signum))
        note_operator_stop(stop_reason(signum))
        # The message travels with the CancelledError: a mission aborted by it
        # says "operator stop (...)" instead of "CancelledError".
        task.cancel(stop_reason(signum))

    installed = []
    for signum in STOP_SIGNALS:
        try:
            loop.add_signal_handler(signum, stop, signum)
        except (NotImplementedError, RuntimeError, ValueError):  # no signals here (Windows,
            continue  # a thread): Ctrl-C stays a KeyboardInterrupt
        installed.append(signum)
    try:
        result = await task
    except asyncio.CancelledError:
        if stopped:
            raise OperatorStop(stopped[0]) from None
        raise
    finally:
        for signum in installed:
            loop.remove_signal_handler(signum)
    if stopped:
        raise OperatorStop(stopped[0])
    return result


def run_stoppable(coro: Coroutine[Any, Any, T]) -> T:
    """asyncio.run(coro), where SIGINT and SIGTERM cancel coro (with the stop's
    reason as the cancellation message) and, once it has unwound, raise
    OperatorStop."""
    return asyncio.run(_stoppable(coro))


def one_line(exc: BaseException) -> str:
    """An exception's text on one line (cflib's can span several)."""
    return " ".join(str(exc).split()) or type(exc).__name__


# -- argument types: refuse a bad value before anything runs --------------------------------


def _finite(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
    return value


def positive_float(text: str) -> float:
    value = _finite(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"{text!r} is not a positive number")
    return value


def nonnegative_float(text: str) -> float:
    value = _finite(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"{text!r} is negative")
    return value


def positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
    if value <= 0:
        raise argparse.ArgumentTypeError(f"{text!r} is not a positive whole number")
    return value


def port_number(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a port number") from None
    if not 1 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"{text!r} is not a port in 1..65535")
    return value


def _height(text: str) -> float:
    """argparse type of fly's --height: 0 (the drone's own) or a takeoff height
    that the C's sm_config_check accepts (the bound is the C's, not a copy)."""
    from ocu.firmware import SmConfig

    try:
        value = float(text)
        if value != 0:
            SmConfig.default().replace(takeoff_height=value).to_c()
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"{text!r} is not a takeoff height the drone accepts (m, or 0 for the drone's own)"
        ) from None
    return value


def _setup_logging(verbose: bool, quiet: bool = False) -> None:

    level = logging.DEBUG if verbose else (logging.WARNING if quiet else logging.INFO)
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)-7s %(name)s: %(message)s")


def _format(name: str):
    from ocu.cpx import FrameFormat

    return FrameFormat.JPEG if name == "jpeg" else FrameFormat.RAW


def _margin(text: str) -> float:
    """argparse type of --margin-px: pixels that the C's planner_config_check accepts."""
    from ocu.firmware import PlannerConfig

    try:
        value = float(text)
        PlannerConfig.default().replace(margin_px=value).to_c()
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"{text!r} is not a box margin the planner accepts (px; range in docs/firmware.md)"
        ) from None
    return value


def _detector(choice: str):
    """'oracle' (None: the caller builds it where the truth is), 'model' (the
    shipped ONNX model), or the path of an ONNX model."""
    from ocu.detector import OnnxDetector

    if choice == "oracle":
        return None
    return OnnxDetector.for_flight(DEFAULT_MODEL if choice == "model" else Path(choice))


def _firmware(args: argparse.Namespace, command: str) -> Path | None:
    """The cf2 to fly with --firmware: --cf2, or the project's build (cached
    under build/fil; the first build takes about half a minute). None without
    --firmware; BuildError where it cannot be built."""
    if not args.firmware:
        return None
    if args.cf2 is not None:
        if not args.cf2.is_file():
            raise ValueError(f"--cf2 {args.cf2}: no such file")
        return args.cf2
    from ocu.sim.fil.build import build_cf2

    print(f"nanonav {command}: the Crazyflie firmware with the app (SITL build, cached)")
    return build_cf2(log=lambda line: print(f"  {line}"))


def _add_firmware_options(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--firmware",
        action="store_true",
        help="fly the real Crazyflie firmware (the CrazySim fork's native build, the app "
        "linked in) on a rigid-body Crazyflie instead of the kinematic drone: firmware in "
        "the loop, real time (docs/firmware.md)",
    )
    p.add_argument(
        "--cf2", type=Path, default=None, help="with --firmware: a cf2 to run instead of building"
    )


def _planner_overrides(args: argparse.Namespace, paper_margin_px: float) -> dict[str, float]:
    """PlannerConfig overrides of --planner, --k-vel and --margin-px; ValueError
    for a margin with the guard (it inflates in metres, not pixels)."""
    from ocu.firmware import PlannerMode, planner_mode

    mode = planner_mode(args.planner)
    if mode != PlannerMode.PAPER and args.margin_px is not None:
        raise ValueError("--margin-px is the paper planner's (the guard inflates in metres)")
    overrides: dict[str, float] = {"mode": int(mode)}
    if hasattr(args, "k_vel"):  # not for experiment, which sweeps it
        overrides["k_vel"] = args.k_vel
    if mode == PlannerMode.PAPER:
        overrides["margin_px"] = paper_margin_px if args.margin_px is None else args.margin_px
    return overrides


def _describe_planner(overrides: dict[str, float]) -> str:
    from ocu.firmware import PlannerMode

    if overrides["mode"] == PlannerMode.PAPER:
        return f"paper planner, k_vel {overrides['k_vel']:g}, margin {overrides['margin_px']:g} px"
    return "guard planner"


def _add_planner_options(
    parser: argparse.ArgumentParser,
    paper_margin_px: float,
    default: str = DEFAULT_PLANNER,
    k_vel: bool = True,
) -> None:
    """--planner, --margin-px and (unless the command sweeps it) --k-vel."""
    from ocu.firmware import PlannerConfig

    paper = PlannerConfig.default().margin_px
    parser.add_argument(
        "--planner",
        choices=["guard", "paper"],
        default=default,
        help=f"the onboard planner mode ({default}): 'guard' places each obstacle in "
        "the world and steers round it with a clearance in metres; 'paper' is the paper's "
        "Algorithm 2",
    )
    if k_vel:
        parser.add_argument(
            "--k-vel", type=float, default=1.5, help="the paper planner's repulsion strength (1.5)"
        )
    parser.add_argument(
        "--margin-px",
        type=_margin,
        default=None,
        help=f"the paper planner's box inflation on each side, px ({paper_margin_px:g}"
        + ("" if paper_margin_px == paper else f"; the paper's {paper:g}")
        + ")",
    )


def _view_address(text: str) -> tuple[str, int]:
    """argparse type of --view and view's --bind: HOST:PORT (port 0: any free)."""
    from ocu.view.model import parse_address

    try:
        return parse_address(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _add_view_options(p: argparse.ArgumentParser) -> None:
    from ocu.view.model import DEFAULT_HOST, DEFAULT_PORT

    p.add_argument(
        "--view",
        nargs="?",
        type=_view_address,
        const=(DEFAULT_HOST, DEFAULT_PORT),
        default=None,
        metavar="HOST:PORT",
        help=f"serve the live view, a page that shows each drone's camera with its boxes, "
        f"the planner's telemetry, a top view and the link's health (default "
        f"{DEFAULT_HOST}:{DEFAULT_PORT}; read-only; an address other than loopback needs the "
        "token printed with the URL)",
    )
    p.add_argument(
        "--view-control",
        action="store_true",
        help="the live view gets takeoff, start, stop and EMERGENCY buttons (Esc: emergency), "
        "the mission waits for the operator's takeoff and start, and the page needs the "
        "token printed with its URL (implies --view)",
    )
    p.add_argument(
        "--record-frames",
        action="store_true",
        help="keep the camera frames the detector saw in the run folder (frames/, JPEG, at "
        "most 10 per second and 200 MB), for nanonav view RUN_DIR",
    )


def _view_server(args: argparse.Namespace, hub: Any) -> Any:
    """The ViewServer of --view / --view-control (None without); ImportError
    without aiohttp."""
    if args.view is None and not args.view_control:
        return None
    from ocu.view.model import DEFAULT_HOST, DEFAULT_PORT
    from ocu.view.server import ViewServer

    host, port = args.view or (DEFAULT_HOST, DEFAULT_PORT)
    return ViewServer(hub, host, port, control=args.view_control)


def _live_view(args: argparse.Namespace, command: str) -> tuple[Any, Any] | None:
    """A LiveHub and the ViewServer of --view / --view-control (None without
    them); None, having said why, where aiohttp is missing."""
    try:
        from ocu.view.live import LiveHub

        hub = LiveHub()
        return hub, _view_server(args, hub)
    except ImportError as exc:
        print(f"nanonav {command}: the live view needs aiohttp ({exc}): pip install aiohttp")
        return None


async def _serving(server: Any, command: str, coro: Coroutine[Any, Any, T]) -> T:
    """Runs coro with the view served beside it (server None: without)."""
    if server is None:
        return await coro
    try:
        url = await server.start()
    except BaseException:
        coro.close()
        raise
    print(f"nanonav {command}: live view at {url}", flush=True)
    if server.control:
        print(
            f"nanonav {command}: each mission waits for the operator's takeoff and start on "
            "that page; its EMERGENCY button (or Esc) cuts the motors",
            flush=True,
        )
    try:
        return await coro
    finally:
        await server.stop()


def _cmd_demo(args: argparse.Namespace) -> int:

    from ocu.detector import DetectorError
    from ocu.sim.demo import run_demo
    from ocu.sim.fil.build import BuildError
    from ocu.sim.world import load_scenario

    _setup_logging(args.verbose, quiet=not args.verbose)
    try:
        scenario = load_scenario(args.scenario)
        planner = _planner_overrides(args, DEMO_MARGIN_PX)
        detector = _detector(args.detector)
        firmware = _firmware(args, "demo")
    except (OSError, ValueError, DetectorError) as exc:
        print(f"nanonav demo: {exc}")
        return 2
    except BuildError as exc:
        print(f"nanonav demo: the firmware could not be built: {exc}")
        return 1
    print(
        f"nanonav demo: simulator + OCU over real sockets, "
        f"{'the real firmware in the loop' if firmware else 'kinematic drone'}, "
        f"scenario {scenario.name}, "
        f"{args.format.upper()} frames, {_describe_planner(planner)}, "
        f"detector {'oracle' if detector is None else detector.name}"
    )
    hub = server = None
    if args.view is not None or args.view_control:
        view = _live_view(args, "demo")
        if view is None:
            return 2
        hub, server = view
    from ocu.view.model import ViewError

    try:
        result = asyncio.run(
            _serving(
                server,
                "demo",
                run_demo(
                    scenario,
                    detector,
                    planner=args.planner,
                    k_vel=args.k_vel,
                    margin_px=planner.get("margin_px"),
                    fmt=_format(args.format),
                    seed=args.seed,
                    runs_root=args.runs,
                    firmware=firmware,
                    view=hub,
                    record_frames=args.record_frames,
                    operator_gates=args.view_control,
                ),
            )
        )
    except KeyboardInterrupt:
        print("interrupted: the drone was told to land")
        return 130
    except ViewError as exc:
        print(f"nanonav demo: {exc}")
        return 2
    print((result.folder / "summary.txt").read_text(), end="")
    print(f"run folder: {result.folder} (topview.png, latency.png, logs)")
    if hub is not None:
        print(f"replay it: nanonav view {result.folder}")
    return 0 if result.ok else 1


def _cmd_sim(args: argparse.Namespace) -> int:

    from ocu.crtp_udp import Impairment
    from ocu.firmware import PlannerConfig
    from ocu.sim.fil.build import BuildError
    from ocu.sim.runtime import SimConfig, SimRuntime
    from ocu.sim.world import load_scenario

    _setup_logging(args.verbose)
    try:
        firmware = _firmware(args, "sim")
        scenario = load_scenario(args.scenario)
        config = SimConfig(
            scenario=scenario,
            fmt=_format(args.format),
            deck_host=args.host,
            deck_port=args.deck_port,
            radio_host=args.host,
            radio_port=args.radio_port,
            seed=args.seed,
            planner=_planner_overrides(args, PlannerConfig.default().margin_px),
            uplink=Impairment(loss=args.loss, latency_s=args.latency_ms / 1000, seed=args.seed),
            downlink=Impairment(
                loss=args.loss, latency_s=args.latency_ms / 1000, seed=args.seed + 1
            ),
        )
    except (OSError, ValueError) as exc:
        print(f"nanonav sim: {exc}")
        return 2
    except BuildError as exc:
        print(f"nanonav sim: the firmware could not be built: {exc}")
        return 1
    if firmware is not None and (args.loss or args.latency_ms):
        print("nanonav sim: --loss and --latency-ms apply to the kinematic drone only")
        return 2

    async def serve() -> None:
        backend = None
        if firmware is not None:
            from ocu.sim.fil.runtime import FilBackend
            from ocu.telemetry import run_folder_name

            folder = args.runs / run_folder_name("sim-firmware")
            backend = FilBackend(config, firmware, folder)
            print(f"firmware console and log: {folder}")
        runtime = SimRuntime(config, backend=backend)
        await runtime.start()
        host, port = runtime.deck_address
        print(f"simulated drone in scenario {scenario.name}")
        print(f"  AI-deck (CPX over TCP): {host}:{port}")
        print(f"  radio (cflib):          {runtime.radio_uri}")
        print(f"fly it: nanonav fly --deck {host}:{port} --radio {runtime.radio_uri}")
        try:
            reported = False  # once per flight, not every second
            while True:
                await asyncio.sleep(1.0)
                if runtime.finished and not reported:
                    o = runtime.outcome()
                    print(
                        f"flight over: reached {o.reached_final}, collided {o.collided}, "
                        f"path {o.path_length_m:.2f} m (the simulator keeps serving)"
                    )
                reported = runtime.finished
        finally:
            await runtime.stop()

    try:
        asyncio.run(serve())
    except KeyboardInterrupt:
        print("simulator stopped")
    except OSError as exc:  # a port in use, an address not on this machine
        print(f"nanonav sim: cannot serve on {args.host}: {exc}")
        return 1
    return 0


def _cmd_experiment(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from ocu.detector import DetectorError
    from ocu.firmware import PlannerConfig, planner_mode, planner_params
    from ocu.sim import experiment as ex
    from ocu.sim.lockstep import RunConfig
    from ocu.sim.oracle import OracleErrors
    from ocu.sim.world import paper_scenario

    if args.name != "paper":
        print(f"nanonav experiment: unknown experiment {args.name!r} (known: paper)")
        return 2
    try:
        detector = _detector(args.detector)
        planner = _planner_overrides(args, PlannerConfig.default().margin_px)
        planner.update(planner_params(args.param, planner_mode(args.planner), "--param"))
        errors = OracleErrors(box_noise_px=args.oracle_noise, miss_rate=args.oracle_miss)
    except (OSError, ValueError, DetectorError) as exc:
        print(f"nanonav experiment: {exc}")
        return 2
    base = RunConfig(
        scenario=paper_scenario(),
        fmt=_format(args.format),
        oracle=errors,
        planner=tuple(planner.items()),
    )
    total = args.runs * len(ex.K_VALUES) * len(ex.CLASSES)
    name = "oracle" if detector is None else detector.name
    with tqdm(total=total, desc=f"paper experiment ({name})", unit="flight") as bar:
        records = ex.run_experiment(
            runs=args.runs,
            fmt=_format(args.format),
            detector=detector,
            base=base,
            seed0=args.seed,
            on_run=lambda r: bar.update(1),
        )
    cells = ex.summarize(records)
    settings = ", ".join(f"{key} {value:g}" for key, value in args.param)
    table = ex.format_table(
        cells,
        f"Paper experiment, {args.runs} runs per cell, {args.format.upper()} timing, "
        f"{name} detector, "
        + (
            f"paper planner, margin {planner['margin_px']:g} px "
            if "margin_px" in planner
            else "guard planner "
        )
        + (f"with {settings} " if settings else "")
        + "(ours, with the paper's figures in brackets)",
    )
    print(table)
    args.out.mkdir(parents=True, exist_ok=True)
    ex.save(records, args.out)
    (args.out / "table.md").write_text(table + "\n")
    plots = ex.plot_paths(records, args.out)
    print(
        f"results: {args.out / 'runs.json'}, {args.out / 'table.md'}, " + ", ".join(map(str, plots))
    )
    return 0


def _stall_range(text: str) -> tuple[float, float]:
    """argparse type of bench's --deck-stall: 'MIN-MAX' seconds, 0 < MIN <= MAX."""
    parts = text.split("-")
    if len(parts) != 2:
        raise argparse.ArgumentTypeError(f"{text!r} is not a range MIN-MAX in seconds (e.g. 0.5-2)")
    lo, hi = (_finite(p) for p in parts)
    if lo <= 0:
        raise argparse.ArgumentTypeError(f"{text!r}: the shortest stall must be > 0 s")
    if lo > hi:
        raise argparse.ArgumentTypeError(f"{text!r}: the shortest stall is longer than the longest")
    return lo, hi


def _planner_param(text: str) -> tuple[str, float]:
    """NAME=VALUE of --param (the name is checked against the planner's fields later)."""
    name, sep, value = text.partition("=")
    if not sep or not name.strip():
        raise argparse.ArgumentTypeError(f"{text!r} is not NAME=VALUE (e.g. clearance_m=0.2)")
    return name.strip(), _finite(value)


def _add_param_option(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--param",
        action="append",
        type=_planner_param,
        default=[],
        metavar="NAME=VALUE",
        help="set a field of the onboard planner's configuration, as the drone's nanonav "
        "PARAMs do, by its planner_config_t name (repeatable; e.g. clearance_m=0.2, "
        "new_score=0.5, memory_ms=30000; firmware_app/planner.h says what each does); "
        "refused when unknown, of the wrong kind, or out of the range the C accepts",
    )


def _probability(text: str) -> float:
    value = _finite(text)
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"{text!r} is not a probability in 0..1")
    return value


def _bench_configs(args: argparse.Namespace) -> list[BenchConfig]:
    """One BenchConfig per --planner, in the order given; ValueError says why not."""
    from ocu.sim import bench
    from ocu.sim.oracle import OracleErrors

    planners = list(dict.fromkeys(args.planner or ["paper"]))
    unknown = [p for p in planners if p not in bench.PLANNERS]
    if unknown:
        raise ValueError(f"unknown planner {unknown[0]!r} (known: {', '.join(bench.PLANNERS)})")
    if args.margin_px is not None and "paper" not in planners:
        raise ValueError("--margin-px is the paper planner's (the guard inflates in metres)")
    errors = OracleErrors(
        box_noise_px=args.oracle_noise,
        miss_rate=args.oracle_miss,
        false_positive_rate=args.false_alarms,
    )
    if args.detector != "oracle" and errors != OracleErrors():
        raise ValueError(
            "--oracle-noise, --oracle-miss and --false-alarms imitate a detector on the "
            f"oracle's truth: not with --detector {args.detector}"
        )
    cfgs = [
        bench.BenchConfig(
            detector=args.detector,
            oracle=errors,
            fmt=_format(args.format),
            k_vel=args.k_vel,
            margin_px=args.margin_px if planner == "paper" else None,
            planner=planner,
            deck_stall_s=args.deck_stall,
            fence=not args.no_fence,
            keepouts=not args.no_keepouts,
            params=tuple(args.param),
        )
        for planner in planners
    ]
    return cfgs


def _cmd_bench(args: argparse.Namespace) -> int:
    import os
    import time

    from tqdm import tqdm

    from ocu.detector import DetectorError
    from ocu.sim import bench
    from ocu.sim.world import ScenarioError, load_scenario

    if args.list:
        for fam in bench.FAMILIES.values():
            print(f"{fam.name:8s} {fam.summary}")
        return 0
    unknown = [f for f in args.family or [] if f not in bench.FAMILIES]
    if unknown:
        print(f"nanonav bench: unknown family {unknown[0]!r} (known: {', '.join(bench.FAMILIES)})")
        return 2
    try:
        cfgs = _bench_configs(args)
        bench.make_detector(args.detector)  # a bad model fails here, not in every worker
        families = args.family or ([] if args.scenario else list(bench.FAMILIES))
        scenarios = [load_scenario(s) for s in args.scenario or []]
        jobs = bench.family_jobs(families, args.runs, args.seed) + bench.scenario_jobs(
            scenarios, args.runs, args.seed
        )
    except (OSError, ValueError, DetectorError, ScenarioError) as exc:
        print(f"nanonav bench: {one_line(exc)}")
        return 2
    workers = args.jobs or os.cpu_count() or 1
    planners = " and ".join(c.planner for c in cfgs)
    t0 = time.perf_counter()
    records: list[FlightRecord] = []
    with tqdm(total=len(jobs) * len(cfgs), desc=f"bench ({planners})", unit="flight") as bar:
        for cfg in cfgs:
            records += bench.run_bench(jobs, cfg, workers, on_record=lambda r: bar.update(1))
    wall = time.perf_counter() - t0
    margin = next((c.header()["margin_px"] for c in cfgs if c.planner == "paper"), None)
    table = bench.format_table(
        records,
        f"Navigation benchmark, planner {planners}, {cfgs[0].condition()}, "
        f"k_vel {args.k_vel:g}"
        + ("" if margin is None else f", paper margin {margin:g} px")
        + f", {args.runs} seeds from {args.seed}: {len(records)} flights in {wall:.1f} s "
        f"({workers} processes)",
    )
    table += "\n\n" + bench.format_by_passage(records)
    print(table)
    header = {
        "configs": [c.header() for c in cfgs],
        "families": families,
        "scenarios": [sc.name for sc in scenarios],
        "runs": args.runs,
        "seed0": args.seed,
        "wall_s": round(wall, 1),
    }
    path = bench.save(records, args.out, header)
    (args.out / "table.md").write_text(table + "\n")
    plots = bench.plot(records, jobs, args.out)
    print(f"results: {path}, {args.out / 'table.md'}, " + ", ".join(map(str, plots)))
    return 0


def _cmd_dataset(args: argparse.Namespace) -> int:
    from ocu.sim import dataset

    if args.flights:
        from ocu.sim.flightset import record_flights

        print(record_flights(args.out, runs=args.flights))
        return 0
    from ocu.sim.randomise import FAMILIES, Randomisation

    families = args.randomise_family or list(FAMILIES)
    unknown = sorted(set(families + args.hold_out) - set(FAMILIES))
    if unknown:
        print(f"nanonav dataset: unknown appearance families {unknown}; known: {list(FAMILIES)}")
        return 2
    families = [f for f in families if f not in args.hold_out]
    if not args.no_randomise and not families:
        print("nanonav dataset: --hold-out leaves no appearance family to draw")
        return 2
    # Randomisation is on unless asked off: the shipped look alone is what the
    # detector overfitted to.
    randomisation = None if args.no_randomise else Randomisation(families=tuple(families))
    cfg = dataset.DatasetConfig(randomisation=randomisation)
    if args.splits:
        paths = dataset.make_splits(args.out, args.n, args.seed, config=cfg, workers=args.workers)
        print("\n".join(f"{split}: {path}" for split, path in paths.items()))
    else:
        seed = dataset.split_seed(args.seed, args.split)
        print(dataset.generate(args.out, args.n, seed, args.split, cfg, workers=args.workers))
    return 0


def _cmd_fly(args: argparse.Namespace) -> int:
    from ocu.detector import DetectorError, OnnxDetector
    from ocu.mission import MissionTimeouts
    from ocu.protocol import waypoint_chunks
    from ocu.radio import LinkError
    from ocu.server import (
        DroneSpec,
        FlightError,
        check_radio_uri,
        fly,
        parse_host_port,
        parse_waypoints,
    )
    from ocu.telemetry import EventKind, RunLog, format_summary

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
        waypoints = parse_waypoints(args.waypoints, args.area)
        waypoint_chunks(1, waypoints)  # a plan the protocol cannot carry fails here
        specs = [
            DroneSpec(
                *parse_host_port(d),
                radio=check_radio_uri(r),
                bayer=args.bayer,
                planner=args.planner,
            )
            for d, r in zip(decks, radios, strict=True)
        ]
    except ValueError as exc:
        print(f"nanonav fly: {exc}")
        return 2
    try:
        detector = OnnxDetector.for_flight(args.model)
    except DetectorError as exc:
        print(f"nanonav fly: {exc}")
        return 2
    timeouts = MissionTimeouts(flight=args.flight_timeout)
    try:
        runlog = RunLog.create(args.runs, "fly")
    except OSError as exc:
        print(f"nanonav fly: cannot make a run folder under --runs {args.runs}: {exc.strerror}")
        return 2
    hub = server = recorder = None
    if args.view is not None or args.view_control or args.record_frames:
        view = _live_view(args, "fly")
        if view is None:
            return 2
        hub, server = view
        if args.record_frames:
            from ocu.view.record import FrameRecorder

            recorder = FrameRecorder(runlog.folder)
            hub.frame_sink = recorder.offer
    from ocu.view.model import ViewError

    with runlog:
        print(f"run folder: {runlog.folder}")
        try:
            report = run_stoppable(
                _serving(
                    server,
                    "fly",
                    fly(
                        specs,
                        detector,
                        waypoints,
                        height=args.height,
                        runlog=runlog,
                        timeouts=timeouts,
                        deck_timeout=args.deck_timeout,
                        view=hub,
                        operator_gates=args.view_control,
                        batch=args.batch,
                    ),
                )
            )
        except ViewError as exc:
            print(f"nanonav fly: {exc}")
            return 2
        except OperatorStop as stop:
            runlog.event(EventKind.EVENT, str(stop))
            print(f"nanonav fly: {stop}: the drones were told to land")
            return stop.exit_status
        except KeyboardInterrupt:  # before the signal handlers were in place
            print("interrupted: the drones were told to land")
            return 130
        except (LinkError, FlightError) as exc:
            print(f"nanonav fly: {one_line(exc)}")
            return 1
        finally:
            if recorder is not None:
                recorder.close()
        print(format_summary(runlog.summary()))
    for i, run in enumerate(report.drones):
        result = run.result
        status = (
            "completed" if result and result.completed else f"aborted ({result and result.aborted})"
        )
        print(f"drone {i} ({run.spec.radio}): {status}")
    return 0 if report.completed else 1


def _cmd_view(args: argparse.Namespace) -> int:
    try:
        from ocu.view.model import ViewError
        from ocu.view.replay import ReplayError, RunReplay
        from ocu.view.server import ViewServer
    except ImportError as exc:
        print(f"nanonav view: the view needs aiohttp ({exc}): pip install aiohttp")
        return 2
    logging.basicConfig(level=logging.WARNING, format="%(levelname)-7s %(name)s: %(message)s")
    try:
        replay = RunReplay(args.run_dir)
    except (ReplayError, OSError) as exc:
        print(f"nanonav view: {one_line(exc)}")
        return 2
    host, port = args.bind
    server = ViewServer(replay, host, port)

    async def serve() -> None:
        url = await server.start()
        span = replay.t_end - replay.t_start
        frames = "with its camera frames" if replay.has_images else "no camera frames recorded"
        print(f"nanonav view: {args.run_dir} ({span:.1f} s, {frames}) at {url}", flush=True)
        print("Ctrl-C stops it")
        try:
            await asyncio.Event().wait()
        finally:
            await server.stop()

    try:
        run_stoppable(serve())
    except ViewError as exc:
        print(f"nanonav view: {exc}")
        return 2
    except OperatorStop:
        return 0
    return 0


def build_parser() -> argparse.ArgumentParser:
    from ocu.firmware import PlannerConfig
    from ocu.server import DEFAULT_DECK_TIMEOUT_S, DEFAULT_FLIGHT_AREA_M

    # The paper's box inflation: the C's own default, not a copy of it.
    paper_margin_px = PlannerConfig.default().margin_px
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
        help="fly the simulated drone from waypoint to waypoint around obstacles, with the OCU",
        description=textwrap.fill(
            "Runs the simulator (rendered camera, simulated Crazyflie running the onboard C, "
            "simulated AI-deck and radio) and the OCU together in real time over the real "
            "sockets, flies the scenario's waypoints, and writes a run folder with a top view "
            "of the true and estimated paths, a latency breakdown, the logs and a summary. "
            "Exits non-zero on a collision, a crash, or a mission that did not complete.",
            width=78,
        ),
    )
    demo.add_argument(
        "--scenario",
        default=DEMO_SCENARIO,
        help=f"a scenario name or JSON file ({DEMO_SCENARIO}: the paper's A to B with the large "
        "obstacle head-on; 'slalom': two waypoints past two obstacles)",
    )
    demo.add_argument(
        "--detector",
        default="model",
        help="'model' (the shipped ONNX model, default), 'oracle' (the renderer's truth: "
        "perfect perception, the ablation), or an ONNX file",
    )
    _add_planner_options(demo, DEMO_MARGIN_PX)
    demo.add_argument("--format", choices=["raw", "jpeg"], default="raw", help="deck stream")
    demo.add_argument("--seed", type=int, default=0, help="random seed of the world (0)")
    demo.add_argument("--runs", type=Path, default=Path("runs"), help="run folders root (runs)")
    demo.add_argument("-v", "--verbose", action="store_true", help="log everything")
    _add_firmware_options(demo)
    _add_view_options(demo)
    demo.set_defaults(func=_cmd_demo)

    sim = sub.add_parser(
        "sim",
        help="run the simulated drone and AI-deck for an OCU to fly (nanonav fly)",
        description=textwrap.fill(
            "Serves a simulated Crazyflie that runs the onboard C behind cflib's udp:// "
            "driver, and a simulated AI-deck streaming rendered frames over CPX/TCP with the "
            "paper's timing, until Ctrl-C. Fly it with the printed nanonav fly command.",
            width=78,
        ),
    )
    sim.add_argument("--scenario", default="paper", help="scenario name or JSON file (paper)")
    sim.add_argument("--format", choices=["raw", "jpeg"], default="raw", help="deck stream")
    sim.add_argument("--host", default="127.0.0.1", help="address to serve on (127.0.0.1)")
    sim.add_argument("--deck-port", type=int, default=5000, help="AI-deck TCP port (5000)")
    sim.add_argument("--radio-port", type=int, default=19850, help="radio UDP port (19850)")
    _add_planner_options(sim, paper_margin_px)
    sim.add_argument("--loss", type=float, default=0.0, help="radio packet loss, 0..1 (0)")
    sim.add_argument("--latency-ms", type=float, default=0.0, help="radio latency, ms (0)")
    sim.add_argument("--seed", type=int, default=0)
    sim.add_argument("--runs", type=Path, default=Path("runs"), help="run folders root (runs)")
    sim.add_argument("-v", "--verbose", action="store_true")
    _add_firmware_options(sim)
    sim.set_defaults(func=_cmd_sim)

    exp = sub.add_parser(
        "experiment",
        help="reproduce the paper's flight experiment in the simulator (lockstep)",
        description=textwrap.fill(
            "Flies the paper's experiment (Sec. IV-C): obstacles short and large, k_vel in "
            "{0.5, 0.7, 1, 1.5, 2}, N runs each, in the deterministic lockstep simulator, "
            "and prints success rate, completion time and path length beside the paper's.",
            width=78,
        ),
    )
    exp.add_argument("name", choices=["paper"], help="the experiment")
    exp.add_argument("--runs", type=positive_int, default=5, help="runs per cell (5)")
    exp.add_argument("--format", choices=["raw", "jpeg"], default="raw", help="link timing")
    exp.add_argument(
        "--detector",
        default="model",
        help="'model' (the shipped ONNX model, default), 'oracle' (the renderer's truth: "
        "perfect perception, the ablation), or an ONNX model file",
    )
    # The paper's experiment as it was by default; it sweeps k_vel itself.
    _add_planner_options(exp, paper_margin_px, default="paper", k_vel=False)
    exp.add_argument("--oracle-noise", type=float, default=0.0, help="oracle box jitter, px")
    exp.add_argument("--oracle-miss", type=float, default=0.0, help="oracle miss rate, 0..1")
    exp.add_argument("--seed", type=int, default=0, help="first run's seed (0)")
    _add_param_option(exp)
    exp.add_argument(
        "--out", type=Path, default=Path("runs/experiment-paper"), help="results folder"
    )
    exp.set_defaults(func=_cmd_experiment)

    bn = sub.add_parser(
        "bench",
        help="the navigation benchmark: seeded scenario families flown in lockstep",
        description=textwrap.fill(
            "Generates scenarios of each family from seeds (see --list) and flies them in "
            "the deterministic lockstep simulator, spread over processes; prints outcomes "
            "per planner and family, and per passage (the narrowest gap, m, on a scenario's "
            "widest way to its waypoints), each success rate with its 95 % interval "
            "(Wilson's: 20 of 20 flights only say 84-100 %), and writes results.json (a "
            "header with the configs, then one record per flight), table.md and plots.",
            width=78,
        ),
    )
    bn.add_argument(
        "--scenario",
        action="append",
        help="also fly this scenario name or JSON file (repeatable; alone: no families)",
    )
    bn.add_argument("--family", action="append", help="a family to fly (repeatable; default: all)")
    bn.add_argument(
        "--planner",
        action="append",
        metavar="NAME",
        help="the onboard planner: 'paper' (the paper's, default) or 'guard'; repeat it "
        "(--planner paper --planner guard) to fly each on the same scenarios and seeds: "
        "every record names its planner, and the table compares their completion times",
    )
    bn.add_argument(
        "--detector",
        default="oracle",
        help="'oracle' (the renderer's truth, default), 'model' (the shipped ONNX model), "
        "or an ONNX model file",
    )
    bn.add_argument(
        "--oracle-noise",
        type=nonnegative_float,
        default=0.0,
        metavar="PX",
        help="oracle only: sd of each box edge's jitter, px (0)",
    )
    bn.add_argument(
        "--oracle-miss",
        type=_probability,
        default=0.0,
        metavar="P",
        help="oracle only: probability that a visible obstacle goes unreported (0)",
    )
    bn.add_argument(
        "--false-alarms",
        type=_probability,
        default=0.0,
        metavar="P",
        help="oracle only: probability per frame of one spurious box, placed at random (0)",
    )
    bn.add_argument(
        "--deck-stall",
        type=_stall_range,
        default=None,
        metavar="MIN-MAX",
        help="one AI-deck outage per flight (any detector), from the first tick the "
        "planner reports risk > 0; its length drawn per scenario and seed uniformly in "
        "MIN-MAX seconds (e.g. 0.5-2; 1-1 for exactly 1 s)",
    )
    bn.add_argument(
        "--no-fence",
        action="store_true",
        help="the guard flies without the room as its flight area (by default it keeps "
        "0.2 m inside the walls: ocu.sim.world.FENCE_INSET_M) and without keep-outs",
    )
    bn.add_argument(
        "--no-keepouts",
        action="store_true",
        help="the guard keeps to the room but is not told of its furniture (by default "
        "each piece, grown by 0.2 m, is a keep-out box: ocu.sim.world.keepouts_of)",
    )
    bn.add_argument("--format", choices=["raw", "jpeg"], default="raw", help="link timing")
    bn.add_argument("--k-vel", type=float, default=1.5, help="repulsion strength (1.5)")
    bn.add_argument(
        "--margin-px",
        type=_margin,
        default=None,
        help=f"the paper planner's box inflation on each side, px ({paper_margin_px:g}, the "
        "paper's); the guard inflates in metres and takes none",
    )
    _add_param_option(bn)
    bn.add_argument("--runs", type=positive_int, default=20, help="seeds per family (20)")
    bn.add_argument("--seed", type=int, default=0, help="first seed (0)")
    bn.add_argument(
        "--jobs", type=positive_int, default=None, help="worker processes (the CPU count)"
    )
    bn.add_argument("--out", type=Path, default=Path("runs/bench"), help="results folder")
    bn.add_argument("--list", action="store_true", help="list the families and exit")
    bn.set_defaults(func=_cmd_bench)

    ds = sub.add_parser(
        "dataset",
        help="generate a synthetic COCO dataset of the four obstacle classes",
        description="Renders frames with the simulator's camera and writes COCO JSON + PNGs.",
    )
    ds.add_argument("--out", type=Path, required=True, help="output folder")
    ds.add_argument("--n", type=int, default=1000, help="images (1000)")
    ds.add_argument("--seed", type=int, default=0, help="base seed (0)")
    ds.add_argument("--split", default="train", help="split name for one split (train)")
    ds.add_argument("--splits", action="store_true", help="write train/val/test 80/10/10")
    ds.add_argument("--workers", type=int, default=1, help="rendering processes (1)")
    ds.add_argument(
        "--no-randomise",
        action="store_true",
        help="no domain randomisation: the project's look only, the frames of the generator "
        "before randomisation existed, byte for byte",
    )
    ds.add_argument(
        "--randomise-family",
        action="append",
        default=[],
        metavar="NAME",
        help="draw only this appearance family (repeatable; default all of project, flat, "
        "textured, dark): project = the renderer's own look, flat = flat-shaded boxes and "
        "plain floors and walls, textured = noisy, taped or printed boxes and blotchy rooms, "
        "dark = dim light, low exposure, strong read noise",
    )
    ds.add_argument(
        "--hold-out",
        action="append",
        default=[],
        metavar="NAME",
        help="never draw this appearance family (repeatable), to evaluate on it later",
    )
    ds.add_argument(
        "--flights",
        type=int,
        default=0,
        metavar="RUNS",
        help="instead: the frames of RUNS simulated flights per (class, k_vel) of the paper's "
        "experiment, in flight order (for flight mAP and window mAP)",
    )
    ds.set_defaults(func=_cmd_dataset)

    for name, (_, help_text) in DELEGATED.items():
        sub.add_parser(name, help=help_text, add_help=False)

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
            "  nanonav fly --waypoints '4,0'\n"
            "  nanonav fly --deck 127.0.0.1:5000 --radio udp://127.0.0.1:19850 "
            "--model mine.onnx --waypoints '2,0; 4,0'"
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
    fly.add_argument(
        "--model",
        type=Path,
        default=DEFAULT_MODEL,
        help="the detector, an ONNX model file (default: the shipped ocu/models/detector.onnx)",
    )
    fly.add_argument(
        "--waypoints",
        default="4,0",
        help="the plan, 'x,y; x,y' in metres from the take-off point, x forward (default '4,0')",
    )
    fly.add_argument(
        "--area",
        type=positive_float,
        default=DEFAULT_FLIGHT_AREA_M,
        metavar="HALF_EXTENT_M",
        help="refuse waypoints farther than this from the take-off point in x or y, m "
        f"(default {DEFAULT_FLIGHT_AREA_M:g}, the drone's own flight area)",
    )
    fly.add_argument(
        "--height",
        type=_height,
        default=0.0,
        help="flight height in m (default 0: the drone's own, 0.3)",
    )
    fly.add_argument(
        "--flight-timeout",
        type=positive_float,
        default=120.0,
        help="seconds from start to the final waypoint before landing anyway (120)",
    )
    fly.add_argument(
        "--batch",
        action="store_true",
        help="run the frames that several drones have waiting in one inference call "
        "(off: on a laptop CPU one call per frame has the lower latency; "
        "docs/performance.md)",
    )
    fly.add_argument(
        "--deck-timeout",
        type=positive_float,
        default=DEFAULT_DECK_TIMEOUT_S,
        help="seconds for each deck's frames to come and detections to go out before the "
        f"flight is given up; no drone takes off blind ({DEFAULT_DECK_TIMEOUT_S:g})",
    )
    fly.add_argument(
        "--planner",
        choices=["guard", "paper"],
        default=DEFAULT_PLANNER,
        help=f"the planner mode the drones fly, their nanonav.mode param ({DEFAULT_PLANNER}, "
        "the app's default): it picks which box of a frame goes up, each obstacle in turn "
        "for the guard, the highest score (the paper's Algorithm 1) for the paper's",
    )
    fly.add_argument("--bayer", action="store_true", help="the camera is the colour module")
    fly.add_argument("--runs", type=Path, default=Path("runs"), help="where run folders go (runs)")
    fly.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    _add_view_options(fly)
    fly.set_defaults(func=_cmd_fly)

    view = sub.add_parser(
        "view",
        help="replay a run folder in the live view's page, with a timeline",
        description=textwrap.fill(
            "Serves the live view's page for a run folder of nanonav fly or nanonav demo: "
            "its frames (if recorded with --record-frames), boxes, planner telemetry, "
            "events and paths, with a timeline to scrub and play. Read-only.",
            width=78,
        ),
    )
    view.add_argument("run_dir", type=Path, metavar="RUN_DIR", help="a run folder")
    view.add_argument(
        "--bind",
        type=_view_address,
        default=("127.0.0.1", 8765),
        metavar="HOST:PORT",
        help="where to serve the page (127.0.0.1:8765; another address than loopback needs "
        "the token printed with the URL)",
    )
    view.set_defaults(func=_cmd_view)
    return parser


#: Commands whose own parsers live with the detector's training code; they
#: import PyTorch, so they are only loaded when asked for.
DELEGATED = {
    "train": ("ocu.train.train", "train the obstacle detector (PyTorch; the [train] extra)"),
    "export": ("ocu.train.export", "export a trained checkpoint to the OCU's ONNX model"),
    "eval": ("ocu.train.evaluate", "COCO mAP, recall and window mAP of a model on a dataset"),
    "quantise": ("ocu.train.quantise", "static int8 quantisation of the ONNX model (ONNX Runtime)"),
    "record": ("ocu.train.record", "save frames from a live deck stream for labelling"),
}


def _delegate(name: str, argv: list[str]) -> int:
    import importlib

    module_name, _ = DELEGATED[name]
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        print(f"nanonav {name}: {exc}; install the training extra: pip install -e '.[train]'")
        return 2
    sys.argv[0] = f"nanonav {name}"
    return int(module.cli(argv))


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv and argv[0] in DELEGATED:
        return _delegate(argv[0], argv[1:])
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
