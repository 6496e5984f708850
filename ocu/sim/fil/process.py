"""Supervision of one native firmware process, ``cf2 <sim_port> <address>``.

``cf2`` (built by :mod:`ocu.sim.fil.build`) is a UDP client of the simulator: it sends
``0xF3`` to ``address:sim_port`` until the simulator answers, then boots, calibrates the gyro
on the IMU packets the simulator streams, and starts its stabilizer loop. :class:`Cf2Process`
starts it with its console (stdout and stderr, line-buffered) going to ``cf2.log`` in a run
folder, keeps the console lines, and kills it on close, on errors and at interpreter exit; it
never leaves a zombie.

Booted means the stabilizer loop runs. The process learns it in either of two ways: the
simulator side calls :meth:`Cf2Process.mark_booted` when the firmware reports its gyro bias
(port 9, ``data[0] = 1``; safe to call from any thread), or the console prints
``Starting stabilizer loop``. :meth:`Cf2Process.start_until_booted` restarts ``cf2`` with a
clear log line when a boot does not complete in time (see docs/fil.md on the SITL boot hang).

    async with Cf2Process(cf2, sim_port=19950, run_dir=run) as proc:
        attempts = await proc.start_until_booted(timeout=10.0, attempts=3)
"""

from __future__ import annotations

import asyncio
import atexit
import collections
import contextlib
import logging
import os
import re
import shutil
import signal
import subprocess
import sys
import time
import weakref
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import TextIO

from ocu.aio import wait_for

log = logging.getLogger(__name__)

# The console line the stabilizer prints once the gyro is calibrated and the loop starts.
BOOTED_LINE = re.compile(r"Starting stabilizer loop")
# The console line printed once the simulator answered the handshake.
CONNECTED_LINE = re.compile(r"Connection established")


class Cf2BootError(RuntimeError):
    """cf2 did not boot within the attempts given, or exited during a boot."""


# Every live cf2 of this interpreter, killed at exit whatever the caller did.
_LIVE: weakref.WeakSet[Cf2Process] = weakref.WeakSet()


def _kill_all_at_exit() -> None:
    for proc in list(_LIVE):
        proc.kill_now()


atexit.register(_kill_all_at_exit)


def _die_with_parent() -> None:
    """In the child before exec: SIGKILL when the parent dies, even by SIGKILL
    (where neither close() nor atexit runs), so no cf2 is ever left spinning."""
    if sys.platform.startswith("linux"):
        import ctypes

        pr_set_pdeathsig = 1
        with contextlib.suppress(OSError, AttributeError):
            ctypes.CDLL(None, use_errno=True).prctl(pr_set_pdeathsig, signal.SIGKILL)


