"""Races between writers that SQLite serialises (BEGIN IMMEDIATE) but PostgreSQL runs side by side."""

from __future__ import annotations

import asyncio

from tests import house
from tests.service import AppFactory, running


async def test_concurrent_puts_of_a_new_environment_all_succeed(app_factory: AppFactory) -> None:
    async with running(app_factory()) as client:
        responses = await asyncio.gather(
            *(client.put("/v1/environments/race", json=house.environment()) for _ in range(8))
        )
        assert sorted(r.status_code for r in responses) == [200] * 7 + [201], [r.text for r in responses]
        got = (await client.get("/v1/environments/race")).json()
        assert got["node_count"] == len(house.environment()["nodes"])
