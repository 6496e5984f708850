"""The nanonav command line: help, clear errors, and the simulator serving."""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time

import pytest

from ocu.cli import main

pytestmark = pytest.mark.unit


@pytest.mark.parametrize(
    "command", ["demo", "sim", "fly", "experiment", "dataset", "train", "export", "eval", "record"]
)
def test_every_command_explains_itself(command, capsys):
    with pytest.raises(SystemExit) as exc:
        main([command, "--help"])
    assert exc.value.code == 0
    assert len(capsys.readouterr().out) > 200


def test_no_command_prints_help(capsys):
    assert main([]) == 2
    assert "demo" in capsys.readouterr().out


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["fly", "--waypoints", "4;0"], "is not 'x,y'"),
        (["fly", "--deck", "a:1", "--deck", "b:2"], "in pairs"),
        (["fly", "--deck", "host:99999", "--model", "x.onnx"], "HOST:PORT"),
        (["fly", "--model", "does-not-exist.onnx"], "not found"),
        (["demo", "--scenario", "no-such-scenario"], "no-such-scenario"),
        (["demo", "--margin-px", "30"], "the paper planner's"),
        (["demo", "--planner", "guard", "--margin-px", "30"], "the paper planner's"),
        (["experiment", "paper", "--planner", "guard", "--margin-px", "30"], "paper planner's"),
        (["experiment", "paper", "--param", "k_vel=1"], "use its own option"),
        (["experiment", "paper", "--param", "mode=1"], "use its own option"),
        (["experiment", "paper", "--param", "speed=1"], "unknown planner parameter 'speed'"),
        (
            ["experiment", "paper", "--param", "v_max=1", "--param", "v_max=2"],
            "sets a parameter twice",
        ),
        (
            ["experiment", "paper", "--planner", "guard", "--param", "new_score=1.5"],
            "the planner refuses new_score=1.5",
        ),
    ],
)
def test_bad_input_is_a_clear_error(argv, message, capsys):
    assert main(argv) == 2
    assert message in capsys.readouterr().out


def test_experiment_flies_with_the_params_set(monkeypatch, tmp_path, capsys):
    """--param reaches the flights' planner configuration, checked and typed."""
    from ocu.sim import experiment as ex

    seen = {}

    def fake_run(*, base, **kwargs):
        seen.update(dict(base.planner))
        return []

    monkeypatch.setattr(ex, "run_experiment", fake_run)
    monkeypatch.setattr(ex, "summarize", lambda records: [])
    monkeypatch.setattr(ex, "format_table", lambda cells, title: title)
    monkeypatch.setattr(ex, "save", lambda records, out: None)
    argv = ["experiment", "paper", "--planner", "guard", "--detector", "oracle"]
    argv += ["--param", "clearance_m=0.3", "--param", "memory_ms=20000", "--out", str(tmp_path)]
    assert main(argv) == 0
    assert seen["clearance_m"] == 0.3
    assert seen["memory_ms"] == 20000 and isinstance(seen["memory_ms"], int)
    assert "with clearance_m 0.3, memory_ms 20000" in capsys.readouterr().out


@pytest.mark.parametrize("value", ["-1", "1e9", "nan", "wide"])
@pytest.mark.parametrize("command", ["demo", "sim", "experiment"])
def test_a_bad_margin_is_refused_before_anything_runs(command, value, capsys):
    argv = [command, "--planner", "paper", "--margin-px", value]
    argv += ["paper"] if command == "experiment" else []
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    assert "--margin-px" in capsys.readouterr().err


