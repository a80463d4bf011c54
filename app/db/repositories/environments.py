"""Registered navigation graphs."""

from __future__ import annotations

from sqlalchemy.ext.asyncio import AsyncSession

from app.db.models import EnvironmentRow


async def get(db: AsyncSession, environment_id: str, *, for_update: bool = False) -> EnvironmentRow | None:
    return await db.get(EnvironmentRow, environment_id, with_for_update=for_update)
