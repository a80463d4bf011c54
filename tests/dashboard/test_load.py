"""The dashboard stays responsive while 50 robots step against one embedded server (open mode: no keys)."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from tests.dashboard.harness import Robots, Server

pytestmark = pytest.mark.slow  # slow: real processes, a browser or real stores, seconds each

ROBOTS = 50
LOAD_S = 30.0
# In-page instrumentation (test only): long tasks, the longest gap between animation frames, and how long a
# click waited for the main thread.
MEASURE = """
(() => {
  const p = (window.__perf = { longTaskMs: 0, longestTask: 0, maxFrameGap: 0, frames: 0, inputDelays: [] });
  new PerformanceObserver((list) => list.getEntries().forEach((e) => {
    p.longTaskMs += e.duration; p.longestTask = Math.max(p.longestTask, e.duration);
  })).observe({ type: "longtask", buffered: true });
  let last = performance.now();
  const frame = (t) => { p.frames++; p.maxFrameGap = Math.max(p.maxFrameGap, t - last); last = t; requestAnimationFrame(frame); };
  requestAnimationFrame(frame);
  addEventListener("click", (e) => p.inputDelays.push(performance.now() - e.timeStamp), true);
})();
"""


@pytest.fixture(scope="module")
def open_server(browser: Any, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    var = tmp_path_factory.mktemp("dashboard-load-var")
    with Server(
        open_mode=True, var_dir=var, log_path=Path(var) / "server.log", embedder_processes=None
    ) as srv:
        yield srv


async def _robot(robots: Robots, index: int, deadline: float, done: list[int]) -> None:
    episodes = robots.world.episodes("synthetic:test") + robots.world.episodes("synthetic:train")
    k = 0
    while time.monotonic() < deadline:
        await robots.episode_async(episodes[(index + k * ROBOTS) % len(episodes)], reflect=False)
        done.append(index)
        k += 1


async def _fleet(robots: Robots, seconds: float) -> int:
    deadline = time.monotonic() + seconds
    done: list[int] = []
    await asyncio.gather(*(_robot(robots, i, deadline, done) for i in range(ROBOTS)))
    return len(done)


def test_fifty_robots_keep_the_page_responsive(open_server: Server, browser: Any) -> None:
    robots = Robots(open_server.url, None)
    context = browser.new_context(viewport={"width": 1300, "height": 900})
    context.add_init_script(MEASURE)
    page = context.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda exc: errors.append(str(exc)))
    try:
        robots.register_all()
        page.goto(f"{open_server.url}/dashboard/")
        page.get_by_text(
            "admin (open mode: the server has no keys)"
        ).wait_for()  # no key asked: everyone is admin on loopback
        page.get_by_text("Stream: Live").wait_for()
        fleet = robots.submit(_fleet(robots, LOAD_S))
        samples = []
        started = time.monotonic()
        while not fleet.done():
            page.wait_for_timeout(2000)
            samples.append(
                page.evaluate(
                    """() => ({dom: document.getElementsByTagName('*').length,
                       rows: document.querySelectorAll('#sessions-table tbody tr').length})"""
                )
            )
            if len(samples) % 3 == 0:
                page.get_by_role("button", name="Active", exact=True).click()
                page.get_by_role("button", name="All", exact=True).click()
            assert time.monotonic() - started < LOAD_S + 240, "the robots did not stop"
        episodes = fleet.result()
        page.wait_for_timeout(1500)
        perf = page.evaluate("() => window.__perf")
        count = page.locator("#sessions-count").inner_text()
        with open_server.client() as api:
            overview = api.get("/v1/overview").json()
    finally:
        context.close()
        robots.close()
    assert not errors, errors
    assert episodes >= ROBOTS and overview["sessions"]["total"] >= ROBOTS, (episodes, overview["sessions"])
    assert max(s["rows"] for s in samples) <= 50  # one page of the table
    assert max(s["dom"] for s in samples) < 4000, samples  # bounded: rows are capped, old sessions dropped
    held = int(count.split(" of ")[1].split()[0])
    assert held <= 300, count
    # liveness, not speed (how fast the page draws is the benchmark's business): frames kept coming and every
    # input was answered, the page never froze
    assert perf["frames"] > LOAD_S, perf
    assert perf["inputDelays"] and max(perf["inputDelays"]) < 2000, perf
    print(
        f"\n{ROBOTS} robots, {LOAD_S:g} s: {episodes} episodes, {overview['steps']}; page {perf}; {samples[-1]}"
    )
