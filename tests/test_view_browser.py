"""The live view in a real browser (Debian's chromium, driven by Selenium
through chromium-driver): during a simulated flight (`nanonav demo --view`'s
run_demo, real time, the oracle's boxes: this test is about the page, and a
flight of the learned detector can end in a collision, a shortfall the
navigation benchmark measures) the page shows a camera frame with
the sent box drawn over it and the state "ready"; afterwards the page replays
the run folder (`nanonav view`). The DOM and the screenshot's pixels are
checked. Skipped where chromium is missing, mandatory with CI=true.

NANONAV_VIEW_SCREENSHOTS=DIR keeps the screenshots (live_view.png,
replay_view.png): the README's come from here.
"""

from __future__ import annotations

import asyncio
import os
import shutil
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

pytestmark = [pytest.mark.integration, pytest.mark.timeout(120)]

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
DRIVER = shutil.which("chromedriver")
#: Seconds the page may take to show the ready state with a box (the demo's
#: takeoff takes about 3 s; a loaded machine takes longer).
READY_TIMEOUT_S = 45.0


def browser() -> Any:
    missing = [n for n, p in (("chromium", CHROMIUM), ("chromium-driver", DRIVER)) if not p]
    try:
        from selenium import webdriver
        from selenium.webdriver.chrome.service import Service
    except ImportError:
        missing.append("selenium (the dev extra)")
    if missing:
        message = f"the browser test needs {', '.join(missing)} (.ci/run installs them)"
        if os.environ.get("CI") == "true":
            pytest.fail(message)
        pytest.skip(message)
    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for arg in (
        "--headless=new",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-dev-shm-usage",
        "--hide-scrollbars",
        "--window-size=1400,1250",
    ):
        options.add_argument(arg)
    return webdriver.Chrome(service=Service(DRIVER), options=options)


def page_state(driver: Any) -> dict[str, Any]:
    return driver.execute_script(
        """
        const p = document.querySelector("article.drone");
        if (!p) return {};
        const cam = p.querySelector("canvas.camera");
        return {state: p.querySelector(".state").textContent, chosen: cam.dataset.chosen || "",
                image: cam.dataset.image || "", seq: cam.dataset.frameSeq || "",
                conn: document.getElementById("conn").textContent};
        """
    )


def wait_for(driver: Any, predicate: Any, timeout: float) -> dict[str, Any]:
    deadline = time.monotonic() + timeout
    state: dict[str, Any] = {}
    while time.monotonic() < deadline:
        state = page_state(driver)
        if predicate(state):
            return state
        time.sleep(0.15)
    raise AssertionError(f"the page never showed it; last seen {state}")


def green_box_pixels(driver: Any, shot: Path) -> tuple[int, np.ndarray]:
    """Pure green pixels (the sent box's colour) inside the camera canvas."""
    driver.save_screenshot(str(shot))
    image = cv2.imread(str(shot))
    rect = driver.execute_script(
        "const r = document.querySelector('canvas.camera').getBoundingClientRect();"
        "return [r.left, r.top, r.width, r.height];"
    )
    x, y, w, h = (round(v) for v in rect)
    region = image[y : y + h, x : x + w]
    green = (region[:, :, 1] > 220) & (region[:, :, 0] < 40) & (region[:, :, 2] < 40)
    return int(green.sum()), region


def watch(url: str, replay_url_future: Any, shots: Path) -> dict[str, Any]:
    driver = browser()
    try:
        driver.get(url)
        live = wait_for(
            driver,
            lambda s: s.get("state") == "ready" and s.get("chosen") and s.get("image") == "yes",
            READY_TIMEOUT_S,
        )
        time.sleep(0.3)  # the next state's image drawn too
        green, region = green_box_pixels(driver, shots / "live_view.png")
        live["green"] = green
        live["bright"] = float(np.mean(region))
        replay_url = replay_url_future()
        driver.get(replay_url)
        replay = wait_for(driver, lambda s: s.get("image") == "yes" and s.get("chosen"), 20.0)
        replay["green"], _ = green_box_pixels(driver, shots / "replay_view.png")
        replay["text"] = driver.find_element("id", "replay-time").text
        return {"live": live, "replay": replay}
    finally:
        driver.quit()


async def test_the_page_shows_the_frame_its_box_and_ready_live_and_in_replay(tmp_path):
    from ocu.sim.demo import run_demo
    from ocu.sim.world import load_scenario
    from ocu.view.live import LiveHub
    from ocu.view.replay import RunReplay
    from ocu.view.server import ViewServer

    browser().quit()  # skips (or fails with CI=true) before anything flies
    shots = Path(os.environ.get("NANONAV_VIEW_SCREENSHOTS") or tmp_path)
    shots.mkdir(parents=True, exist_ok=True)
    hub = LiveHub()
    live_server = ViewServer(hub, "127.0.0.1", 0)
    url = await live_server.start()
    loop = asyncio.get_running_loop()
    demo = loop.create_task(
        run_demo(
            load_scenario("paper"),
            None,  # the oracle
            runs_root=tmp_path / "runs",
            view=hub,
            record_frames=True,
        )
    )
    replay_ready: asyncio.Future[str] = loop.create_future()

    def replay_url() -> str:  # called from the browser's thread once the live part is done
        return asyncio.run_coroutine_threadsafe(_wait(replay_ready), loop).result(timeout=90)

    watcher = loop.run_in_executor(None, watch, url, replay_url, shots)
    replay_server = None
    try:
        result = await demo
        await live_server.stop()
        replay = RunReplay(result.folder)
        replay_server = ViewServer(replay, "127.0.0.1", 0)
        # A moment with a box: the frame sent with an obstacle nearest to 3 s in.
        sent = [
            f.infer_done - replay.t_start
            for f in replay.drones[0].processed
            if f.detection is not None and f.infer_done is not None
        ]
        at = round(min(sent, key=lambda t: abs(t - 3.0)) + 0.05, 2)  # as the URL says it
        replay_ready.set_result(await replay_server.start() + f"?t={at:.2f}")
        seen = await asyncio.wait_for(watcher, 60)
    finally:
        if not replay_ready.done():
            replay_ready.set_exception(RuntimeError("the demo failed"))
        await live_server.stop()
        if replay_server is not None:
            await replay_server.stop()
    assert result.ok, (result.folder / "summary.txt").read_text()
    live = seen["live"]
    assert live["state"] == "ready" and live["chosen"] in ("cube", "short", "large", "column")
    assert live["green"] > 200, live  # the box is drawn...
    assert live["bright"] > 20, live  # ...over a camera frame, not a black canvas
    replay = seen["replay"]
    assert replay["green"] > 200, replay
    # The page shows the time to a tenth: 3.15 may read 3.1 or 3.2.
    assert abs(float(replay["text"].split(" /")[0]) - at) <= 0.051, replay
    assert (result.folder / "frames" / "index.jsonl").is_file()


async def _wait(future: asyncio.Future[str]) -> str:
    return await future