class Cf2Process:
    """One ``cf2`` process (restartable), usable from asyncio code."""

    def __init__(
        self,
        cf2: Path | str,
        sim_port: int,
        run_dir: Path | str,
        *,
        address: str = "127.0.0.1",
        log_name: str = "cf2.log",
        keep_lines: int = 20000,
        extra_env: dict[str, str] | None = None,
    ) -> None:
        self.cf2 = Path(cf2)
        self.sim_port = int(sim_port)
        self.address = address
        self.run_dir = Path(run_dir)
        self.log_path = self.run_dir / log_name
        self.lines: collections.deque[str] = collections.deque(maxlen=keep_lines)
        self.starts = 0  # how many times cf2 was started
        self.pids: list[int] = []  # of every start, in order
        self.extra_env = dict(extra_env or {})
        self._proc: asyncio.subprocess.Process | None = None
        self._reader: asyncio.Task[None] | None = None
        self._log_file: TextIO | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._booted: asyncio.Event | None = None
        self._line_event: asyncio.Event | None = None
        self._started_at = 0.0
        self.boot_seconds: float | None = None  # start to booted, of the last start

    # -- state ---------------------------------------------------------------------------
    @property
    def pid(self) -> int | None:
        return self._proc.pid if self._proc is not None else None

    @property
    def returncode(self) -> int | None:
        return self._proc.returncode if self._proc is not None else None

    @property
    def running(self) -> bool:
        return self._proc is not None and self._proc.returncode is None

    @property
    def booted(self) -> bool:
        return self._booted is not None and self._booted.is_set()

    def argv(self) -> list[str]:
        """The command line: cf2 under ``stdbuf -oL`` where there is one, so that its
        console arrives line by line rather than when a 4 KiB buffer fills."""
        cmd = [str(self.cf2), str(self.sim_port), self.address]
        stdbuf = shutil.which("stdbuf")
        return [stdbuf, "-oL", "-eL", *cmd] if stdbuf else cmd

    # -- lifecycle -----------------------------------------------------------------------
    async def start(self) -> None:
        """Starts cf2 (a running one is killed first)."""
        if self.running:
            await self.close()
        if not self.cf2.is_file() or not os.access(self.cf2, os.X_OK):
            raise FileNotFoundError(f"{self.cf2} is not an executable (build it first)")
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self._loop = asyncio.get_running_loop()
        self._booted = asyncio.Event()
        self._line_event = asyncio.Event()
        self.boot_seconds = None
        self.starts += 1
        if self._log_file is None:
            self._log_file = self.log_path.open("a", buffering=1)
        argv = self.argv()
        self._log_file.write(f"--- start {self.starts}: {' '.join(argv)}\n")
        self._started_at = time.monotonic()
        self._proc = await asyncio.create_subprocess_exec(
            *argv,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            env={**os.environ, **self.extra_env},
            start_new_session=True,  # a terminal's Ctrl-C reaches the parent only
            preexec_fn=_die_with_parent,
        )
        _LIVE.add(self)
        self.pids.append(self._proc.pid)
        self._reader = asyncio.create_task(self._read_console(self._proc))
        log.debug("cf2 started (pid %d): %s", self._proc.pid, " ".join(argv))

    async def _read_console(self, proc: asyncio.subprocess.Process) -> None:
        assert proc.stdout is not None
        while True:
            raw = await proc.stdout.readline()
            if not raw:
                break
            line = raw.decode(errors="replace").rstrip("\r\n")
            self.lines.append(line)
            if self._log_file is not None:
                self._log_file.write(line + "\n")
            if BOOTED_LINE.search(line):
                self.mark_booted()
            if self._line_event is not None:
                self._line_event.set()
        if self._line_event is not None:
            self._line_event.set()

    async def close(self, grace: float = 2.0) -> int | None:
        """Stops cf2: SIGTERM, then SIGKILL after ``grace`` seconds; reaps it. Idempotent."""
        proc, self._proc = self._proc, None
        if proc is not None:
            if proc.returncode is None:
                with contextlib.suppress(ProcessLookupError):
                    proc.send_signal(signal.SIGTERM)
                try:
                    await wait_for(proc.wait(), grace)
                except asyncio.TimeoutError:
                    with contextlib.suppress(ProcessLookupError):
                        proc.kill()
                    await proc.wait()
            if self._reader is not None:
                with contextlib.suppress(asyncio.TimeoutError, asyncio.CancelledError):
                    await wait_for(self._reader, 2.0)
            if self._log_file is not None:
                self._log_file.write(f"--- exit {proc.returncode}\n")
        self._reader = None
        _LIVE.discard(self)
        return proc.returncode if proc is not None else None

    def kill_now(self) -> None:
        """Kills and reaps cf2 synchronously (atexit, finalisers, non-async callers)."""
        proc = self._proc
        if proc is None or proc.returncode is not None:
            return
        with contextlib.suppress(ProcessLookupError):
            os.kill(proc.pid, signal.SIGKILL)
        with contextlib.suppress(ChildProcessError, OSError):
            os.waitpid(proc.pid, 0)

    async def aclose(self) -> None:
        await self.close()
        if self._log_file is not None:
            self._log_file.close()
            self._log_file = None

    async def __aenter__(self) -> Cf2Process:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.aclose()

    def __del__(self) -> None:  # a last resort: never leave a cf2 behind
        with contextlib.suppress(Exception):
            self.kill_now()

    # -- boot ----------------------------------------------------------------------------
    def mark_booted(self) -> None:
        """The simulator side saw the firmware boot (its gyro-bias packet). Thread-safe."""
        event, loop = self._booted, self._loop
        if event is None or loop is None:
            return
        try:
            running = asyncio.get_running_loop()
        except RuntimeError:
            running = None
        if running is loop:
            self._set_booted(event)
        else:
            loop.call_soon_threadsafe(self._set_booted, event)

    def _set_booted(self, event: asyncio.Event) -> None:
        if event is self._booted and not event.is_set():
            self.boot_seconds = time.monotonic() - self._started_at
            event.set()

    async def wait_booted(self, timeout: float) -> bool:
        """True once booted; False after ``timeout`` seconds or if cf2 exited first."""
        if self._booted is None or self._proc is None:
            raise RuntimeError("cf2 is not started")
        booted = asyncio.create_task(self._booted.wait())
        exited = asyncio.create_task(self._proc.wait())
        try:
            await asyncio.wait({booted, exited}, timeout=timeout,
                               return_when=asyncio.FIRST_COMPLETED)  # fmt: skip
        finally:
            for task in (booted, exited):
                task.cancel()
        return self.booted

    async def wait_for_line(self, pattern: str | re.Pattern[str], timeout: float) -> str | None:
        """The first console line (kept so far or to come) matching ``pattern``, or None."""
        regex = re.compile(pattern) if isinstance(pattern, str) else pattern
        deadline = time.monotonic() + timeout
        seen = 0
        while True:
            lines = list(self.lines)
            for line in lines[seen:]:
                if regex.search(line):
                    return line
            seen = len(lines)
            left = deadline - time.monotonic()
            if left <= 0 or self._line_event is None or not self.running:
                return None
            self._line_event.clear()
            with contextlib.suppress(asyncio.TimeoutError):
                await wait_for(self._line_event.wait(), min(left, 0.5))

    async def start_until_booted(
        self,
        *,
        timeout: float = 10.0,
        attempts: int = 3,
        on_restart: Callable[[int], Awaitable[None] | None] | None = None,
    ) -> int:
        """Starts cf2 and waits for its boot; restarts it (up to ``attempts`` starts in all)
        when a boot does not complete within ``timeout`` seconds. ``on_restart(attempt)`` runs
        before each restart (the simulator can reset its side there). Returns the number of
        starts it took; raises :class:`Cf2BootError` when none booted."""
        for attempt in range(1, attempts + 1):
            if attempt > 1:
                message = (
                    f"cf2 boot did not complete within {timeout:.1f} s "
                    f"(start {attempt - 1} of {attempts}); restarting cf2"
                )
                log.warning(message)
                if self._log_file is not None:
                    self._log_file.write(f"--- {message}\n")
                await self.close()
                if on_restart is not None:
                    result = on_restart(attempt)
                    if asyncio.iscoroutine(result) or isinstance(result, asyncio.Future):
                        await result
            await self.start()
            if await self.wait_booted(timeout):
                return attempt
            if not self.running:
                tail = "\n".join(list(self.lines)[-20:])
                log.warning("cf2 exited with %s during boot:\n%s", self.returncode, tail)
        tail = "\n".join(list(self.lines)[-20:])
        raise Cf2BootError(
            f"cf2 did not boot in {attempts} start(s) of {timeout:.1f} s; "
            f"log {self.log_path}; last console lines:\n{tail}"
        )
