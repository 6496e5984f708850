"""The drone's C as the drone gets it: built with the firmware's flags for the
Cortex-M4, the planner vectors of both modes replayed on an emulated STM32F405
(QEMU netduinoplus2), and fuzzed on the host under ASan and UBSan
(firmware_app/Makefile does the work).

Each test builds into its own temporary folder (BUILD=...), so concurrent
runs never share objects. Without the ARM toolchain or QEMU the tests that
need them are skipped, except when CI=true, where they must run.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from pathlib import Path

import pytest

from tests.conftest import ROOT, VECTORS

FIRMWARE = ROOT / "firmware_app"
# Both planner modes. The guard mode added about 4 KiB of code and 430 B of
# state (its obstacle memory and pose history) to the paper mode's 5.8 KiB and
# 480 B, its keep-out boxes 128 B more of configuration; the STM32F405 has
# 1 MiB of flash and 192 KiB of RAM.
FLASH_BUDGET = 12288  # bytes: planner + state machine + protocol
STATE_BUDGET = 1152  # bytes: sizeof(sm_t), which holds the planner
# Instructions, median: per planner_step (paper mode), and in guard mode per
# planner_tick and per planner_observe.
STEP_BUDGET = 3000
GUARD_VECTORS = ROOT / "tests" / "vectors" / "guard_vectors.json"

# The float functions of <math.h> the core may call (as name without the f).
LIBM = {"sin", "cos", "tan", "asin", "acos", "atan", "atan2", "sqrt", "fmin", "fmax", "fabs"}
LIBM |= {"round", "floor", "ceil", "remainder", "fmod", "hypot", "exp", "log"}

pytestmark = pytest.mark.integration


def _require(*tools: str) -> None:
    missing = [t for t in tools if shutil.which(t) is None]
    if not missing:
        return
    message = (
        f"needs {', '.join(missing)} "
        "(Debian: gcc-arm-none-eabi libnewlib-arm-none-eabi qemu-system-arm)"
    )
    if os.environ.get("CI") == "true":
        pytest.fail(f"CI=true: {message}")
    pytest.skip(message)


def _make(goal: str, build: Path, timeout: float = 600) -> str:
    """Runs one goal of firmware_app/Makefile; returns stdout and stderr."""
    cmd = [
        "make",
        "-C",
        str(FIRMWARE),
        goal,
        f"BUILD={build}",
        f"VECTORS={VECTORS}",
        f"GUARD_VECTORS={GUARD_VECTORS}",
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, check=False)
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, f"{' '.join(cmd)} failed ({proc.returncode}):\n{out[-6000:]}"
    return out


def _number(pattern: str, text: str) -> int:
    match = re.search(pattern, text)
    assert match, f"no match for {pattern!r} in:\n{text[-3000:]}"
    return int(match.group(1))


@pytest.fixture
def build(tmp_path: Path) -> Path:
    return tmp_path / "build"


@pytest.mark.target
def test_core_fits_the_flash_and_ram_budget_with_firmware_flags(build):
    _require("arm-none-eabi-gcc", "arm-none-eabi-size", "arm-none-eabi-nm")
    out = _make("arm", build)
    assert "warning" not in out.lower(), out
    flash = _number(r"nanonav core flash \(text\+data\): (\d+) bytes", out)
    sm_size = _number(r"sizeof\(sm_t\) = (\d+) bytes", out)
    planner_size = _number(r"sizeof\(planner_t\) = (\d+) bytes", out)
    assert 0 < flash <= FLASH_BUDGET, f"core flash {flash} B > {FLASH_BUDGET} B"
    assert 0 < planner_size < sm_size <= STATE_BUDGET, f"sizeof(sm_t) = {sm_size} B"
    # All state is the caller's (no file-scope data) and nothing is allocated:
    # the objects call only libm, memcpy / memset and each other.
    assert _number(r"nanonav core static RAM \(data\+bss\): (\d+) bytes", out) == 0
    objects = [build / "arm" / f"{name}.o" for name in ("planner", "sm", "nav_protocol")]
    nm = [shutil.which("arm-none-eabi-nm") or "arm-none-eabi-nm"]
    undefined = subprocess.run(
        [*nm, "-u", *map(str, objects)], capture_output=True, text=True, check=True
    ).stdout.split()
    defined = subprocess.run(
        [*nm, "--defined-only", *map(str, objects)], capture_output=True, text=True, check=True
    ).stdout.split()
    external = {s for s in undefined if not s.endswith(":") and s != "U"} - set(defined)
    allowed = {"memcpy", "memset"}
    libm = {s for s in external if s.rstrip("f") in LIBM}
    assert external - libm - allowed == set(), f"the core calls {sorted(external - libm)}"


@pytest.mark.target
def test_planner_vectors_pass_on_the_emulated_stm32f405_within_the_step_budget(build):
    _require("arm-none-eabi-gcc", "qemu-system-arm")
    out = _make("target-test", build)
    assert "warning" not in out.lower(), out
    assert "MISMATCH" not in out, out
    summary = re.search(
        r"replay: (\d+) scenarios, (\d+) steps, (\d+) boxes, (\d+) mismatches: PASS", out
    )
    assert summary, out[-3000:]
    scenarios, steps, _boxes, mismatches = (int(g) for g in summary.groups())
    assert scenarios > 0 and steps > 0 and mismatches == 0
    assert "target-test: PASS" in out
    median = _number(r"instructions per planner_step: min \d+ median (\d+) max \d+", out)
    assert 0 < median <= STEP_BUDGET, f"median {median} instructions per planner_step"
    # The guard mode: its vectors, then the workload with four remembered discs
    # and two walls of the fence close either side.
    guard = re.search(
        r"replay guard: (\d+) scenarios, (\d+) ticks, (\d+) observations, \d+ poses, "
        r"(\d+) mismatches: PASS",
        out,
    )
    assert guard, out[-3000:]
    scenarios, ticks, observations, mismatches = (int(g) for g in guard.groups())
    assert scenarios > 0 and ticks > 0 and observations > 0 and mismatches == 0
    assert re.search(
        r"workload guard: \d+ ticks, \d+ observations, 4 discs at the fewest, "
        r"0 failures: PASS",
        out,
    ), out[-3000:]
    for call in ("planner_tick", "planner_observe"):
        for workload in ("guard vectors", "guard, 4 discs, 2 walls, 8 keep-outs"):
            what = f"{call} ({workload})"
            median = _number(
                rf"instructions per {re.escape(what)}: min \d+ median (\d+) max \d+", out
            )
            assert 0 < median <= STEP_BUDGET, f"median {median} instructions per {what}"
    # The SysTick calibration must agree with the nominal 1e9/168e6 ratio.
    ratio = re.search(r"-> (\d+\.\d+) instructions/tick", out)
    assert ratio and abs(float(ratio.group(1)) - 1e9 / 168e6) < 0.1, out[-3000:]


def test_core_survives_the_sanitizers_and_fuzzing_on_the_host(build):
    _require("gcc")
    out = _make("sanitize", build)
    assert "runtime error" not in out and "AddressSanitizer" not in out, out[-6000:]
    assert re.search(r"replay: \d+ scenarios, [1-9]\d* steps, \d+ boxes, 0 mismatches: PASS", out)
    assert re.search(
        r"replay guard: \d+ scenarios, [1-9]\d* ticks, [1-9]\d* observations, \d+ poses, "
        r"0 mismatches: PASS",
        out,
    ), out[-3000:]
    assert re.search(r"workload guard: .* 0 failures: PASS", out), out[-3000:]
    assert re.search(r"fuzz: \d+ iterations, 0 violations: PASS", out), out[-3000:]
    assert "sanitize: PASS" in out
