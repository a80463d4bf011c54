"""The bulk lane: an import's blocking work runs in its own thread and then rests, so the event loop keeps
most of the time (Chroma's upsert and pydantic's validation hold the GIL while they run)."""

from __future__ import annotations

import asyncio
import time

import pytest

from app.services.bulk_lane import BulkLane


def _busy(seconds: float) -> str:
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:  # holds the GIL, as an upsert does
        pass
    return "done"


@pytest.mark.asyncio
async def test_after_a_piece_of_work_the_lane_rests_twice_as_long_and_the_loop_runs_meanwhile() -> None:
    lane = BulkLane(rest=2.0)
    ticks = 0

    async def tick() -> None:
        nonlocal ticks
        while True:
            await asyncio.sleep(0.005)
            ticks += 1

    ticker = asyncio.create_task(tick())
    started = time.perf_counter()
    assert await lane.run(_busy, 0.1) == "done"
    took = time.perf_counter() - started
    ticker.cancel()
    lane.close()
    assert took >= 0.3  # 0.1 s of work, 0.2 s of rest
    assert ticks >= 10  # the loop kept running (every 5 ms at best) while the lane worked and rested


@pytest.mark.asyncio
async def test_waiting_work_gets_no_rest_and_a_failure_reaches_the_caller() -> None:
    lane = BulkLane(rest=10.0)
    started = time.perf_counter()
    await lane.wait(time.sleep, 0.05)
    assert time.perf_counter() - started < 5.0  # half the 10 s rest: it took none

    def fails() -> None:
        raise ValueError("the index refused the write")

    with pytest.raises(ValueError, match="refused"):
        await lane.run(fails)
    lane.close()
