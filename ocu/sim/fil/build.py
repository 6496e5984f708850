"""Builds the real Crazyflie firmware with the nanonav app linked in.

Two builds, both from the pinned firmware snapshots (``$NANONAV_THIRDPARTY``, else
``../shared/thirdparty`` beside the repository; ``SOURCES.md`` there says what they hold):

- :func:`build_cf2`: the CrazySim fork's native Linux build (SITL), the executable ``cf2`` that
  the firmware-in-the-loop simulation drives over UDP. The fork's tarball is unpacked into
  ``build/fil/``, checked against its sha256, patched (the snapshot's two patches, then the
  project's own under ``firmware_app/sitl/patches/``) and built through the project's CMake
  hook, ``firmware_app/sitl/CMakeLists.txt``, which adds the app as its own library. Builds are
  cached by a key over everything that goes in: a second call returns at once.
- :func:`build_stock`: the out-of-tree app build against the stock bitcraze firmware for the
  real drone (``cf2.bin``), with the app's flash and RAM read from the linker map.

Where the snapshot folder is missing, :func:`build_cf2` clones the same commit of the fork
from upstream with git instead.

    python -m ocu.sim.fil.build [--priority N] [--stock-app-check]
"""

from __future__ import annotations

import argparse
import contextlib
import fcntl
import hashlib
import json
import os
import re
import shutil
import subprocess
import sys
import tarfile
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[3]
APP_DIR = ROOT / "firmware_app"
HOOK_DIR = APP_DIR / "sitl"
PROJECT_PATCHES_DIR = HOOK_DIR / "patches"
CACHE_ROOT = ROOT / "build" / "fil"

# The app's sources, built into cf2 (and its headers, which the cache key also covers).
APP_SOURCES = ("app_main.c", "planner.c", "sm.c", "nav_protocol.c")

# Bump when what this module does to a tree changes, so that old caches are not reused.
BUILD_RECIPE = 1


@dataclass(frozen=True)
class Snapshot:
    """One pinned firmware snapshot: its tarball, top folder and patches (in order)."""

    tarball: str
    sha256: str
    top: str
    patches: tuple[str, ...]


SITL = Snapshot(
    tarball="crazyflie-firmware-sitl-6a4d2d00.tar.gz",
    sha256="efe235f9209cf2c60a0628324e42db670aeab531f9b784d2e52c301cc3847242",
    top="crazyflie-firmware-sitl",
    patches=("sitl-no-gazebo.patch", "crazyflie-firmware-sitl-6a4d2d00-version-no-git.patch"),
)
STOCK = Snapshot(
    tarball="crazyflie-firmware-2a18fc29.tar.gz",
    sha256="5a0e8f751b4017dd12e4e0d58c593c2efac51f32dcfe0711178334861e3a9999",
    top="crazyflie-firmware",
    patches=("crazyflie-firmware-2a18fc29-version-no-git.patch",),
)

# The same commit of the fork, where no snapshot is at hand.
SITL_UPSTREAM = "https://github.com/llanesc/crazyflie-firmware"
SITL_BRANCH = "sitl-release"
SITL_COMMIT = "6a4d2d006ba3c394949582c1c2eedd4b84fce17e"

Log = Callable[[str], None]


class BuildError(RuntimeError):
    """A firmware build step failed; the message ends with the tail of its log."""


