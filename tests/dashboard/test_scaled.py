"""Behind the scaled topology (two API processes on PostgreSQL, Redis, a `sevln worker`, `chroma run`): a page
served by API #2 follows robots that talk to API #1 only. Every figure must come from the shared stores, never
from one process's memory."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from bench.topology import LOCAL_POSTGRES, ScaledTopology, missing_requirements
from tests.dashboard.harness import Robots, Stepper
from tests.servers import import_or_unavailable, unavailable

pytestmark = [pytest.mark.scaled, pytest.mark.slow]  # slow: processes, servers, seconds each
REDIS_URL = "redis://127.0.0.1:6379/13"  # a database of the local Redis of its own (flushed)
expect = import_or_unavailable(
    "playwright.sync_api", "the playwright package is not installed (pip install -e '.[dev]')"
).expect


@pytest.fixture(scope="module")
def topology(browser: Any, tmp_path_factory: pytest.TempPathFactory) -> Iterator[ScaledTopology]:
    why = missing_requirements(LOCAL_POSTGRES, REDIS_URL)
    if why:
        unavailable(why)
    topo = ScaledTopology(
        Path(tmp_path_factory.mktemp("topology")), redis_url=REDIS_URL, embedder_processes=0
    )
    with topo:
        yield topo


def test_a_page_on_one_api_follows_robots_on_the_other(topology: ScaledTopology, page: Any) -> None:
    api1, api2 = topology.api_urls
    robots = Robots(api1, None)
    try:
        robots.register_all()
        page.goto(f"{api2}/dashboard/")  # open mode (no keys): the page asks for none
        page.get_by_text("Stream: Live").wait_for()
        bot = Stepper(robots, robots.episodes(3)[1], metadata={"robot": "via-api-1"})
        row = page.locator(f'#sessions-table tr[data-session="{bot.id}"]')
        expect(row).to_contain_text("via-api-1")  # the event crossed Redis; the summary came from SQL
        bot.step()
        expect(row.locator("td").nth(4)).to_have_text("1")
        page.goto(f"{api2}/dashboard/#/sessions/{bot.id}")
        while not bot.done:
            bot.step()
        page.wait_for_function(f"() => document.querySelectorAll('#steps > li').length === {len(bot.steps)}")
        shown = page.locator("#steps > li .thinking").all_inner_texts()
        assert [t.removeprefix("Thinking").strip() for t in shown] == [s["thinking"] for s in bot.steps]
        bot.finish()
        page.locator("#reflection .written").wait_for(timeout=90_000)  # written by the `sevln worker` process
        overview = httpx.get(f"{api2}/v1/overview", timeout=30).json()
        assert overview["steps"]["count"] == len(bot.steps) and overview["sessions"]["finished"] == 1
        assert overview["experiences"]["total"] == 1 and overview["reflection"]["done"] == 1
        page.goto(f"{api2}/dashboard/#/overview")
        expect(page.locator("#overview-cards")).to_contain_text(f"{len(bot.steps)} steps over")
    finally:
        robots.close()