@pytest.mark.integration
@pytest.mark.timeout(60)
def test_sim_serves_a_deck_stream_until_interrupted():
    proc = subprocess.Popen(
        [sys.executable, "-m", "ocu.cli", "sim", "--deck-port", "0", "--radio-port", "0"],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
        # Ctrl-C as a terminal delivers it: a test run started in the background
        # (`nohup ... &`) ignores SIGINT, and its children would inherit that.
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    try:
        port = None
        deadline = time.monotonic() + 30
        while port is None and time.monotonic() < deadline:
            line = proc.stdout.readline()
            m = re.search(r"AI-deck \(CPX over TCP\): [\d.]+:(\d+)", line)
            if m:
                port = int(m.group(1))
        assert port, "the simulator did not print its deck address"
        # Drain its output from here on: a full pipe would block the simulator
        # (a loaded machine makes it log more), and the lines explain a failure.
        rest: list[str] = []
        drain = threading.Thread(target=lambda: rest.extend(proc.stdout), daemon=True)
        drain.start()
        with socket.create_connection(("127.0.0.1", port), timeout=5) as s:
            s.settimeout(5)
            head = b""
            while len(head) < 5:
                head += s.recv(5 - len(head))
        assert head == bytes([0x0D, 0x00, 0x63, 0x05, 0xBC])  # the deck's image header
        proc.send_signal(signal.SIGINT)
        try:
            status = proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            raise AssertionError("no exit 30 s after SIGINT:\n" + "".join(rest[-40:])) from None
        assert status == 0, "".join(rest[-40:])
    finally:
        if proc.poll() is None:
            proc.kill()


def _problem_lines(out: str) -> list[str]:
    """The lines that explain a refusal: argparse's usage block (which comes
    before its one error line) and the run folder's address are not one."""
    return [
        line
        for line in out.splitlines()
        if line.strip() and not line.startswith(("usage:", " ", "run folder:"))
    ]


# (argv, exit status, words the one line must contain); {tmp} is a fresh folder
# holding a plain file "afile".
BAD_INPUT = [
    (["fly", "--radio", "foo"], 2, "'foo'"),
    (["fly", "--radio", "http://x"], 2, "http://x"),
    (["fly", "--radio", "udp://127.0.0.1:99999"], 2, "udp://127.0.0.1:99999"),
    (["fly", "--radio", "udp://127.0.0.1"], 2, "udp://127.0.0.1"),
    (["fly", "--waypoints", "nan,0"], 2, "nan,0"),
    (["fly", "--waypoints", "4,0; inf,0"], 2, "inf,0"),
    (["fly", "--waypoints", "4,0; 60,0"], 2, "outside"),
    (["fly", "--waypoints", "4,0", "--area", "-1"], 2, "--area"),
    (["fly", "--height", "nan"], 2, "--height"),
    (["fly", "--height", "5"], 2, "--height"),
    (["fly", "--height", "-1"], 2, "--height"),
    (["fly", "--flight-timeout", "-1"], 2, "--flight-timeout"),
    (["fly", "--deck-timeout", "0"], 2, "--deck-timeout"),
    (["fly", "--runs", "{tmp}/afile"], 2, "afile"),
    (["fly", "--runs", "/proc/no-such-dir"], 2, "no-such-dir"),
    (["record", "{tmp}/rec", "--port", "99999"], 2, "--port"),
    (["record", "{tmp}/rec", "--every", "0"], 2, "--every"),
    (["record", "{tmp}/rec", "--frames", "0"], 2, "--frames"),
    (["record", "{tmp}/rec", "--duration", "-1"], 2, "--duration"),
    (["record", "{tmp}/rec", "--connect-timeout", "0"], 2, "--connect-timeout"),
    (["record", "{tmp}/afile"], 2, "afile"),
    (["record", "/proc/no-such-dir"], 2, "no-such-dir"),
    (["record", "--split", "/nonexistent"], 2, "/nonexistent"),
    (["record", "--split", "{tmp}", "--fractions", "0.5", "0.5", "0.5"], 2, "fractions"),
    (["demo", "--detector", "/nonexistent.onnx"], 2, "/nonexistent.onnx"),
    (["experiment", "paper", "--runs", "-1"], 2, "--runs"),
    (["experiment", "paper", "--runs", "0"], 2, "--runs"),
    (["eval", "/nonexistent"], 2, "/nonexistent"),
    # Runtime failures: the input is fine, the world is not.
    (["fly", "--radio", "radio://0/80/2M/E7E7E7E7E7"], 1, "Crazyradio"),
    (["record", "{tmp}/rec", "--deck", "127.0.0.1:9", "--connect-timeout", "0.5"], 1, "no frame"),
]


@pytest.mark.parametrize(
    ("argv", "status", "words"), BAD_INPUT, ids=[" ".join(c[0]) for c in BAD_INPUT]
)
def test_bad_input_is_one_line_never_a_traceback(argv, status, words, tmp_path, capsys):
    (tmp_path / "afile").write_text("")
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    if argv[0] == "fly" and "--runs" not in argv:
        argv += ["--runs", str(tmp_path / "runs")]
    try:
        code = main(argv)
    except SystemExit as exc:  # argparse's refusals
        code = exc.code
    out = capsys.readouterr()
    text = out.out + out.err
    assert "Traceback" not in text
    assert code == status, text
    lines = _problem_lines(text)
    assert len(lines) == 1, text
    assert words in lines[0], text


@pytest.mark.integration
@pytest.mark.timeout(120)
async def test_sigterm_lands_the_drone_and_writes_the_summary(tmp_path):
    """`kill` of `nanonav fly` is an operator stop: the drone lands, the run
    folder is complete, the exit status is 128 + SIGTERM."""
    import asyncio
    import dataclasses
    import json

    from ocu.firmware import State
    from ocu.sim.runtime import SimConfig, SimRuntime
    from ocu.sim.world import paper_scenario

    # The paper's room without its obstacle: a loaded machine may take a while to
    # deliver the signal, and the drone must still be flying (not crashed) when it does.
    clear = dataclasses.replace(paper_scenario(), obstacles=()).validate()
    runtime = SimRuntime(SimConfig(scenario=clear, deck_port=0, radio_port=0))
    async with runtime:
        host, port = runtime.deck_address
        proc = await asyncio.create_subprocess_exec(
            sys.executable,
            *("-m", "ocu.cli", "fly", "--deck", f"{host}:{port}", "--radio", runtime.radio_uri),
            *("--waypoints", "4,0", "--runs", str(tmp_path)),
            stdout=asyncio.subprocess.PIPE,
            stderr=asyncio.subprocess.STDOUT,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )
        try:
            deadline = time.monotonic() + 60
            while runtime.sm.state != State.READY:
                assert time.monotonic() < deadline and proc.returncode is None, "never ready"
                await asyncio.sleep(0.05)
            proc.send_signal(signal.SIGTERM)
            out, _ = await asyncio.wait_for(proc.communicate(), 30)
        finally:
            if proc.returncode is None:
                proc.kill()
                await proc.wait()
        text = out.decode()
        assert proc.returncode == 143, text
        deadline = time.monotonic() + 5
        while runtime.sm.state != State.GROUND or runtime.drone.airborne:
            assert time.monotonic() < deadline, "the drone did not land"
            await asyncio.sleep(0.05)
    assert "Traceback" not in text and "CancelledError" not in text
    (folder,) = tmp_path.iterdir()
    assert (folder / "summary.json").is_file()
    events = [json.loads(line) for line in (folder / "events.jsonl").read_text().splitlines()]
    messages = [e["message"] for e in events]
    assert "mission aborted: operator stop (SIGTERM)" in messages, "\n".join(messages)
    assert "stop" in messages  # the STOP command went out


def test_sim_on_a_port_in_use_is_a_one_line_error(capsys):
    import socket

    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        status = main(["sim", "--deck-port", str(port), "--radio-port", "0"])
    out = capsys.readouterr().out.strip().splitlines()
    assert status == 1
    assert out[-1].startswith("nanonav sim: cannot serve on 127.0.0.1") and "Traceback" not in out
