"""Bounded fuzz of the command line's argument checking.

Random option lists for fly, record, demo, sim, experiment and eval go into
``ocu.cli.main`` with everything that would fly, connect, build or compute
replaced by a stand-in that raises ``Accepted``. Every outcome must be either
``Accepted`` (the arguments got through) or exit status 2 with one line that
says why: never another exception, never a traceback.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ocu.cli import main

pytestmark = pytest.mark.unit

EXAMPLES = int(__import__("os").environ.get("CLI_FUZZ_EXAMPLES", "300"))


class Accepted(Exception):
    """The command got past its checks: it would run now."""


def _refuse(*args: Any, **kwargs: Any) -> Any:
    raise Accepted


async def _refuse_async(*args: Any, **kwargs: Any) -> Any:
    raise Accepted


class _StubDetector:
    """OnnxDetector without ONNX Runtime: a missing file is refused as the real one does."""

    name = "stub"

    def __init__(self, path: Any) -> None:
        from ocu.detector import DetectorError

        if not Path(path).is_file():
            raise DetectorError(f"model file not found: {path}")

    @classmethod
    def for_flight(cls, path: Any) -> _StubDetector:
        return cls(path)


def _probe_runlog(root: Any, name: str, **kwargs: Any) -> Any:
    # The real RunLog.create makes the folder; so does this, then stops.
    (Path(root) / name).mkdir(parents=True, exist_ok=True)
    raise Accepted


# Printable text only: a shell passes control characters rarely, and argparse
# itself echoes an unknown argument as it is (a newline in one would be two lines).
_TEXT = st.text(
    st.characters(blacklist_categories=("Cc", "Cs"), blacklist_characters="\x00"), max_size=12
)
_NUMBERS = st.one_of(
    st.sampled_from(["nan", "inf", "-inf", "-1", "0", "0.0", "-0", "0.5", "1", "2", "1e9", "1e-9"]),
    st.integers(-(10**6), 10**6).map(str),
    st.floats(allow_nan=True, allow_infinity=True).map(str),
    _TEXT,
)
_INTS = st.one_of(
    st.sampled_from(["-1", "0", "1", "65535", "65536", "99999", "1.5", "x"]),
    st.integers(-(10**9), 10**9).map(str),
    _TEXT,
)
_PATHS = st.one_of(
    st.sampled_from(
        ["out", "afile", "dir", "model.onnx", "missing/deep", "/proc/nope", ".", "afile/x"]
    ),
    _TEXT,
)
_HOSTPORTS = st.one_of(
    st.sampled_from(["127.0.0.1:5000", "h:0", "h:99999", ":5", "h:", "h:x", "[::1]:5000"]),
    _TEXT,
)
_URIS = st.one_of(
    st.sampled_from(
        [
            "radio://0/80/2M/E7E7E7E7E7",
            "udp://127.0.0.1:19850",
            "udp://127.0.0.1",
            "udp://h:99999",
            "http://x",
            "usb://0",
            "foo",
        ]
    ),
    _TEXT,
)
_WAYPOINTS = st.one_of(
    st.lists(st.tuples(_NUMBERS, _NUMBERS), max_size=4).map(
        lambda ps: "; ".join(f"{x},{y}" for x, y in ps)
    ),
    _TEXT,
)
_FORMATS = st.one_of(st.sampled_from(["raw", "jpeg"]), _TEXT)
_FLAG = st.just(None)
_PLANNERS = st.one_of(st.sampled_from(["guard", "paper"]), _TEXT)

COMMANDS: dict[str, dict[str, st.SearchStrategy[Any]]] = {
    "fly": {
        "--deck": _HOSTPORTS,
        "--radio": _URIS,
        "--model": _PATHS,
        "--waypoints": _WAYPOINTS,
        "--height": _NUMBERS,
        "--flight-timeout": _NUMBERS,
        "--deck-timeout": _NUMBERS,
        "--area": _NUMBERS,
        "--runs": _PATHS,
        "--bayer": _FLAG,
        "--planner": _PLANNERS,
    },
    "record": {
        "": _PATHS,  # the positional OUT_DIR
        "--deck": _HOSTPORTS,
        "--host": _TEXT,
        "--port": _INTS,
        "--frames": _INTS,
        "--every": _INTS,
        "--duration": _NUMBERS,
        "--connect-timeout": _NUMBERS,
        "--prefix": _TEXT,
        "--split": _PATHS,
        "--seed": _INTS,
        "--fractions": st.lists(_NUMBERS, min_size=3, max_size=3),
        "--bayer": _FLAG,
    },
    "demo": {
        "--scenario": st.one_of(st.sampled_from(["slalom", "paper"]), _PATHS),
        "--detector": st.one_of(st.sampled_from(["model", "oracle"]), _PATHS),
        "--margin-px": _NUMBERS,
        "--planner": _PLANNERS,
        "--format": _FORMATS,
        "--k-vel": _NUMBERS,
        "--seed": _INTS,
        "--runs": _PATHS,
        "--firmware": _FLAG,
        "--cf2": _PATHS,
    },
    "sim": {
        "--scenario": st.one_of(st.sampled_from(["slalom", "paper"]), _PATHS),
        "--format": _FORMATS,
        "--host": _TEXT,
        "--deck-port": _INTS,
        "--radio-port": _INTS,
        "--k-vel": _NUMBERS,
        "--margin-px": _NUMBERS,
        "--planner": _PLANNERS,
        "--loss": _NUMBERS,
        "--latency-ms": _NUMBERS,
        "--seed": _INTS,
        "--runs": _PATHS,
        "--firmware": _FLAG,
        "--cf2": _PATHS,
    },
    "experiment": {
        "": st.one_of(st.just("paper"), _TEXT),
        "--runs": _INTS,
        "--format": _FORMATS,
        "--detector": st.one_of(st.sampled_from(["model", "oracle"]), _PATHS),
        "--margin-px": _NUMBERS,
        "--planner": _PLANNERS,
        "--oracle-noise": _NUMBERS,
        "--oracle-miss": _NUMBERS,
        "--seed": _INTS,
        "--out": _PATHS,
    },
    "eval": {
        "": _PATHS,
        "--model": _PATHS,
        "--jpeg-quality": _INTS,
        "--window": _INTS,
        "--out-dir": _PATHS,
    },
}


@st.composite
def command_lines(draw: st.DrawFn) -> list[str]:
    command = draw(st.sampled_from(sorted(COMMANDS)))
    options = COMMANDS[command]
    chosen = draw(st.lists(st.sampled_from(sorted(options)), max_size=5))
    argv = [command]
    for name in chosen:
        value = draw(options[name])
        argv += [] if name == "" else [name]
        if isinstance(value, list):
            argv += value
        elif value is not None:
            argv.append(value)
    return argv


def _problem_lines(out: str) -> list[str]:
    """The lines that explain a refusal; argparse's usage block comes before
    its one error line."""
    return [
        line for line in out.splitlines() if line.strip() and not line.startswith(("usage:", " "))
    ]


@pytest.fixture
def sandbox(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    import ocu.deck
    import ocu.detector
    import ocu.server
    import ocu.sim.demo
    import ocu.sim.experiment
    import ocu.sim.fil.build
    import ocu.sim.fil.runtime
    import ocu.sim.runtime
    import ocu.telemetry
    import ocu.train.evaluate

    monkeypatch.chdir(tmp_path)
    (tmp_path / "afile").write_text("")
    (tmp_path / "dir").mkdir()
    (tmp_path / "model.onnx").write_bytes(b"not onnx")
    monkeypatch.setattr(sys, "argv", ["nanonav"])
    monkeypatch.setattr(ocu.server, "fly", _refuse_async)
    monkeypatch.setattr(ocu.telemetry.RunLog, "create", _probe_runlog)
    monkeypatch.setattr(ocu.detector, "OnnxDetector", _StubDetector)
    monkeypatch.setattr(ocu.deck, "DeckClient", _refuse)
    monkeypatch.setattr(ocu.sim.demo, "run_demo", _refuse_async)
    monkeypatch.setattr(ocu.sim.fil.build, "build_cf2", _refuse)
    monkeypatch.setattr(ocu.sim.fil.runtime, "FilBackend", _refuse)
    monkeypatch.setattr(ocu.sim.runtime, "SimRuntime", _refuse)
    monkeypatch.setattr(ocu.sim.experiment, "run_experiment", _refuse)
    monkeypatch.setattr(ocu.train.evaluate, "evaluate_folder", _refuse)
    return tmp_path


def test_random_arguments_are_accepted_or_refused_in_one_line(sandbox, capsys) -> None:
    counts = {"accepted": 0, "refused": 0}
    start = time.monotonic()

    @settings(
        max_examples=EXAMPLES,
        deadline=None,
        database=None,
        suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
    )
    @given(argv=command_lines())
    def check(argv: list[str]) -> None:
        capsys.readouterr()
        try:
            code = main(argv)
        except Accepted:
            counts["accepted"] += 1
            return
        except SystemExit as exc:  # argparse's refusals
            code = exc.code
        out = capsys.readouterr()
        text = out.out + out.err
        assert "Traceback" not in text, (argv, text)
        assert code == 2, (argv, code, text)
        assert len(_problem_lines(text)) == 1, (argv, text)
        counts["refused"] += 1

    check()
    elapsed = time.monotonic() - start
    with capsys.disabled():
        print(
            f"\nCLI fuzz: {sum(counts.values())} argument lists in {elapsed:.1f} s, "
            f"{counts['accepted']} accepted, {counts['refused']} refused in one line"
        )
    assert elapsed < 20.0
    assert counts["accepted"] and counts["refused"]  # both sides were reached
