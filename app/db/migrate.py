"""Programmatic `alembic upgrade head` (run by the app at startup) and a schema drift check."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from alembic import command
from alembic.autogenerate import compare_metadata
from alembic.config import Config
from alembic.migration import MigrationContext
from sqlalchemy.engine import Connection
from sqlalchemy.ext.asyncio import AsyncEngine

from app.db.models import Base

INI = Path(__file__).with_name("alembic.ini")


def alembic_config(url: str | None = None) -> Config:
    cfg = Config(str(INI))
    if url:
        cfg.set_main_option("sqlalchemy.url", url.replace("%", "%%"))
    return cfg


def _upgrade(connection: Connection) -> None:
    cfg = alembic_config()
    cfg.attributes["connection"] = connection
    command.upgrade(cfg, "head")


MIGRATION_LOCK = 0x5E71_0001  # a PostgreSQL advisory lock id of our own


async def upgrade_head(engine: AsyncEngine) -> None:
    """Bring the database to the latest migration. On PostgreSQL, processes starting together (several API
    replicas and workers) take an advisory lock first, so one migrates and the others then find it at head."""
    async with engine.begin() as conn:
        if conn.dialect.name == "postgresql":
            await conn.exec_driver_sql(f"SELECT pg_advisory_xact_lock({MIGRATION_LOCK})")
        await conn.run_sync(_upgrade)


def _diff(connection: Connection) -> list[Any]:
    ctx = MigrationContext.configure(connection, opts={"compare_type": True})
    return list(compare_metadata(ctx, Base.metadata))


async def schema_diff(engine: AsyncEngine) -> list[Any]:
    """Differences between the ORM models and the migrated database (empty when they match)."""
    async with engine.connect() as conn:
        return await conn.run_sync(_diff)
