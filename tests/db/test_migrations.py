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


def _upgrade_to(connection, revision: str) -> None:  # type: ignore[no-untyped-def]
    from alembic import command

    from app.db.migrate import alembic_config

    cfg = alembic_config()
    cfg.attributes["connection"] = connection
    command.upgrade(cfg, revision)


async def test_rows_from_before_fleets_join_the_default_fleet(tmp_path: Path) -> None:
    """A store created before fleets keeps every row, now in the `default` fleet; environments and experiences
    are keyed by (fleet, id) afterwards, so another fleet may reuse an id."""
    engine = create_engine(f"sqlite+aiosqlite:///{tmp_path / 'old.db'}")
    try:
        async with engine.begin() as conn:
            await conn.run_sync(_upgrade_to, "0001")
            now = "2026-12-01 10:00:00"
            await conn.exec_driver_sql(
                "INSERT INTO environments (id, nodes, edges, created_at, updated_at) "
                f"VALUES ('scan1', '[]', '[]', '{now}', '{now}')"
            )
            await conn.exec_driver_sql(
                "INSERT INTO experiences (id, status, version, instruction, landmark_tags, body, created_at, "
                f"updated_at) VALUES ('exp1', 'active', 1, 'go', '', '{{}}', '{now}', '{now}')"
            )
            await conn.exec_driver_sql(
                "INSERT INTO sessions (id, status, instruction, config, metadata, landmarks, retrieved, state, "
                f"step_count, last_seq, created_at, updated_at) VALUES ('ses1', 'active', 'go', '{{}}', '{{}}', "
                f"'[]', '[]', '{{}}', 0, 1, '{now}', '{now}')"
            )
            await conn.exec_driver_sql(
                "INSERT INTO events (session_id, seq, type, ts, data) "
                f"VALUES ('ses1', 1, 'session.created', '{now}', '{{}}')"
            )
        await upgrade_head(engine)
        assert await schema_diff(engine) == []
        async with engine.begin() as conn:
            for table in ("environments", "experiences", "sessions", "events"):
                fleets = (await conn.exec_driver_sql(f"SELECT fleet_id FROM {table}")).scalars().all()
                assert fleets == ["default"], table
            assert (await conn.exec_driver_sql("SELECT id FROM fleets")).scalars().all() == ["default"]
            await conn.exec_driver_sql(
                "INSERT INTO fleets (id, name, created_by, created_at) VALUES ('north', 'N', 'test', "
                f"'{now}')"
            )
            await conn.exec_driver_sql(
                "INSERT INTO environments (fleet_id, id, nodes, edges, created_at, updated_at) "
                f"VALUES ('north', 'scan1', '[]', '[]', '{now}', '{now}')"
            )
            assert (await conn.exec_driver_sql("SELECT count(*) FROM environments")).scalar_one() == 2
    finally:
        await engine.dispose()
