"""The real firmware, built: the native (SITL) cf2 with the app linked in, booted by a
minimal simulator, and the app's out-of-tree build against the stock firmware.

cf2 is built once per session (tests/fil_support.py) into the cache under build/fil; the
tests are skipped where the snapshots, cmake or a compiler are missing, and fail instead
with CI=true.
"""

from __future__ import annotations

import asyncio
import os
import shutil
import subprocess
import time
from pathlib import Path

import pytest

from ocu.sim.fil import build
from ocu.sim.fil.process import Cf2BootError, Cf2Process
from tests import fil_support
from tests.fil_support import free_udp_port, require_snapshot, require_tools, start_mini_sim

pytestmark = [pytest.mark.firmware, pytest.mark.integration]

HOOK = build.HOOK_DIR


@pytest.fixture(scope="module")
def cf2() -> fil_support.Cf2Build:
    return fil_support.cf2_build()


# --- the build -----------------------------------------------------------------------------


def test_build_produces_an_executable_cf2_with_the_app(cf2: fil_support.Cf2Build) -> None:
    assert cf2.exe.is_file() and os.access(cf2.exe, os.X_OK)
    assert cf2.exe.read_bytes()[:4] == b"\x7fELF"
    if shutil.which("nm"):
        symbols = subprocess.run(
            ["nm", str(cf2.exe)], capture_output=True, text=True, check=True
        ).stdout
        for name in ("appMain", "appInit", "planner_step", "sm_step"):
            assert f" {name}\n" in symbols, f"{name} is not in cf2"
    log = (cf2.build_dir / "build.log").read_text()
    # The app's own sources compile with -Werror: any warning there fails the build, so a
    # built cf2 had none; the firmware's sources keep their own warnings.
    assert "firmware_app/" not in "\n".join(line for line in log.splitlines() if "warning:" in line)
    # The project's patch of the boot hang (firmware_app/sitl/patches) is in the tree.
    stabilizer = (cf2.tree / "src/modules/src/stabilizer.c").read_text()
    assert "TickType_t lastWakeTime;" in stabilizer


def test_app_sources_are_compiled_with_the_app_s_warnings_as_errors(
    cf2: fil_support.Cf2Build,
) -> None:
    import json

    commands = json.loads((cf2.build_dir / "compile_commands.json").read_text())
    app = {Path(c["file"]).name: c["command"] for c in commands if "nanonav_app" in c["command"]}
    assert set(app) == set(build.APP_SOURCES)
    for command in app.values():
        for flag in ("-Wall", "-Wextra", "-Wdouble-promotion", "-Werror", "-DCONFIG_PLATFORM_SITL"):
            assert flag in command.split(), (flag, command)
        assert f"-I{build.APP_DIR}" in command
    firmware = [c["command"] for c in commands if "/cf2.dir/" in c["command"]]
    assert firmware and all(f"-I{build.APP_DIR}" not in c for c in firmware)
    assert all("-DCONFIG_APP_ENABLE=1" in c for c in firmware)


def test_each_side_includes_its_own_planner_h(cf2: fil_support.Cf2Build) -> None:
    found = build.check_include_isolation(cf2.build_dir, cf2.tree)
    firmware_h = str((cf2.tree / "src/modules/interface/planner.h").resolve())
    app_h = str((build.APP_DIR / "planner.h").resolve())
    assert found["cf2:crtp_commander_high_level.c"] == firmware_h
    assert found["cf2:planner.c"] == firmware_h
    assert found["nanonav_app:planner.c"] == app_h
    assert found["nanonav_app:app_main.c"] == app_h
    # The CMake-side check ran before the link.
    assert (
        "include check: nanonav_firmware_planner_probe crtp_commander_high_level.c: ok"
        in (cf2.build_dir / "build.log").read_text()
    )


def test_a_second_build_is_a_cache_hit(cf2: fil_support.Cf2Build) -> None:
    messages: list[str] = []
    start = time.monotonic()
    again = build.build_cf2(log=messages.append)
    assert again == cf2.exe
    assert time.monotonic() - start < 2.0
    assert messages == []  # nothing was unpacked or built


