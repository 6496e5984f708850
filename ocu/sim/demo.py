"""`nanonav demo`: the simulator and the OCU together, in real time, over the
real sockets (CPX over TCP for the camera, cflib's udp:// for the radio).

The OCU cannot tell the simulated drone from a real one: it runs the same
`ocu.server.fly` as `nanonav fly`. Afterwards the run folder holds the OCU's
logs (frames, pose, events, summary), a top view of the true and estimated
paths, a latency breakdown and a one-screen summary.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ocu.cpx import Frame, FrameFormat
from ocu.crtp_udp import Impairment
from ocu.detector import Detector
from ocu.firmware import PlannerMode, planner_mode
from ocu.mission import MissionTimeouts
from ocu.server import DroneSpec, FlightReport, fly
from ocu.sim.oracle import OracleDetector, OracleErrors
from ocu.sim.report import footprint_corners, plot_firmware_log, plot_latency, plot_topview
from ocu.sim.runtime import SimConfig, SimOutcome, SimRuntime
from ocu.sim.world import Scenario
from ocu.telemetry import EventKind, RunLog, format_summary, load_jsonl

if TYPE_CHECKING:
    from ocu.view.live import LiveHub

log = logging.getLogger(__name__)

#: After the mission ends, how long the simulator may take to settle on the floor.
LANDING_GRACE_S = 5.0
#: After a crash, how long the OCU may take to end the mission on its own.
CRASH_GRACE_S = 5.0


@dataclass
class DemoResult:
    folder: Path
    outcome: SimOutcome
    report: FlightReport
    detector: str

    @property
    def ok(self) -> bool:
        o = self.outcome
        return self.report.completed and not o.collided and not o.crashed and o.landed


def oracle_for(runtime: SimRuntime, errors: OracleErrors | None = None, seed: int = 0):
    """The oracle detector that reads the simulated deck's truth of each frame."""
    return OracleDetector(runtime.deck.boxes_for, errors or OracleErrors(), seed=seed)


async def run_demo(
    scenario: Scenario,
    detector: Detector | None = None,
    *,
    planner: str = "guard",
    k_vel: float = 1.5,
    margin_px: float | None = None,
    fmt: FrameFormat = FrameFormat.RAW,
    seed: int = 0,
    runs_root: Path = Path("runs"),
    name: str = "demo",
    timeouts: MissionTimeouts | None = None,
    firmware: Path | None = None,
    radio_loss: float = 0.0,
    view: LiveHub | None = None,
    record_frames: bool = False,
    operator_gates: bool = False,
) -> DemoResult:
    """Flies the scenario with the simulator and the OCU in this process.
    ``planner``: the onboard planner's mode, "guard" (default) or "paper";
    ``k_vel`` and ``margin_px`` (the box inflation, None: the paper's 20 px)
    are the paper mode's.
    ``firmware``: a ``cf2`` (ocu.sim.fil.build) to fly the real firmware in the
    loop instead of the kinematic drone; its console goes to the run folder.
    ``radio_loss``: the kinematic drone's radio loses this fraction of the
    packets each way (seeded).
    ``view``: the live view's hub (ocu.view.live), also given the world's
    obstacles and the drone's true position; ``record_frames``: the camera
    frames go to the run folder as JPEG (ocu.view.record), for replay;
    ``operator_gates``: the mission waits for the operator's takeoff and start
    (the live view's controls)."""
    mode = planner_mode(planner)
    if margin_px is not None and mode != PlannerMode.PAPER:
        raise ValueError("margin_px is the paper planner's (the guard inflates in metres)")
    overrides: dict[str, float] = {"mode": int(mode), "k_vel": k_vel}
    if margin_px is not None:
        overrides["margin_px"] = margin_px
    config = SimConfig(
        scenario=scenario,
        fmt=fmt,
        deck_port=0,  # free ports: a demo never collides with a running `nanonav sim`
        radio_port=0,
        seed=seed,
        planner=overrides,
        uplink=Impairment(loss=radio_loss, seed=seed * 2 + 11),
        downlink=Impairment(loss=radio_loss, seed=seed * 2 + 12),
    )
    with RunLog.create(runs_root, name) as runlog:
        backend = None
        if firmware is not None:
            from ocu.sim.fil.runtime import FilBackend

            backend = FilBackend(config, firmware, runlog.folder)
        runtime = SimRuntime(config, backend=backend)
        recorder = None
        if record_frames:
            from ocu.view.live import LiveHub
            from ocu.view.record import FrameRecorder

            view = view or LiveHub()
            recorder = FrameRecorder(runlog.folder)
            view.frame_sink = recorder.offer
        if view is not None:
            _show_world(view, runtime, scenario)
        try:
            await runtime.start()
            report, chosen = await _fly_demo(
                runtime,
                runlog,
                scenario,
                detector,
                seed,
                timeouts,
                mode.name.lower(),
                view,
                operator_gates,
            )
        except BaseException:
            await runtime.stop()
            raise
        finally:
            if recorder is not None:
                recorder.close()
    try:  # after the run log is closed: its files are complete
        outcome = runtime.outcome()
        write_artifacts(runlog.folder, scenario, runtime, outcome, report, chosen)
        return DemoResult(runlog.folder, outcome, report, chosen)
    finally:
        await runtime.stop()


def _show_world(view: LiveHub, runtime: SimRuntime, scenario: Scenario) -> None:
    """The live view's top view of the simulation: obstacles and the truth."""

    def truth() -> tuple[float, float]:
        t = runtime.drone.truth()
        return t.x, t.y

    view.set_world(0, [footprint_corners(fp) for fp in scenario.footprints()], truth)


