"""Alembic migrations: they produce exactly the models' schema, are idempotent, and run once when many
processes start together on a fresh PostgreSQL."""

from __future__ import annotations

import asyncio
import uuid
from pathlib import Path

from sqlalchemy import inspect

from app.db.engine import create_engine
from app.db.migrate import schema_diff, upgrade_head
from app.db.models import Base
from tests.servers import PostgresServer


async def test_migrations_match_models(tmp_path: Path) -> None:
    engine = create_engine(f"sqlite+aiosqlite:///{tmp_path / 'm.db'}")
    try:
        await upgrade_head(engine)
        await upgrade_head(engine)  # idempotent
        assert await schema_diff(engine) == []
        async with engine.connect() as conn:
            tables = await conn.run_sync(lambda c: set(inspect(c).get_table_names()))
            mode = (await conn.exec_driver_sql("PRAGMA journal_mode")).scalar_one()
        assert set(Base.metadata.tables) <= tables and "alembic_version" in tables
        assert mode == "wal"
    finally:
        await engine.dispose()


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
