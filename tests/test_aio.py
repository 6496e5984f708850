"""ocu.aio.wait_for: a stop (Ctrl-C, SIGTERM: a cancellation) is never lost,
even when it arrives as the awaited thing completes."""

from __future__ import annotations

import asyncio
import re
from pathlib import Path

import pytest

from ocu.aio import wait_for

pytestmark = pytest.mark.unit


async def test_the_awaited_result_comes_back():
    assert await wait_for(asyncio.sleep(0, result=7), 1.0) == 7
    assert await wait_for(asyncio.sleep(0, result=8), None) == 8


async def test_a_timeout_raises_timeout_error_and_cancels_what_was_awaited():
    inner = asyncio.get_running_loop().create_task(asyncio.sleep(10))
    with pytest.raises(TimeoutError):
        await wait_for(inner, 0.01)
    assert inner.cancelled()


async def test_an_exception_of_the_awaited_propagates():
    async def fails() -> None:
        raise ValueError("bad frame")

    with pytest.raises(ValueError, match="bad frame"):
        await wait_for(fails(), 1.0)


async def test_a_cancellation_that_arrives_as_the_awaited_completes_is_kept():
    # asyncio.wait_for before Python 3.12 returns the result here and drops the
    # cancellation: the OCU then flew on after SIGTERM until the mission ended.
    loop = asyncio.get_running_loop()
    done = loop.create_future()
    waiter = loop.create_task(wait_for(done, 10.0))
    await asyncio.sleep(0)  # the waiter is now suspended on done
    done.set_result("confirmed")
    waiter.cancel("operator stop (SIGTERM)")
    with pytest.raises(asyncio.CancelledError) as stopped:
        await waiter
    assert stopped.value.args == ("operator stop (SIGTERM)",)


def test_the_ocu_waits_only_through_ocu_aio():
    root = Path(__file__).resolve().parents[1] / "ocu"
    callers = [
        str(path.relative_to(root))
        for path in root.rglob("*.py")
        if re.search(r"asyncio\.wait_for\(", path.read_text()) and path.name != "aio.py"
    ]
    assert callers == []
