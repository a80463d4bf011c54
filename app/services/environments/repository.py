"""Registered navigation graphs."""

from __future__ import annotations

from datetime import datetime

from sqlalchemy import bindparam, select
from sqlalchemy.ext.asyncio import AsyncSession

from app.db.models import EnvironmentRow

_UPDATED_AT = select(EnvironmentRow.updated_at).where(EnvironmentRow.id == bindparam("environment_id"))


async def get(db: AsyncSession, environment_id: str, *, for_update: bool = False) -> EnvironmentRow | None:
    return await db.get(EnvironmentRow, environment_id, with_for_update=for_update)


async def updated_at(db: AsyncSession, environment_id: str) -> datetime | None:
    """When the environment was last replaced (its version), without reading its graph."""
    return (await db.execute(_UPDATED_AT, {"environment_id": environment_id})).scalar_one_or_none()