def _stderr_log(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def find_snapshot() -> Path | None:
    """The folder of the pinned firmware snapshots, or None where there is none.

    ``$NANONAV_THIRDPARTY`` first, then ``../shared/thirdparty`` beside the repository.
    """
    candidates = []
    if os.environ.get("NANONAV_THIRDPARTY"):
        candidates.append(Path(os.environ["NANONAV_THIRDPARTY"]))
    candidates.append(ROOT.parent / "shared" / "thirdparty")
    for folder in candidates:
        if (folder / SITL.tarball).is_file() or (folder / STOCK.tarball).is_file():
            return folder.resolve()
    return None


def project_patches() -> list[Path]:
    """The project's own patches of the SITL tree, applied after the snapshot's, by name."""
    return sorted(PROJECT_PATCHES_DIR.glob("*.patch")) if PROJECT_PATCHES_DIR.is_dir() else []


def sha256_file(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _hash_files(digest: hashlib._Hash, files: Sequence[Path], base: Path) -> None:
    for path in files:
        digest.update(str(path.relative_to(base)).encode() + b"\0")
        digest.update(path.read_bytes() + b"\0")


def missing_tools(tools: Sequence[str] = ("cmake", "make", "cc", "patch")) -> list[str]:
    """The build tools that are not on PATH."""
    return [tool for tool in tools if shutil.which(tool) is None]


# --------------------------------------------------------------------------------------------
# Running the steps


def _tail(path: Path, lines: int = 40) -> str:
    try:
        text = path.read_text(errors="replace")
    except OSError:
        return ""
    return "\n".join(text.splitlines()[-lines:])


def _run(
    cmd: Sequence[str | os.PathLike[str]],
    log_file: Path,
    *,
    cwd: Path | None = None,
    env: dict[str, str] | None = None,
    stdin: Path | None = None,
    what: str = "",
    timeout: float = 1800,
) -> None:
    """Runs one step with its output appended to ``log_file``; raises BuildError on failure."""
    argv = [str(c) for c in cmd]
    with log_file.open("a") as log:
        log.write(f"\n$ {' '.join(argv)}" + (f" < {stdin}" if stdin else "") + "\n")
        log.flush()
        with contextlib.ExitStack() as stack:
            inp = stack.enter_context(stdin.open("rb")) if stdin else subprocess.DEVNULL
            try:
                proc = subprocess.run(
                    argv,
                    cwd=cwd,
                    env=env,
                    stdin=inp,
                    stdout=log,
                    stderr=subprocess.STDOUT,
                    timeout=timeout,
                    check=False,
                )
            except FileNotFoundError as exc:
                raise BuildError(f"{what or argv[0]}: {exc}") from exc
            except subprocess.TimeoutExpired as exc:
                raise BuildError(
                    f"{what or argv[0]} timed out after {timeout:.0f} s; log {log_file}:\n"
                    f"{_tail(log_file)}"
                ) from exc
    if proc.returncode != 0:
        raise BuildError(
            f"{what or ' '.join(argv)} failed (exit {proc.returncode}); log {log_file}:\n"
            f"{_tail(log_file)}"
        )


@contextlib.contextmanager
def _locked(path: Path) -> Iterator[None]:
    """An exclusive lock on ``path`` (a file), so that concurrent builds take turns."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


@contextlib.contextmanager
def _python_on_path() -> Iterator[dict[str, str]]:
    """An environment whose PATH starts with a folder where ``python`` is this interpreter.

    The SITL build runs ``python`` (not ``python3``), which a Debian machine may not have.
    """
    with tempfile.TemporaryDirectory(prefix="nanonav-shim-") as shim:
        (Path(shim) / "python").symlink_to(sys.executable)
        env = dict(os.environ)
        env["PATH"] = shim + os.pathsep + env.get("PATH", "")
        yield env


def _safe_extract(tarball: Path, dest: Path) -> None:
    with tarfile.open(tarball) as tar:
        if sys.version_info >= (3, 12):
            tar.extractall(dest, filter="data")
        else:
            for member in tar.getmembers():
                target = (dest / member.name).resolve()
                if not target.is_relative_to(dest.resolve()):
                    raise BuildError(f"{tarball}: member {member.name!r} leaves the folder")
            tar.extractall(dest)


def _unpack(
    snapshot: Snapshot,
    folder: Path,
    dest_parent: Path,
    log_file: Path,
    extra_patches: Sequence[Path] = (),
) -> Path:
    """Unpacks and patches one snapshot under ``dest_parent``; returns its top folder."""
    tarball = folder / snapshot.tarball
    if not tarball.is_file():
        raise BuildError(f"{tarball} not found")
    digest = sha256_file(tarball)
    if digest != snapshot.sha256:
        raise BuildError(f"{tarball}: sha256 {digest}, expected {snapshot.sha256}")
    patches = [folder / name for name in snapshot.patches]
    for patch in patches:
        if not patch.is_file():
            raise BuildError(f"{patch} not found (it belongs beside {tarball.name})")
    if dest_parent.exists():
        shutil.rmtree(dest_parent)
    dest_parent.mkdir(parents=True)
    _safe_extract(tarball, dest_parent)
    top = dest_parent / snapshot.top
    for patch in [*patches, *extra_patches]:
        _run(
            ["patch", "-p1", "--forward", "--batch"],
            log_file,
            cwd=top,
            stdin=patch,
            what=f"patch {patch.name}",
        )
    return top


# --------------------------------------------------------------------------------------------
# cf2: the SITL build


def cf2_key(priority: int | None = None, snapshot: Path | None = None) -> str:
    """The cache key of a cf2 build: everything that goes into it."""
    digest = hashlib.sha256()
    digest.update(f"recipe {BUILD_RECIPE}\0tarball {SITL.sha256}\0".encode())
    if snapshot is not None:
        _hash_files(digest, [snapshot / name for name in SITL.patches], snapshot)
    else:
        digest.update(f"git {SITL_COMMIT}\0".encode())
    _hash_files(digest, project_patches(), ROOT)
    _hash_files(digest, sorted(p for p in HOOK_DIR.glob("*.cmake") if p.is_file()), ROOT)
    _hash_files(digest, [HOOK_DIR / "CMakeLists.txt"], ROOT)
    app = [APP_DIR / name for name in APP_SOURCES] + sorted(APP_DIR.glob("*.h"))
    _hash_files(digest, app, ROOT)
    digest.update(f"priority {priority}\0".encode())
    return digest.hexdigest()[:16]


def _source_key(snapshot: Path | None) -> str:
    digest = hashlib.sha256(f"recipe {BUILD_RECIPE}\0{SITL.sha256}\0".encode())
    if snapshot is not None:
        _hash_files(digest, [snapshot / name for name in SITL.patches], snapshot)
    else:
        digest.update(f"git {SITL_COMMIT}\0".encode())
    _hash_files(digest, project_patches(), ROOT)
    return digest.hexdigest()[:16]


def _disable_gazebo(tree: Path) -> None:
    """What sitl-no-gazebo.patch does, for a git clone where the snapshot folder is missing."""
    cmake = tree / "sitl_make" / "CMakeLists.txt"
    text = cmake.read_text()
    line = "include(cmake/sitl_gazebo.cmake)"
    if "CF2_SITL_GAZEBO" in text or line not in text:
        return
    cmake.write_text(
        text.replace(
            line,
            'option(CF2_SITL_GAZEBO "Also build the CrazySim Gazebo plugin" OFF)\n'
            f"if (CF2_SITL_GAZEBO)\n  {line}\nendif()",
        )
    )


def _clone_sitl(dest_parent: Path, log_file: Path, log: Log) -> Path:
    """The fork at SITL_COMMIT from upstream, with its FreeRTOS submodule and the project's
    patches. The version script reads the clone's own git, so no version patch is needed."""
    if shutil.which("git") is None:
        raise BuildError(
            "no firmware snapshot (set NANONAV_THIRDPARTY) and no git to fetch "
            f"{SITL_UPSTREAM} {SITL_COMMIT[:8]}"
        )
    if dest_parent.exists():
        shutil.rmtree(dest_parent)
    dest_parent.mkdir(parents=True)
    top = dest_parent / SITL.top
    log(f"no firmware snapshot: cloning {SITL_UPSTREAM} ({SITL_BRANCH}) at {SITL_COMMIT[:8]}")
    steps: list[tuple[list[str], Path | None]] = [
        (["git", "clone", "--branch", SITL_BRANCH, SITL_UPSTREAM, str(top)], None),
        (["git", "checkout", "--detach", SITL_COMMIT], top),
        (["git", "submodule", "update", "--init", "vendor/FreeRTOS"], top),
    ]
    for cmd, cwd in steps:
        try:
            _run(cmd, log_file, cwd=cwd, what=" ".join(cmd[:2]))
        except BuildError as exc:
            raise BuildError(
                f"fetching the firmware from upstream failed (no snapshot found; set "
                f"NANONAV_THIRDPARTY to the folder of {SITL.tarball}): {exc}"
            ) from exc
    _disable_gazebo(top)
    for patch in project_patches():
        _run(["patch", "-p1", "--forward", "--batch"], log_file, cwd=top, stdin=patch,
             what=f"patch {patch.name}")  # fmt: skip
    return top


def _sitl_tree(snapshot: Path | None, cache: Path, log_file: Path, log: Log) -> Path:
    """The unpacked, patched fork (cached by its own key; the build writes version.c in it)."""
    parent = cache / f"src-{_source_key(snapshot)}"
    top = parent / SITL.top
    stamp = parent / "ok"
    if stamp.is_file() and (top / "sitl_make" / "CMakeLists.txt").is_file():
        return top
    if snapshot is not None:
        log(f"unpacking {SITL.tarball} into {parent}")
        top = _unpack(SITL, snapshot, parent, log_file, extra_patches=project_patches())
    else:
        top = _clone_sitl(parent, log_file, log)
    stamp.write_text("ok\n")
    return top


def cf2_path(build_dir: Path) -> Path:
    """Where the hook's build writes cf2 (the fork's list is added as subdirectory cf2_sitl)."""
    return build_dir / "cf2_sitl" / "cf2"


def build_cf2(
    out_dir: Path | None = None,
    *,
    priority: int | None = None,
    jobs: int = 2,
    log: Log = _stderr_log,
    snapshot: Path | None = None,
) -> Path:
    """Builds cf2 with the app linked in (cached); returns the executable's path.

    ``out_dir`` is the cache folder (default ``build/fil`` in the repository); ``priority``
    is the app's NANONAV_SETPOINT_PRIORITY (None: the app's default). The build log is
    ``<build dir>/build.log``; a failure raises :class:`BuildError` with its tail.
    """
    cache = Path(out_dir) if out_dir is not None else CACHE_ROOT
    snapshot = snapshot if snapshot is not None else find_snapshot()
    if snapshot is not None and not (snapshot / SITL.tarball).is_file():
        snapshot = None
    key = cf2_key(priority, snapshot)
    build_dir = cache / f"cf2-{key}"
    exe = cf2_path(build_dir)
    if (build_dir / "ok").is_file() and exe.is_file():
        return exe
    missing = missing_tools()
    if missing:
        raise BuildError(
            f"building cf2 needs {', '.join(missing)} (Debian: cmake build-essential patch)"
        )
    with _locked(cache / ".lock"):
        if (build_dir / "ok").is_file() and exe.is_file():
            return exe
        start = time.monotonic()
        if build_dir.exists():
            shutil.rmtree(build_dir)
        build_dir.mkdir(parents=True)
        log_file = build_dir / "build.log"
        log_file.write_text(f"nanonav cf2 build {key}, priority {priority}\n")
        tree = _sitl_tree(snapshot, cache, log_file, log)
        log(f"building cf2 in {build_dir} (log {log_file})")
        configure = [
            "cmake",
            "-S",
            HOOK_DIR,
            "-B",
            build_dir,
            f"-DCF2_SITL_ROOT={tree}",
            f"-DNANONAV_SETPOINT_PRIORITY={'' if priority is None else int(priority)}",
        ]
        with _python_on_path() as env:
            _run(configure, log_file, env=env, what="cmake (configure)")
            _run(["make", "-C", build_dir, f"-j{jobs}", "cf2"], log_file, env=env,
                 what="make cf2")  # fmt: skip
        if not exe.is_file():
            raise BuildError(f"make cf2 succeeded but {exe} is missing; log {log_file}")
        check_include_isolation(build_dir, tree)
        seconds = time.monotonic() - start
        info = {"key": key, "priority": priority, "seconds": round(seconds, 1), "tree": str(tree)}
        (build_dir / "build.json").write_text(json.dumps(info, indent=2) + "\n")
        (build_dir / "ok").write_text("ok\n")
        log(f"built {exe} in {seconds:.1f} s")
        return exe


# --------------------------------------------------------------------------------------------
# Which planner.h each side included


def depfile_headers(depfile: Path) -> set[Path]:
    """The headers that a compiler dependency file (``-MD``) names, as resolved paths."""
    text = depfile.read_text().replace("\\\n", " ")
    _, _, deps = text.partition(": ")
    base = depfile.parent
    headers = set()
    for token in deps.split():
        if token.endswith(".h"):
            path = Path(token)
            headers.add((path if path.is_absolute() else base / path).resolve())
    return headers


def _depfile(build_dir: Path, target: str, source: Path) -> Path:
    """The dependency file of ``source`` in ``target`` (CMake's Makefile layout)."""
    matches = [
        p
        for p in build_dir.rglob(f"{source.name}.o.d")
        if f"/{target}.dir/" in p.as_posix()
        and p.as_posix().endswith(f"{source.resolve().as_posix()}.o.d")
    ]
    if len(matches) != 1:
        raise BuildError(f"expected one dependency file of {source} in {target}, got {matches}")
    return matches[0]


def check_include_isolation(build_dir: Path, tree: Path) -> dict[str, str]:
    """Checks, from the dependency files of the real cf2 build, that the firmware's
    high-level commander included the firmware's planner.h and the app its own.

    Returns ``{source: planner.h it included}``; raises BuildError otherwise.
    """
    firmware_h = (tree / "src" / "modules" / "interface" / "planner.h").resolve()
    app_h = (APP_DIR / "planner.h").resolve()
    modules = tree / "src" / "modules" / "src"
    cases = [
        ("cf2", modules / "crtp_commander_high_level.c", firmware_h, app_h),
        ("cf2", modules / "planner.c", firmware_h, app_h),
        ("nanonav_app", APP_DIR / "app_main.c", app_h, firmware_h),
        ("nanonav_app", APP_DIR / "planner.c", app_h, firmware_h),
        ("nanonav_app", APP_DIR / "sm.c", app_h, firmware_h),
    ]
    found = {}
    for target, source, required, forbidden in cases:
        headers = depfile_headers(_depfile(build_dir, target, source))
        if required not in headers or forbidden in headers:
            raise BuildError(
                f"{source} in {target} included the wrong planner.h: "
                f"{sorted(str(h) for h in headers if h.name == 'planner.h')}"
            )
        found[f"{target}:{source.name}"] = str(required)
    return found


# --------------------------------------------------------------------------------------------
# The stock firmware: the app's out-of-tree build for the drone


@dataclass(frozen=True)
class StockBuild:
    """The result of :func:`build_stock`."""

    bin: Path
    log: Path
    seconds: float
    warnings: list[str]
    app_sizes: dict[str, int]  # text, data, bss of the app's objects in the linked map
    size_report: str  # the firmware's own size summary (tools/make/size.py)


def _stock_tree(snapshot: Path, cache: Path, log_file: Path, log: Log) -> Path:
    digest = hashlib.sha256(f"recipe {BUILD_RECIPE}\0{STOCK.sha256}\0".encode())
    _hash_files(digest, [snapshot / name for name in STOCK.patches], snapshot)
    parent = cache / f"stock-{digest.hexdigest()[:16]}"
    top = parent / STOCK.top
    if (parent / "ok").is_file() and (top / "tools" / "make" / "oot.mk").is_file():
        return top
    log(f"unpacking {STOCK.tarball} into {parent}")
    top = _unpack(STOCK, snapshot, parent, log_file)
    (parent / "ok").write_text("ok\n")
    return top


def _copy_app(dest: Path) -> Path:
    """A copy of firmware_app (without its build outputs) for an out-of-tree build."""
    if dest.exists():
        shutil.rmtree(dest)
    shutil.copytree(
        APP_DIR,
        dest,
        ignore=shutil.ignore_patterns("build", "sitl", "*.o", ".*.cmd", "*.su", "__pycache__"),
    )
    return dest


# Output sections of the Crazyflie's linker script whose contents take RAM: initialised
# (also stored in flash) and zeroed. Every other allocated output section is flash.
_RAM_DATA = (".data", ".ccmdata")
_RAM_BSS = (".bss", ".ccmbss", ".nzds", "._usrstack")


def app_sizes_from_map(map_file: Path, app_object: Path) -> dict[str, int]:
    """text, data and bss bytes that one input object (the app's ``built-in.o``, which the
    firmware's kbuild links as a whole) takes in a GNU ld map.

    Only the memory map (after "Linker script and memory map") is read, so discarded sections
    do not count. text is flash (code, constants and the param/log tables), data is RAM that
    is also stored in flash, bss is zeroed RAM; debug sections (address 0) are skipped.
    """
    text = map_file.read_text(errors="replace")
    start = text.find("Linker script and memory map")
    text = text[start:] if start >= 0 else text
    # An input section's name and its "address size object" often sit on two lines.
    text = re.sub(r"\n(\s+0x[0-9a-f]+\s+0x[0-9a-f]+\s+\S+)", r" \1", text)
    wanted = str(app_object)
    sizes = {"text": 0, "data": 0, "bss": 0}
    output = ""
    for line in text.splitlines():
        if line[:1] not in ("", " ", "*"):
            output = line.split()[0]  # an output section: ".text  0x080041c0  0x4acec"
            continue
        parts = line.split()
        if len(parts) != 4 or parts[3] != wanted or not parts[1].startswith("0x"):
            continue
        address, size = int(parts[1], 16), int(parts[2], 16)
        if address == 0 or output.startswith((".debug", ".comment", ".ARM", ".stab")):
            continue
        if output in _RAM_DATA:
            sizes["data"] += size
        elif output in _RAM_BSS:
            sizes["bss"] += size
        else:
            sizes["text"] += size
    return sizes


def build_stock(
    out_dir: Path | None = None,
    *,
    in_place: bool = False,
    jobs: int = 2,
    log: Log = _stderr_log,
    snapshot: Path | None = None,
) -> StockBuild:
    """Builds the app against the stock firmware snapshot (the drone's cf2.bin).

    ``in_place`` builds firmware_app itself (``firmware_app/build/cf2.bin``, as
    ``make -C firmware_app`` does); otherwise a copy of it under ``out_dir`` (default
    ``build/fil``), so that concurrent runs do not share objects. Raises BuildError where the
    build fails or prints a warning.
    """
    cache = Path(out_dir) if out_dir is not None else CACHE_ROOT
    snapshot = snapshot if snapshot is not None else find_snapshot()
    if snapshot is None or not (snapshot / STOCK.tarball).is_file():
        raise BuildError(f"no {STOCK.tarball}: set NANONAV_THIRDPARTY to the snapshot folder")
    missing = missing_tools(("make", "patch", "arm-none-eabi-gcc", "python3"))
    if missing:
        raise BuildError(
            f"the stock build needs {', '.join(missing)} "
            "(Debian: gcc-arm-none-eabi libnewlib-arm-none-eabi)"
        )
    cache.mkdir(parents=True, exist_ok=True)
    with _locked(cache / ".stock.lock"):
        run_dir = Path(tempfile.mkdtemp(prefix="stock-", dir=cache))
        log_file = run_dir / "build.log"
        log_file.write_text("nanonav stock firmware build\n")
        tree = _stock_tree(snapshot, cache, log_file, log)
    app = APP_DIR if in_place else _copy_app(run_dir / "app")
    start = time.monotonic()
    log(f"building the app against {tree} in {app} (log {log_file}, about 1.5 min)")
    # The firmware's Makefile runs `python3` for its tools; an empty MAKEFLAGS keeps a calling
    # make's flags away from the firmware's recursive make.
    env = dict(os.environ, MAKEFLAGS="")
    _run(["make", f"-j{jobs}", "-C", app, f"CRAZYFLIE_BASE={tree}"], log_file, env=env,
         what="make -C firmware_app (stock firmware)")  # fmt: skip
    seconds = time.monotonic() - start
    out = log_file.read_text(errors="replace")
    warnings = [line for line in out.splitlines() if re.search(r"\bwarning\b", line, re.I)]
    binary = app / "build" / "cf2.bin"
    if not binary.is_file():
        raise BuildError(f"the stock build wrote no {binary}; log {log_file}")
    map_file = app / "build" / "cf2.map"
    sizes = app_sizes_from_map(map_file, app / "built-in.o") if map_file.is_file() else {}
    report = "\n".join(line for line in out.splitlines() if re.match(r"\s*(Flash|RAM|CCM)\b", line))
    return StockBuild(binary, log_file, seconds, warnings, sizes, report)


# --------------------------------------------------------------------------------------------


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m ocu.sim.fil.build",
        description="Build the native (SITL) Crazyflie firmware with the nanonav app; "
        "prints the path of cf2.",
    )
    parser.add_argument(
        "--priority", type=int, default=None, help="NANONAV_SETPOINT_PRIORITY (default: app's)"
    )
    parser.add_argument("--jobs", "-j", type=int, default=2)
    parser.add_argument(
        "--stock-app-check",
        action="store_true",
        help="also build the app against the stock firmware (about 1.5 min) and report its "
        "warnings and sizes",
    )
    parser.add_argument("--stock-only", action="store_true", help="only the stock build (no cf2)")
    parser.add_argument(
        "--in-place",
        action="store_true",
        help="the stock build in firmware_app itself (firmware_app/build/cf2.bin)",
    )
    args = parser.parse_args(argv)
    try:
        if not args.stock_only:
            print(build_cf2(priority=args.priority, jobs=args.jobs))
        if args.stock_app_check or args.stock_only:
            result = build_stock(in_place=args.in_place, jobs=args.jobs)
            sizes = result.app_sizes
            _stderr_log(f"stock build: {result.bin} in {result.seconds:.0f} s")
            if result.size_report:
                _stderr_log(result.size_report)
            if sizes:
                _stderr_log(
                    f"app in the linked map: text {sizes['text']} B, data {sizes['data']} B, "
                    f"bss {sizes['bss']} B (flash {sizes['text'] + sizes['data']} B, "
                    f"RAM {sizes['data'] + sizes['bss']} B)"
                )
            if result.warnings:
                _stderr_log(f"{len(result.warnings)} warning line(s):")
                for line in result.warnings:
                    _stderr_log("  " + line)
                return 1
            _stderr_log("no warnings")
            if args.stock_only:
                print(result.bin)
    except BuildError as exc:
        _stderr_log(f"error: {exc}")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
