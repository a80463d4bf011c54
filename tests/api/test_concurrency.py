"""Races between writers that SQLite serialises (BEGIN IMMEDIATE) but PostgreSQL runs side by side."""

from __future__ import annotations

import asyncio
import uuid

from app.db.engine import create_engine
from app.db.migrate import schema_diff, upgrade_head

from . import house
from .conftest import AppFactory, running
from .servers import PostgresServer


async def test_concurrent_puts_of_a_new_environment_all_succeed(app_factory: AppFactory) -> None:
    async with running(app_factory()) as client:
        responses = await asyncio.gather(
            *(client.put("/v1/environments/race", json=house.environment()) for _ in range(8))
        )
        assert sorted(r.status_code for r in responses) == [200] * 7 + [201], [r.text for r in responses]
        got = (await client.get("/v1/environments/race")).json()
        assert got["node_count"] == len(house.environment()["nodes"])


async def test_processes_starting_together_migrate_a_fresh_postgresql_once(postgres: PostgresServer) -> None:
    schema = postgres.create_schema(f"t_{uuid.uuid4().hex[:16]}")
    engines = [create_engine(postgres.url_for_schema(schema)) for _ in range(4)]
    try:
        async with asyncio.timeout(60):  # without the migration lock, concurrent DDL blocks each other
            await asyncio.gather(*(upgrade_head(engine) for engine in engines))
        assert await schema_diff(engines[0]) == []
        async with engines[0].connect() as conn:
            versions = (await conn.exec_driver_sql("SELECT count(*) FROM alembic_version")).scalar_one()
        assert versions == 1
    finally:
        for engine in engines:
            await engine.dispose()
        postgres.drop_schema(schema)