def test_the_cache_key_covers_the_inputs() -> None:
    snapshot = require_snapshot(build.SITL.tarball)  # without one the key cannot tell
    assert build.cf2_key(None, snapshot) == build.cf2_key(None, snapshot)
    assert build.cf2_key(3, snapshot) != build.cf2_key(None, snapshot)
    assert build.cf2_key(None, snapshot) != build.cf2_key(None, None)


def test_the_cmake_include_check_fails_on_a_swapped_planner_h(tmp_path: Path) -> None:
    require_tools("cmake")
    firmware_h = tmp_path / "fw" / "planner.h"
    app_h = tmp_path / "app" / "planner.h"
    for header in (firmware_h, app_h):
        header.parent.mkdir(parents=True)
        header.write_text("")
    other = tmp_path / "other.h"
    other.write_text("")

    def depfile(target: str, source: str, header: Path) -> None:
        path = tmp_path / "b" / "CMakeFiles" / f"{target}.dir" / "x" / f"{source}.o.d"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(f"{source}.o: /x/{source} \\\n {other} \\\n {header}\n")

    probe = "nanonav_firmware_planner_probe"
    depfile(probe, "crtp_commander_high_level.c", firmware_h)
    depfile(probe, "planner.c", firmware_h)
    for source in ("app_main.c", "planner.c", "sm.c"):
        depfile("nanonav_app", source, app_h)
    depfile("nanonav_app", "nav_protocol.c", other)

    def run() -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            [
                "cmake",
                f"-DBUILD_DIR={tmp_path / 'b'}",
                f"-DFIRMWARE_PLANNER_H={firmware_h}",
                f"-DAPP_PLANNER_H={app_h}",
                "-P",
                str(HOOK / "check_includes.cmake"),
            ],
            capture_output=True,
            text=True,
            check=False,
        )

    ok = run()
    assert ok.returncode == 0, ok.stderr
    depfile(probe, "crtp_commander_high_level.c", app_h)  # the firmware saw the app's header
    bad = run()
    assert bad.returncode != 0
    message = " ".join(bad.stderr.split())  # CMake wraps its messages
    assert "crtp_commander_high_level.c did not include" in message


def test_depfile_headers_resolves_relative_and_continued_lines(tmp_path: Path) -> None:
    (tmp_path / "inc").mkdir()
    (tmp_path / "inc" / "a.h").write_text("")
    dep = tmp_path / "x.c.o.d"
    dep.write_text(f"x.c.o: {tmp_path}/x.c \\\n inc/../inc/a.h \\\n /usr/include/stdio.h\n")
    headers = build.depfile_headers(dep)
    assert (tmp_path / "inc" / "a.h").resolve() in headers
    assert Path("/usr/include/stdio.h").resolve() in headers


# --- cf2 runs ------------------------------------------------------------------------------


async def test_cf2_completes_the_handshake_and_boots(
    cf2: fil_support.Cf2Build, tmp_path: Path
) -> None:
    port = free_udp_port()
    sim = await start_mini_sim(port)
    proc = Cf2Process(cf2.exe, port, tmp_path)
    sim.on_calibrated.append(proc.mark_booted)
    try:
        starts = await proc.start_until_booted(timeout=20.0, attempts=3)
        assert sim.handshakes >= 1 and sim.calibrated_at is not None
        assert await proc.wait_for_line("Starting stabilizer loop", timeout=10.0)
        deadline = time.monotonic() + 10.0
        while sim.motor_packets < 50 and time.monotonic() < deadline:
            await asyncio.sleep(0.05)
        assert sim.motor_packets >= 50, "no motor packets after the boot"
        assert starts >= 1 and proc.boot_seconds is not None
        pid = proc.pid
    finally:
        await proc.aclose()
        sim.close()
    assert pid is not None and not Path(f"/proc/{pid}").exists(), "cf2 left behind"
    log = (tmp_path / "cf2.log").read_text()
    assert "Connection established" in log and "--- exit" in log


