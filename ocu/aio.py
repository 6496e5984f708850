"""asyncio helpers that keep a cancellation: Ctrl-C and SIGTERM reach the
mission as a cancellation, and a swallowed one leaves a drone flying."""

from __future__ import annotations

import asyncio
import sys
from collections.abc import Awaitable
from typing import TypeVar

T = TypeVar("T")

if sys.version_info >= (3, 11):
    WaitTimeout = TimeoutError
else:  # asyncio.TimeoutError is not the builtin one before Python 3.11

    class WaitTimeout(asyncio.TimeoutError, TimeoutError):
        """A wait_for that ran out: caught as either TimeoutError."""


async def wait_for(aw: Awaitable[T], timeout: float | None) -> T:
    """asyncio.wait_for(aw, timeout), less its race before Python 3.12: there,
    a cancellation that arrives as aw completes is swallowed and aw's result
    returned, so the task that was told to stop goes on. Here the cancellation
    always wins. Raises TimeoutError (both kinds before 3.11) after timeout."""
    if sys.version_info >= (3, 11):
        async with asyncio.timeout(timeout):
            return await aw
    task = asyncio.ensure_future(aw)
    try:
        # asyncio.wait never swallows a cancellation of its caller.
        done, _ = await asyncio.wait({task}, timeout=timeout)
    except asyncio.CancelledError:
        task.cancel()
        raise
    if not done:
        task.cancel()
        await asyncio.wait({task})  # let it unwind; a cancellation of ours still propagates
        if not task.cancelled():  # it completed, or failed, as it was being cancelled
            return task.result()
        raise WaitTimeout()
    return task.result()