async def _fly_demo(
    runtime: SimRuntime,
    runlog: RunLog,
    scenario: Scenario,
    detector: Detector | None,
    seed: int,
    timeouts: MissionTimeouts | None,
    planner_name: str,
    view: LiveHub | None = None,
    operator_gates: bool = False,
) -> tuple[FlightReport, str]:
    """The OCU's flight against the running simulator; (report, detector name)."""
    chosen = detector or oracle_for(runtime, seed=seed)

    def capture_time(frame: Frame) -> float | None:
        truth = runtime.deck.truth_for(frame.to_gray())
        t0 = runtime.t0
        return None if truth is None or t0 is None else t0 + truth.capture_s

    host, port = runtime.deck_address
    folder = runlog.folder
    margin = runtime.config.planner_config().margin_px if planner_name == "paper" else None
    flight = asyncio.ensure_future(
        fly(
            [DroneSpec(host, port, runtime.radio_uri, planner=planner_name, margin_px=margin)],
            chosen,
            list(scenario.waypoints),
            runlog=runlog,
            timeouts=timeouts,
            capture_time=capture_time,
            view=view,
            operator_gates=operator_gates,
        )
    )
    crashed_at: float | None = None
    loop = asyncio.get_running_loop()
    while not flight.done():
        await asyncio.wait({flight}, timeout=0.1)
        if crashed_at is None and runtime.outcome().crashed:
            crashed_at = loop.time()
        if crashed_at is not None and loop.time() - crashed_at > CRASH_GRACE_S:
            # The drone reports a crash and the OCU ends the mission on it;
            # should that fail, the simulator knows and need not wait for
            # the mission's flight timeout.
            runlog.event(EventKind.ERROR, "the simulated drone crashed", 0)
            flight.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await flight
    report = flight.result() if not flight.cancelled() else FlightReport(folder=folder)
    deadline = loop.time() + LANDING_GRACE_S
    while not runtime.finished and loop.time() < deadline:
        await asyncio.sleep(0.05)
    return report, chosen.name


def write_artifacts(
    folder: Path,
    scenario: Scenario,
    runtime: SimRuntime,
    outcome: SimOutcome,
    report: FlightReport,
    detector: str,
) -> None:
    truth = [(s.truth.x, s.truth.y) for s in runtime.drone.history]
    estimate = [(s.estimate.x, s.estimate.y) for s in runtime.drone.history]
    hit = (outcome.collision.x, outcome.collision.y) if outcome.collision else None
    plot_topview(
        scenario,
        truth,
        estimate,
        folder / "topview.png",
        title=f"{scenario.name}: {runtime.backend.description} ({detector} detector)",
        collision=hit,
    )
    frames = load_jsonl(folder / "frames.jsonl") if (folder / "frames.jsonl").exists() else []
    plot_latency(frames, folder / "latency.png")
    if (folder / "firmware_log.csv").is_file():
        plot_firmware_log(folder / "firmware_log.csv", folder / "firmware.png")
    (folder / "outcome.json").write_text(json.dumps(_jsonable(asdict(outcome)), indent=1))
    write_world(folder, scenario, runtime)
    (folder / "summary.txt").write_text(summary_text(scenario, outcome, report, detector) + "\n")


#: The true path in world.json: one sample in this many of the drone's
#: history (10 Hz: every 10th control tick).
WORLD_TRUTH_STEP = 1


def write_world(folder: Path, scenario: Scenario, runtime: SimRuntime) -> None:
    """world.json: what `nanonav view` needs of the simulation to draw a run's
    top view (obstacles, true path on the OCU's monotonic clock) and its
    frames (the planner and its box margin)."""
    cfg = runtime.config.planner_config()
    paper = cfg.mode == PlannerMode.PAPER
    t0 = runtime.t0 or 0.0
    history = runtime.drone.history
    world = {
        "scenario": scenario.name,
        "planner": "paper" if paper else "guard",
        "margin_px": cfg.margin_px if paper else None,
        "start": list(scenario.start[:2]),
        "waypoints": [list(w) for w in scenario.waypoints],
        "obstacles": [[list(c) for c in footprint_corners(fp)] for fp in scenario.footprints()],
        "truth": [
            [round(t0 + s.t, 4), round(s.truth.x, 4), round(s.truth.y, 4)]
            for s in history[::WORLD_TRUTH_STEP]
        ],
    }
    (folder / "world.json").write_text(json.dumps(_jsonable(world)) + "\n")


def summary_text(
    scenario: Scenario, outcome: SimOutcome, report: FlightReport, detector: str
) -> str:
    o = outcome
    drone = report.drones[0] if report.drones else None
    result = drone.result if drone else None
    lines = [
        f"scenario {scenario.name}: A={tuple(scenario.start[:2])} -> "
        f"{' -> '.join(str(tuple(w)) for w in scenario.waypoints)}, detector {detector}",
        "mission: "
        + ("completed" if result and result.completed else f"ABORTED: {result and result.aborted}"),
        f"reached the final waypoint: {'yes' if o.reached_final else 'NO'}; landed: "
        f"{'yes' if o.landed else 'NO'}; collision: "
        f"{f'YES ({o.collision.what})' if o.collision else 'no'}"
        f"{'; CRASHED: ' + str(o.crash_reason) if o.crashed else ''}",
        f"completion {o.completion_s or 0:.2f} s, true path {o.path_length_m:.2f} m, "
        f"final distance to B {o.final_distance_m:.3f} m, closest approach "
        f"{o.min_clearance_m if math.isfinite(o.min_clearance_m) else float('nan'):.3f} m, "
        f"estimate drift {o.estimate_error_m:.3f} m",
    ]
    if report.summary is not None:
        lines.append(format_summary(report.summary))
    return "\n".join(lines)


def _jsonable(v: Any) -> Any:
    if isinstance(v, dict):
        return {k: _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v