async def test_a_boot_that_does_not_complete_restarts_cf2(
    cf2: fil_support.Cf2Build, tmp_path: Path
) -> None:
    port = free_udp_port()
    sim = await start_mini_sim(port, answer_handshake=False)  # the first start never boots
    proc = Cf2Process(cf2.exe, port, tmp_path)
    sim.on_calibrated.append(proc.mark_booted)
    restarts: list[int] = []

    def on_restart(attempt: int) -> None:
        restarts.append(attempt)
        sim.answer_handshake = True

    try:
        # A boot takes 1-4 s on a loaded 2-core machine.
        starts = await proc.start_until_booted(timeout=8.0, attempts=3, on_restart=on_restart)
    finally:
        await proc.aclose()
        sim.close()
    assert starts == 2 and restarts == [2]
    assert (
        "boot did not complete within 8.0 s (start 1 of 3); restarting cf2"
        in (tmp_path / "cf2.log").read_text()
    )


async def test_no_boot_at_all_raises_and_leaves_no_process(
    cf2: fil_support.Cf2Build, tmp_path: Path
) -> None:
    port = free_udp_port()
    sim = await start_mini_sim(port, answer_handshake=False)
    proc = Cf2Process(cf2.exe, port, tmp_path)
    try:
        with pytest.raises(Cf2BootError, match="did not boot in 2 start"):
            await proc.start_until_booted(timeout=1.0, attempts=2)
    finally:
        await proc.aclose()
        sim.close()
    assert proc.starts == 2 and len(proc.pids) == 2
    assert not [pid for pid in proc.pids if Path(f"/proc/{pid}").exists()], "cf2 left behind"


# --- the stock firmware: the drone's build -------------------------------------------------


def test_app_builds_against_the_stock_firmware_without_warnings(tmp_path: Path) -> None:
    require_snapshot(build.STOCK.tarball)
    require_tools("make", "patch", "arm-none-eabi-gcc")
    result = build.build_stock(tmp_path, log=lambda _m: None)
    assert result.bin.is_file() and result.bin.stat().st_size > 100_000
    assert result.warnings == [], "\n".join(result.warnings)
    assert "Flash" in result.size_report and "RAM" in result.size_report
    sizes = result.app_sizes
    # The app: the core's budget (12 KiB, tests/test_firmware_build.py) plus app_main's glue.
    assert 4000 < sizes["text"] < 18_000, sizes
    assert 0 < sizes["data"] + sizes["bss"] < 2048, sizes


def test_app_sizes_from_a_linker_map(tmp_path: Path) -> None:
    app = "/x/app/built-in.o"
    text = f"""Discarded input sections
 .text.unused   0x00000000       0x40 {app}
Linker script and memory map

.text           0x080041c0    0x4acec
 .text.appMain  0x0803ddc8      0x1c0 {app}
 .text.planner_config_default
                0x0803dfb4       0x40 {app}
 .text.other    0x0803e000      0x100 src/built-in.o
 .rodata.x      0x0803e100       0x10 {app}
.param          0x0804cb00      0x200
 .param.nanonav 0x0804cb8c       0xc8 {app}
.data           0x20000000     0x2294 load address 0x0804eeb4
 .data.y        0x20000010        0x8 {app}
.bss            0x20002298    0x1513c load address 0x08051148
 .bss.planner   0x20009358       0xac {app}
 COMMON         0x20009400       0x10 {app}
.debug_info     0x00000000   0x1509b1
 .debug_info    0x00141e15     0x4e5e {app}
"""
    map_file = tmp_path / "cf2.map"
    map_file.write_text(text)
    sizes = build.app_sizes_from_map(map_file, Path(app))
    assert sizes == {"text": 0x1C0 + 0x40 + 0x10 + 0xC8, "data": 8, "bss": 0xAC + 0x10}
