"""The nanonav command line: help, clear errors, and the simulator serving."""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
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
    ],
)
def test_bad_input_is_a_clear_error(argv, message, capsys):
    assert main(argv) == 2
    assert message in capsys.readouterr().out


@pytest.mark.parametrize("value", ["-1", "1e9", "nan", "wide"])
@pytest.mark.parametrize("command", ["demo", "sim", "experiment"])
def test_a_bad_margin_is_refused_before_anything_runs(command, value, capsys):
    argv = [command, "--margin-px", value] + (["paper"] if command == "experiment" else [])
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
        with socket.create_connection(("127.0.0.1", port), timeout=5) as s:
            s.settimeout(5)
            head = b""
            while len(head) < 5:
                head += s.recv(5 - len(head))
        assert head == bytes([0x0D, 0x00, 0x63, 0x05, 0xBC])  # the deck's image header
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=15) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
